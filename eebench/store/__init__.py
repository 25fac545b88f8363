"""The results store: one SQLite file every command writes to and every plot reads from.

Default location ``results/eebench.sqlite`` under the working directory; ``--results PATH`` or
``EEBENCH_RESULTS`` change it. The file is opened in WAL mode with a busy timeout, and every write
is one short ``BEGIN IMMEDIATE`` transaction retried while another process holds the lock, so
several processes (an eval per GPU, a profile beside it) can write at once and lose nothing.

Write API (what ``profile``, ``eval`` and ``distil`` call)::

    >>> import tempfile, os
    >>> from eebench.budget import Budget
    >>> store = ResultsStore.open(os.path.join(tempfile.mkdtemp(), "r.sqlite"))
    >>> run = store.start_run("eval", policy="smolvla-metaworld", exits_id="none", device="cpu")
    >>> rec = EpisodeRecord(policy="smolvla-metaworld", exits_id="none", benchmark="metaworld",
    ...                     group="easy", task="reach-v3", budget=Budget(16, 16, 10),
    ...                     episode=0, seed=1000, success=True, steps=57, reward=12.5, latency_ms=41.0)
    >>> store.add_episode(run, rec)       # committed at once: a killed run keeps it
    True
    >>> store.add_episode(run, rec)       # the same episode again is ignored (idempotent re-run)
    False
    >>> store.finished_episodes("smolvla-metaworld", "none", "metaworld", "reach-v3", Budget(16, 16, 10))
    {(0, 1000)}
    >>> store.finish_run(run, "ok")
    >>> store.episodes(benchmark="metaworld")[["task", "V", "A", "D", "success"]].to_dict("records")
    [{'task': 'reach-v3', 'V': 16, 'A': 16, 'D': 10, 'success': True}]
    >>> store.close()

Resuming is the caller's job: before rolling out an episode, skip it when its ``(episode, seed)``
is in :meth:`ResultsStore.finished_episodes` for the same key.

The package, one concept per module:

* :mod:`eebench.store.schema`: the tables as SQL (the schema table with every column's meaning
  is its docstring) and the column orders rows are written in.
* :mod:`eebench.store.records`: :class:`EpisodeRecord`, :class:`ProfileRecord`,
  :class:`DistilMetric`, and the defaults a record's key columns get when left out.
* :mod:`eebench.store.migrations`: one step per schema version, :func:`upgrade` runs them.
* :mod:`eebench.store.results_store`: :class:`ResultsStore`, the handle on one file.

Which edits need a migration
----------------------------

A results file outlives the code that wrote it, and a stored row is found again only by its key.
An edit needs a new schema version and a migration when it changes what a file already on disk
holds or how its rows are matched:

* a column added, removed, renamed or retyped; a UNIQUE key or an index that a key relies on
  changed; a ``CHECK`` widened or narrowed (a new run ``kind`` in :data:`RUN_KINDS`, a new
  :data:`~eebench.mode.MODES` entry: both are ``CHECK`` constraints in the tables);
* a default that fills a key column changed (``render``'s label, ``step_limit``'s benchmark limit,
  ``policy_id``'s ``name:`` form): old rows would no longer match new ones, so a resume would
  re-run them and reports would split one condition in two. The migration rewrites the old rows
  (schema v2 did this for v1's ``default``/``lerobot`` render labels);
* what a stored value means changed (units, a label's spelling).

No migration: a new query or method, a new value in a column without a ``CHECK`` (a new
benchmark, task or controller spec). Changing a preset's weights or fingerprint is not a
schema edit, but it changes ``policy_id``: its old episodes stay under the old id, on purpose
(they measured other weights).

The same rule covers what an identity is made of. A checkpoint's ``policy_id`` was once its
``model.safetensors`` hash alone (``sha256:<16 hex>``); it is now that hash and the hash of its
behaviour (``sha256:<16 hex>+config:<12 hex>``: ``config.json``'s fields that change actions,
the processors and what eebench's family code loads beside them,
:func:`eebench.policies.load.checkpoint_revision`). No migration can give
an old row the new form: which config the folder had when the row was measured was never
recorded. So rows written before keep their weights-only id, valid for what they are (those
weights, with the config of their day); reports and queries read them as before (``--policy``
takes either id), and a new eval of the checkpoint runs its episodes again under the new id
rather than trusting them. An exits id (``exits:<16 hex>``) is the hash of the exits' weights
file in the form ``exits.json`` has always recorded, so an untouched exits folder keeps its id.

How to write one (version N to N+1)
-----------------------------------

1. In :mod:`~eebench.store.migrations`, write ``migrate_vN1_<what>(cur)``: it runs inside the
   caller's ``BEGIN IMMEDIATE`` transaction (never commit or use ``executescript``), keeps every
   row with its ``id``, and, when a UNIQUE key or ``CHECK`` changes, rebuilds the table from its
   own ``CREATE`` statement in ``sqlite_master`` (earlier steps may have rewritten it; see
   :func:`migrate_v3_controllers`). Register it in :data:`MIGRATIONS` under N+1 and bump
   :data:`SCHEMA_VERSION` in :mod:`~eebench.store.schema`.
2. Leave ``_SCHEMA`` as it is: it is the v2 schema, and new files are created at v2 and stepped
   up by the same migrations, so a new file and a migrated one cannot differ.
3. New columns go in a new column tuple beside the old ones (like :data:`CONTROLLER_COLUMNS`),
   with the record's method that fills them and the insert in
   :class:`~eebench.store.results_store.ResultsStore`.
4. Keep a file written before the change as a fixture (``tests/fixtures/make_store_vN.py`` writes
   ``store_vN.sqlite`` with the old code) and test that it migrates, that a reader sees the
   migrated rows without writing, and that re-opening changes nothing; update the schema table in
   :mod:`~eebench.store.schema` and docs/store.md.

Readers need nothing more: a read-only handle migrates an older file in memory with the same steps.
"""

from eebench.provenance import name_policy_id, policy_identity
from eebench.store.migrations import (
    MIGRATIONS,
    migrate_v1,
    migrate_v3_controllers,
    migrate_v4_profile_identity,
    migrate_v5_controller_budgets,
    migrate_v6_budget_work,
    migrate_v7_execution,
    upgrade,
)
from eebench.store.records import (
    DistilMetric,
    EpisodeRecord,
    ProfileRecord,
    default_step_limit,
)
from eebench.store.results_store import (
    BUSY_TIMEOUT_S,
    DEFAULT_PATH,
    ENV_VAR,
    RETRY_FOR_S,
    RUN_KINDS,
    RUN_STATUSES,
    STALE_AFTER_S,
    OpenRun,
    ResultsStore,
    disk_trouble,
    resolve_path,
    run_state,
)
from eebench.store.schema import (
    CONTROLLER_COLUMNS,
    EPISODE_COLUMNS,
    EXECUTION_COLUMNS,
    EXECUTION_KEY,
    GFLOPS_COLUMNS,
    NO_EXITS,
    PROFILE_COLUMNS,
    PROFILE_FVCORE_COLUMNS,
    PROFILE_IDENTITY_COLUMNS,
    SCHEMA_VERSION,
    STATIC_CONTROLLER,
    UNKNOWN_STEP_LIMIT,
    WORK_COLUMNS,
)

__all__ = [
    "BUSY_TIMEOUT_S",
    "CONTROLLER_COLUMNS",
    "DEFAULT_PATH",
    "ENV_VAR",
    "EPISODE_COLUMNS",
    "EXECUTION_COLUMNS",
    "EXECUTION_KEY",
    "MIGRATIONS",
    "NO_EXITS",
    "GFLOPS_COLUMNS",
    "PROFILE_COLUMNS",
    "PROFILE_FVCORE_COLUMNS",
    "PROFILE_IDENTITY_COLUMNS",
    "RETRY_FOR_S",
    "RUN_KINDS",
    "RUN_STATUSES",
    "SCHEMA_VERSION",
    "STALE_AFTER_S",
    "STATIC_CONTROLLER",
    "UNKNOWN_STEP_LIMIT",
    "WORK_COLUMNS",
    "DistilMetric",
    "EpisodeRecord",
    "OpenRun",
    "ProfileRecord",
    "ResultsStore",
    "default_step_limit",
    "disk_trouble",
    "migrate_v1",
    "migrate_v3_controllers",
    "migrate_v4_profile_identity",
    "migrate_v5_controller_budgets",
    "migrate_v6_budget_work",
    "migrate_v7_execution",
    "name_policy_id",
    "policy_identity",
    "resolve_path",
    "run_state",
    "upgrade",
]
