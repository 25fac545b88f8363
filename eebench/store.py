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

Schema (version 4)
------------------

============================  ===============================================================
table / column                meaning
============================  ===============================================================
``schema_version.version``    integer schema version of this file (4)
``runs.id``                   run id (``INTEGER PRIMARY KEY``), referenced by the record tables
``runs.kind``                 ``profile`` | ``eval`` | ``distil`` | ``import``
``runs.status``               ``running`` until :meth:`finish_run`: ``ok``, ``failed``, ``interrupted``
``runs.started_at/ended_at``  UTC ISO 8601
``runs.pid/host``             the writing process and its host, so a run whose process died
                              reads as ``stale`` (:meth:`ResultsStore.runs`' ``state``)
``runs.heartbeat_at``         UTC ISO 8601 of the run's last write (every record refreshes it)
``runs.policy``               policy as the user named it (preset name, hub id or directory)
``runs.policy_revision``      hub revision, preset fingerprint or weights hash of the policy
``runs.exits_id``             exits checkpoint id (``none`` for the plain policy)
``runs.exits_hash``           hash of the exits weights, when there are any
``runs.device``               device in words, given by the caller
``runs.eebench_version``      eebench version; ``git_revision`` its source revision (+dirty)
``runs.lerobot_version`` ...  ``lerobot``, ``torch``, ``transformers`` versions (package metadata)
``runs.command``              the command line (``sys.argv``)
``runs.extra``                JSON object with anything else the command wants to keep
``profile_records``           one row per (policy_id, exits_id, V, A, D, device, dtype,
                              inputs_hash, mode) (v4; ``policy`` is the display name, as in
                              ``episodes``): ``gflops_profiler`` (torch-profiler convention, the paper's),
                              ``gflops_full`` (complete count), ``breakdown`` JSON,
                              ``latency_median_ms``/``latency_p10_ms``/``latency_p90_ms``,
                              ``peak_memory_mb``, ``params_added``, ``inputs`` JSON, ``mode``; a
                              re-profile of the same key replaces the row (newest measurement wins)
``episodes``                  one row per episode: policy (display name), ``policy_id`` (the
                              weights' identity), exits_id, benchmark, ``group`` (Meta-World
                              difficulty or LIBERO suite), task, V, A, D, ``mode``, episode, seed,
                              success (0/1), steps, ``step_limit`` (the episode's step limit),
                              reward, ``latency_ms`` (median inference latency per action chunk),
                              ``render`` (the look's label), run_id; UNIQUE on (policy_id,
                              exits_id, benchmark, task, V, A, D, mode, episode, seed, render,
                              step_limit), inserted with ``INSERT OR IGNORE`` so a re-run is idempotent
``episodes`` (v3)             ``controller`` (canonical spec, ``static`` for a fixed budget; in the
                              UNIQUE key), ``budget_counts`` JSON ``{"V,A,D": runs}``, ``chunk_budgets``, ``chunks``,
                              ``controller_overhead_ms``: see :func:`migrate_v3_controllers`
``distil_records``            run_id, policy, exits_id, ``axis`` (``vlm``/``expert``), depth,
                              metric, value, step
============================  ===============================================================

Key columns are ``NOT NULL`` because SQLite treats NULLs as distinct in UNIQUE keys, which
would defeat idempotency. A record that leaves them out gets: ``exits_id`` ``none``, ``mode``
``exits``, ``render`` the benchmark's stock look (``faithful@480`` on Meta-World,
``faithful@256`` on LIBERO), ``step_limit`` the benchmark's own limit for the task (Meta-World
500, LIBERO per suite; 0 for a benchmark eebench does not know), ``policy_id`` ``name:<policy>``.

Schema-v1 files migrate in place, in one transaction, the first time a writer opens them
(:func:`migrate_v1`); a reader (``open(create=False)``) never writes: it reads a v1 file
through an in-memory migrated copy. Details in docs/store.md.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import socket
import sqlite3
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from eebench.budget import Budget
from eebench.errors import EEBenchError, Interrupted, signum_of
from eebench.mode import DEFAULT_MODE, MODES
from eebench.mode import check as check_mode
from eebench.provenance import collect, utc_now

if TYPE_CHECKING:
    import pandas as pd

SCHEMA_VERSION = 4  # 2: run modes, policy_id, step_limit (migrate_v1); 3: controllers (migrate_v3_controllers);
# 4: profiles keyed by policy_id (migrate_v4_profile_identity)
DEFAULT_PATH = Path("results") / "eebench.sqlite"
ENV_VAR = "EEBENCH_RESULTS"
RUN_KINDS = ("profile", "eval", "distil", "import")
RUN_STATUSES = ("running", "ok", "failed", "interrupted")
NO_EXITS = "none"
UNKNOWN_STEP_LIMIT = 0  # a benchmark eebench does not know: its own limit cannot be looked up
# A running run on another host whose heartbeat is older than this reads as stale (on this host
# the pid answers instead): episodes refresh it, and the slowest (pi0.5 on LIBERO on a CPU) take minutes.
STALE_AFTER_S = 30 * 60

# How long one statement waits for another process's lock, and how long the retry loop around a
# whole transaction keeps trying before giving up (a long eval can hold the file for a moment).
BUSY_TIMEOUT_S = 30.0
RETRY_FOR_S = 120.0

T = TypeVar("T")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL CHECK (kind IN ('profile', 'eval', 'distil', 'import')),
    status TEXT NOT NULL DEFAULT 'running',
    started_at TEXT NOT NULL,
    ended_at TEXT,
    policy TEXT,
    policy_revision TEXT,
    exits_id TEXT NOT NULL DEFAULT 'none',
    exits_hash TEXT,
    device TEXT,
    eebench_version TEXT,
    git_revision TEXT,
    lerobot_version TEXT,
    torch_version TEXT,
    transformers_version TEXT,
    command TEXT,
    extra TEXT NOT NULL DEFAULT '{}',
    pid INTEGER,
    host TEXT,
    heartbeat_at TEXT
);
CREATE TABLE IF NOT EXISTS profile_records (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    policy TEXT NOT NULL,
    exits_id TEXT NOT NULL,
    V INTEGER NOT NULL, A INTEGER NOT NULL, D INTEGER NOT NULL,
    device TEXT NOT NULL,
    dtype TEXT NOT NULL,
    gflops_profiler REAL,
    gflops_full REAL,
    breakdown TEXT NOT NULL DEFAULT '{}',
    latency_median_ms REAL,
    latency_p10_ms REAL,
    latency_p90_ms REAL,
    peak_memory_mb REAL,
    params_added INTEGER,
    inputs TEXT NOT NULL DEFAULT '{}',
    inputs_hash TEXT NOT NULL,
    mode TEXT NOT NULL DEFAULT 'exits' CHECK (mode IN ('exits', 'truncate', 'no-kv-synthesis')),
    UNIQUE (policy, exits_id, V, A, D, device, dtype, inputs_hash, mode)
);
CREATE TABLE IF NOT EXISTS episodes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    policy TEXT NOT NULL,
    policy_id TEXT NOT NULL,
    exits_id TEXT NOT NULL,
    benchmark TEXT NOT NULL,
    "group" TEXT NOT NULL,
    task TEXT NOT NULL,
    V INTEGER NOT NULL, A INTEGER NOT NULL, D INTEGER NOT NULL,
    mode TEXT NOT NULL CHECK (mode IN ('exits', 'truncate', 'no-kv-synthesis')),
    episode INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    success INTEGER NOT NULL CHECK (success IN (0, 1)),
    steps INTEGER,
    step_limit INTEGER NOT NULL,
    reward REAL,
    latency_ms REAL,
    render TEXT NOT NULL,
    UNIQUE (policy_id, exits_id, benchmark, task, V, A, D, mode, episode, seed, render, step_limit)
);
CREATE INDEX IF NOT EXISTS episodes_by_benchmark ON episodes (benchmark, policy, exits_id, mode);
CREATE TABLE IF NOT EXISTS distil_records (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    policy TEXT NOT NULL,
    exits_id TEXT NOT NULL,
    axis TEXT NOT NULL CHECK (axis IN ('vlm', 'expert')),
    depth INTEGER NOT NULL,
    metric TEXT NOT NULL,
    value REAL NOT NULL,
    step INTEGER
);
"""

EPISODE_COLUMNS = ("run_id", "policy", "policy_id", "exits_id", "benchmark", "group", "task", "V", "A", "D", "mode",
                   "episode", "seed", "success", "steps", "step_limit", "reward", "latency_ms", "render")
# schema v3 (controllers): the episodes' columns after EPISODE_COLUMNS; see migrate_v3_controllers
STATIC_CONTROLLER = "static"
CONTROLLER_COLUMNS = ("controller", "budget_counts", "chunk_budgets", "chunks", "controller_overhead_ms")
PROFILE_COLUMNS = ("run_id", "policy", "exits_id", "V", "A", "D", "device", "dtype", "gflops_profiler", "gflops_full",
                   "breakdown", "latency_median_ms", "latency_p10_ms", "latency_p90_ms", "peak_memory_mb",
                   "params_added", "inputs", "inputs_hash", "mode")
# schema v4: the profiles' column after PROFILE_COLUMNS; see migrate_v4_profile_identity
PROFILE_IDENTITY_COLUMNS = ("policy_id",)


def _statements(script: str) -> list[str]:
    return [st for st in script.split(";") if st.strip()]


def _insert_sql(table: str, columns: tuple[str, ...], verb: str = "INSERT") -> str:
    cols = ", ".join(f'"{c}"' for c in columns)
    return f"{verb} INTO {table} ({cols}) VALUES ({', '.join('?' for _ in columns)})"


def name_policy_id(policy: str) -> str:
    """The identity of a policy whose weights gave none (no revision, no hash): its name, marked as such."""
    return f"name:{policy}"


def policy_identity(policy: str, revision: str | None) -> str:
    """``policy_id`` of a policy: its revision / fingerprint / weights hash, else :func:`name_policy_id`."""
    return revision or name_policy_id(policy)


def default_step_limit(benchmark: str, group: str, task: str) -> int:
    """The benchmark's own episode limit for a task (lerobot's numbers); 0 for an unknown benchmark."""
    from eebench.envs.registry import BENCHMARKS, benchmark_spec

    if benchmark not in BENCHMARKS:
        return UNKNOWN_STEP_LIMIT
    return int(benchmark_spec(benchmark).episode_limit(group, task))


def _render_label(benchmark: str, render: str | None) -> str:
    from eebench.envs.look import render_label

    return render_label(benchmark, render)




@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode at one budget. ``latency_ms`` is the median inference time per chunk.

    ``policy`` is the name shown in reports; ``policy_id`` the weights' identity that keys the
    row (default :func:`name_policy_id`). ``render`` (default: the benchmark's stock look),
    ``mode`` and ``step_limit`` (default: the benchmark's own limit for the task) are part of the key.
    """

    policy: str
    exits_id: str
    benchmark: str
    group: str
    task: str
    budget: Budget
    episode: int
    seed: int
    success: bool
    steps: int | None = None
    reward: float | None = None
    latency_ms: float | None = None
    render: str | None = None
    mode: str = DEFAULT_MODE
    step_limit: int | None = None
    policy_id: str | None = None
    # schema v3 (controllers): see migrate_v3_controllers
    controller: str = STATIC_CONTROLLER
    budget_counts: dict[str, int] | None = None
    chunk_budgets: list[str] | None = None
    chunks: int | None = None
    controller_overhead_ms: float | None = None

    def row(self, run_id: int) -> tuple:
        """The ``episodes`` row in :data:`EPISODE_COLUMNS` order, defaults filled in."""
        b = self.budget
        step_limit = self.step_limit if self.step_limit is not None else default_step_limit(self.benchmark, self.group, self.task)
        return (
            run_id, self.policy, self.policy_id or name_policy_id(self.policy), self.exits_id or NO_EXITS,
            self.benchmark, self.group, self.task, b.V, b.A, b.D, check_mode(self.mode), int(self.episode),
            int(self.seed), int(bool(self.success)), self.steps, int(step_limit), self.reward, self.latency_ms,
            _render_label(self.benchmark, self.render),
        )

    def controller_row(self) -> tuple:
        """The v3 columns in :data:`CONTROLLER_COLUMNS` order."""
        return (self.controller or STATIC_CONTROLLER,
                None if self.budget_counts is None else json.dumps(self.budget_counts, sort_keys=True),
                None if self.chunk_budgets is None else json.dumps(self.chunk_budgets), self.chunks,
                self.controller_overhead_ms)


@dataclass(frozen=True)
class ProfileRecord:
    """Cost of one action chunk at one budget on one device/dtype for given inputs, in one mode.

    ``inputs`` describes what was fed (cameras, resolution, token counts, batch); its hash is part
    of the unique key so profiles of different inputs sit side by side, as is ``mode``. Like an
    episode, a profile is keyed by ``policy_id`` (the weights' identity, default
    :func:`name_policy_id`), so the costs of a checkpoint join its episodes however its path was typed.
    """

    policy: str
    exits_id: str
    budget: Budget
    device: str
    dtype: str
    gflops_profiler: float | None = None
    gflops_full: float | None = None
    breakdown: dict[str, Any] = field(default_factory=dict)
    latency_median_ms: float | None = None
    latency_p10_ms: float | None = None
    latency_p90_ms: float | None = None
    peak_memory_mb: float | None = None
    params_added: int | None = None
    inputs: dict[str, Any] = field(default_factory=dict)
    mode: str = DEFAULT_MODE
    policy_id: str | None = None

    @property
    def inputs_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def row(self, run_id: int) -> tuple:
        """The ``profile_records`` row in :data:`PROFILE_COLUMNS` order."""
        b = self.budget
        return (
            run_id, self.policy, self.exits_id or NO_EXITS, b.V, b.A, b.D, self.device, self.dtype,
            self.gflops_profiler, self.gflops_full, json.dumps(self.breakdown, sort_keys=True, default=str),
            self.latency_median_ms, self.latency_p10_ms, self.latency_p90_ms, self.peak_memory_mb,
            self.params_added, json.dumps(self.inputs, sort_keys=True, default=str), self.inputs_hash,
            check_mode(self.mode),
        )

    def identity_row(self) -> tuple:
        """The v4 columns in :data:`PROFILE_IDENTITY_COLUMNS` order."""
        return (self.policy_id or name_policy_id(self.policy),)


@dataclass(frozen=True)
class DistilMetric:
    """One logged distillation metric (e.g. a loss) of the exit at ``depth`` on ``axis``."""

    policy: str
    exits_id: str
    axis: str  # "vlm" or "expert"
    depth: int
    metric: str
    value: float
    step: int | None = None


# ---- migration ----------------------------------------------------------------------------------


def _v1_step_limit(run_extra: str | None, benchmark: str, group: str, task: str) -> int:
    """A v1 episode's limit: its eval run's ``--max-steps`` (kept in the run's extra), else the benchmark's own."""
    try:
        max_steps = json.loads(run_extra or "{}").get("max_steps")
    except ValueError:
        max_steps = None
    return int(max_steps) if max_steps else default_step_limit(benchmark, group, task)


def _v1_profile_mode(inputs: str | None) -> str:
    """v1 profiles kept ``--no-kv-synthesis`` as ``inputs["kv_synthesis"]``; nothing else existed then."""
    try:
        kv = json.loads(inputs or "{}").get("kv_synthesis", True)
    except ValueError:
        kv = True
    return "exits" if kv else "no-kv-synthesis"


def _rebuild(cur: sqlite3.Cursor, table: str, rows: list[tuple], columns: tuple[str, ...]) -> int:
    """SQLite's documented recipe for a changed UNIQUE key: new table, copy, drop, rename. Returns rows kept."""
    create = next(st for st in _statements(_SCHEMA) if f"EXISTS {table} (" in st)
    cur.execute(create.replace(f"EXISTS {table} (", f"EXISTS {table}_v2 ("))
    # Rows that v2's key makes identical (the same episode measured twice) keep the first.
    cur.executemany(_insert_sql(f"{table}_v2", ("id", *columns), "INSERT OR IGNORE"), rows)
    kept = cur.execute(f"SELECT COUNT(*) FROM {table}_v2").fetchone()[0]
    cur.execute(f"DROP TABLE {table}")
    cur.execute(f"ALTER TABLE {table}_v2 RENAME TO {table}")
    return kept


def migrate_v1(cur: sqlite3.Cursor) -> dict[str, int]:
    """Schema v1 -> v2 inside the caller's transaction; returns ``{table: rows kept}``.

    * ``runs`` gain ``pid``, ``host``, ``heartbeat_at`` (NULL for v1 runs: a v1 run still
      ``running`` reads as stale).
    * ``episodes`` gain ``mode`` (``exits``: v1 could run nothing else), ``step_limit`` (the
      eval run's ``max_steps``, else the benchmark's limit for the task) and ``policy_id`` (the
      run's ``policy_revision``, else ``name:<policy>``); ``render`` labels ``default`` and
      ``lerobot`` become the stock look's ``faithful@<size>``.
    * ``profile_records`` gain ``mode`` (``no-kv-synthesis`` where v1 kept
      ``inputs.kv_synthesis = false``, else ``exits``).
    """
    for column, kind in (("pid", "INTEGER"), ("host", "TEXT"), ("heartbeat_at", "TEXT")):
        cur.execute(f"ALTER TABLE runs ADD COLUMN {column} {kind}")
    cur.execute("DROP INDEX IF EXISTS episodes_by_benchmark")
    episodes = []
    for r in cur.execute(
        'SELECT e.id, e.run_id, e.policy, r.policy_revision, e.exits_id, e.benchmark, e."group", e.task, e.V, e.A, e.D, '
        "e.episode, e.seed, e.success, e.steps, r.extra, e.reward, e.latency_ms, e.render "
        "FROM episodes e LEFT JOIN runs r ON r.id = e.run_id ORDER BY e.id"
    ).fetchall():
        (id_, run, policy, revision, exits, bench, group, task, V, A, D, episode, seed, success, steps, extra,
         reward, latency, render) = tuple(r)
        episodes.append((id_, run, policy, policy_identity(policy, revision), exits, bench, group, task, V, A, D,
                         "exits", episode, seed, success, steps, _v1_step_limit(extra, bench, group, task),
                         reward, latency, _render_label(bench, render)))
    profiles = [
        (*tuple(r)[:-1], _v1_profile_mode(r["inputs"]))
        for r in cur.execute(
            "SELECT id, " + ", ".join(f'"{c}"' for c in PROFILE_COLUMNS[:-1]) + ", NULL AS mode FROM profile_records ORDER BY id"
        ).fetchall()
    ]
    kept = {
        "episodes": _rebuild(cur, "episodes", episodes, EPISODE_COLUMNS),
        "profile_records": _rebuild(cur, "profile_records", profiles, PROFILE_COLUMNS),
    }
    for statement in _statements(_SCHEMA):  # v2's index
        if "CREATE INDEX" in statement:
            cur.execute(statement)
    cur.execute("UPDATE schema_version SET version = 2")
    return kept


# ---- schema v3: controllers (helper `controllers`; stacks on v2, touches only `episodes`) ----------

def migrate_v3_controllers(cur: sqlite3.Cursor) -> None:
    """Episodes gain ``controller`` (in the UNIQUE key), ``budget_counts``, ``chunk_budgets``, ``chunks``, ``controller_overhead_ms``.

    ``controller`` is the canonical controller spec (``static`` for a fixed budget, the rows of
    every older version); ``budget_counts`` the JSON ``{"V,A,D": model runs}`` of a controller
    episode (every run it paid for), whose own V, A, D are then 0; ``chunk_budgets`` the JSON list
    of the budget executed at each chunk; ``chunks`` its action chunks; ``controller_overhead_ms``
    the controller's own time per chunk. SQLite cannot alter a UNIQUE constraint, so the table is
    rebuilt from its own CREATE statement (whatever earlier steps made of it) with the new columns
    and ``controller`` appended to its key, and its rows copied.
    """
    import re

    sql = cur.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'episodes'").fetchone()[0]
    cols = [r[1] for r in cur.execute("PRAGMA table_info(episodes)")]
    added = ("controller TEXT NOT NULL DEFAULT 'static', budget_counts TEXT, chunk_budgets TEXT, chunks INTEGER, "
             "controller_overhead_ms REAL")
    unique = re.search(r"UNIQUE\s*\(([^)]*)\)", sql)
    new_sql = sql[: unique.start()] + f"{added},\n    UNIQUE ({unique.group(1).strip()}, controller)" + sql[unique.end():]
    # after an earlier rebuild's RENAME, SQLite keeps the name quoted: CREATE TABLE "episodes" (...)
    new_sql = re.sub(r'CREATE TABLE( IF NOT EXISTS)? ["`]?episodes["`]?', "CREATE TABLE episodes_v3", new_sql, count=1)
    indexes = [r[0] for r in cur.execute("SELECT sql FROM sqlite_master WHERE type = 'index' AND tbl_name = 'episodes' AND sql IS NOT NULL")]
    quoted = ", ".join(f'"{c}"' for c in cols)
    cur.execute(new_sql)
    cur.execute(f"INSERT INTO episodes_v3 ({quoted}) SELECT {quoted} FROM episodes")
    cur.execute("DROP TABLE episodes")
    cur.execute("ALTER TABLE episodes_v3 RENAME TO episodes")
    for index in indexes:
        cur.execute(index)


# ---- schema v4: profiles keyed by the weights' identity ------------------------------------------

def _profile_identities(cur: sqlite3.Cursor) -> dict[str, str]:
    """policy string -> policy_id, for the strings the store ties to exactly one identity.

    The evidence is what eval runs and episodes recorded (``runs.policy_revision``,
    ``episodes.policy_id``); a string tied to several identities (weights retrained at the same
    path) is left out.
    """
    seen: dict[str, set[str]] = {}
    rows = cur.execute("SELECT policy, policy_revision FROM runs WHERE policy IS NOT NULL AND policy_revision IS NOT NULL "
                       "UNION SELECT policy, policy_id FROM episodes").fetchall()
    for policy, identity in rows:
        seen.setdefault(policy, set()).add(identity)
    return {policy: next(iter(ids)) for policy, ids in seen.items() if len(ids) == 1}


def migrate_v4_profile_identity(cur: sqlite3.Cursor) -> None:
    """Profiles gain ``policy_id``, which replaces ``policy`` in their UNIQUE key.

    Before, profiles were keyed by the policy as typed, so a checkpoint profiled as
    ``results/x/pretrained_model`` and evaluated as ``/abs/results/x/pretrained_model`` had costs
    that never met its episodes. A row's ``policy_id`` is its run's ``policy_revision``, else the
    one identity the store's eval runs and episodes give its policy string
    (:func:`_profile_identities`), else ``name:<policy>`` (re-profile to join such a row). Rows the
    new key makes identical keep the newest (a re-profile replaces, as it always did). The table
    is rebuilt from its own CREATE statement.
    """
    import re

    sql = cur.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'profile_records'").fetchone()[0]
    unique = re.search(r"UNIQUE\s*\(([^)]*)\)", sql)
    key = [c.strip() for c in unique.group(1).split(",")]
    key[key.index("policy")] = "policy_id"
    new_sql = (sql[: unique.start()] + "policy_id TEXT NOT NULL,\n    UNIQUE (" + ", ".join(key) + ")"
               + sql[unique.end():])
    new_sql = re.sub(r'CREATE TABLE( IF NOT EXISTS)? ["`]?profile_records["`]?', "CREATE TABLE profile_records_v4",
                     new_sql, count=1)
    identities = _profile_identities(cur)
    columns = ("id", *PROFILE_COLUMNS)
    rows = []
    for r in cur.execute("SELECT " + ", ".join(f'p."{c}"' for c in columns) + ", r.policy_revision "
                         "FROM profile_records p LEFT JOIN runs r ON r.id = p.run_id ORDER BY p.id").fetchall():
        *values, revision = tuple(r)
        policy = values[columns.index("policy")]
        rows.append((*values, revision or identities.get(policy) or name_policy_id(policy)))
    cur.execute(new_sql)
    cur.executemany(_insert_sql("profile_records_v4", (*columns, *PROFILE_IDENTITY_COLUMNS), "INSERT OR REPLACE"), rows)
    cur.execute("DROP TABLE profile_records")
    cur.execute("ALTER TABLE profile_records_v4 RENAME TO profile_records")


# target version -> the step that makes it from the one before
MIGRATIONS: dict[int, Callable[[sqlite3.Cursor], Any]] = {
    2: migrate_v1, 3: migrate_v3_controllers, 4: migrate_v4_profile_identity,
}


def upgrade(cur: sqlite3.Cursor, version: int) -> None:
    """Every step from ``version`` to :data:`SCHEMA_VERSION`, inside the caller's transaction."""
    for target in range(version + 1, SCHEMA_VERSION + 1):
        MIGRATIONS[target](cur)
        cur.execute("UPDATE schema_version SET version = ?", (target,))

# ---- end of the schema steps ----------------------------------------------------------------------------


def resolve_path(path: str | os.PathLike | None = None) -> Path:
    """The store path: ``path`` if given, else ``$EEBENCH_RESULTS``, else ``results/eebench.sqlite``."""
    if path:
        return Path(path)
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else DEFAULT_PATH


def _is_lock_error(err: sqlite3.OperationalError) -> bool:
    text = str(err).lower()
    return "locked" in text or "busy" in text


def _retry(fn: Callable[[], T]) -> T:
    """Run ``fn`` again while another process holds the write lock beyond the busy timeout."""
    deadline = time.monotonic() + RETRY_FOR_S
    delay = 0.01
    while True:
        try:
            return fn()
        except sqlite3.OperationalError as err:
            if not _is_lock_error(err) or time.monotonic() > deadline:
                raise
            # Jitter so two writers that collided do not collide again in lockstep.
            time.sleep(delay * (1 + random.random()))
            delay = min(delay * 2, 1.0)


@dataclass
class OpenRun:
    """The run a :meth:`ResultsStore.finishing` block finishes (``id`` None: not started yet)."""

    id: int | None
    """Run id from :meth:`ResultsStore.start_run`."""


class ResultsStore:
    """A handle on one results file. One handle per thread (sqlite3 connections are not shared)."""

    def __init__(self, path: Path, conn: sqlite3.Connection):
        self.path = path
        self._conn = conn

    # ---- opening -------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike | None = None, *, create: bool = True, readonly: bool | None = None) -> ResultsStore:
        """Open (and with ``create``, create) the store at :func:`resolve_path` ``(path)``.

        Readers pass ``create=False``: a missing file is an :class:`EEBenchError`, not a new empty
        store, and the handle is read-only (``readonly`` defaults to ``not create``): nothing is
        written to the file, not even a schema-v1 file's migration, which happens in memory.
        A writer's handle migrates a v1 file in place.
        """
        path = resolve_path(path)
        readonly = (not create) if readonly is None else readonly
        if not path.exists():
            if not create or readonly:
                raise EEBenchError(
                    f"no results store at {path}: run `eebench eval` or `eebench profile`, "
                    "or `eebench results import`, or point --results / EEBENCH_RESULTS at a store"
                )
            path.parent.mkdir(parents=True, exist_ok=True)
        elif path.is_dir():
            raise EEBenchError(f"results store {path} is a directory; give a .sqlite file path")
        try:
            if readonly:
                conn = sqlite3.connect(path.resolve().as_uri() + "?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S,
                                       isolation_level=None)
            else:
                # isolation_level=None: we issue BEGIN IMMEDIATE ourselves, so a transaction takes the
                # write lock up front instead of failing when it upgrades from a read lock.
                conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.OperationalError as err:
            raise EEBenchError(f"cannot open results store {path}: {err}") from None
        conn.row_factory = sqlite3.Row
        store = cls(path, conn)
        try:
            store._setup_readonly() if readonly else store._setup()
        except sqlite3.DatabaseError as err:
            store.close()
            raise EEBenchError(f"{path} is not an eebench results store: {err}") from None
        except BaseException:
            store.close()
            raise
        return store

    def _check_version(self, version: int | None) -> None:
        if version is not None and not 1 <= version <= SCHEMA_VERSION:
            raise EEBenchError(
                f"results store {self.path} has schema version {version}, this eebench reads "
                f"1 to {SCHEMA_VERSION}; upgrade eebench or use a new --results file"
            )

    def _setup_readonly(self) -> None:
        self._conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        row = self._conn.execute("SELECT version FROM schema_version").fetchone()
        version = None if row is None else row[0]
        if version is None:
            raise sqlite3.DatabaseError("no schema version")
        self._check_version(version)
        if version < SCHEMA_VERSION:
            # Read a migrated copy: the reader sees the current schema, the file stays as it is.
            memory = sqlite3.connect(":memory:", isolation_level=None)
            self._conn.backup(memory)
            self._conn.close()
            memory.row_factory = sqlite3.Row
            self._conn = memory
            with self._transaction() as cur:
                upgrade(cur, version)
            print(f"eebench: note: {self.path} is a schema-v{version} results store, read through a migrated copy in "
                  "memory; the next command that writes to it (eval, profile, distil, results import) migrates the file",
                  file=sys.stderr)

    def _setup(self) -> None:
        self._conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        # WAL lets readers (plots) run while an eval writes; switching modes needs a brief exclusive
        # lock, which the busy handler does not always wait for, hence the retry.
        _retry(lambda: self._conn.execute("PRAGMA journal_mode = WAL").fetchone())
        # NORMAL is durable across a killed process in WAL mode (only power loss can drop the tail).
        self._conn.execute("PRAGMA synchronous = NORMAL")
        self._conn.execute("PRAGMA foreign_keys = ON")

        def create() -> None:
            with self._transaction() as cur:
                # Statement by statement: executescript() would COMMIT our transaction early.
                cur.execute(_statements(_SCHEMA)[0])  # schema_version
                row = cur.execute("SELECT version FROM schema_version").fetchone()
                version = None if row is None else row[0]
                self._check_version(version)
                if version is None:  # a new file: v2's tables, then the later steps
                    for statement in _statements(_SCHEMA)[1:]:
                        cur.execute(statement)
                    cur.execute("INSERT INTO schema_version (version) VALUES (2)")
                    version = 2
                # Inside the same write transaction as the version check: two processes opening an
                # old file at once migrate it once; a failure leaves it as it was.
                upgrade(cur, version)
                for statement in _statements(_SCHEMA)[1:]:
                    cur.execute(statement)

        _retry(create)

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Cursor]:
        cur = self._conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            yield cur
        except BaseException:
            cur.execute("ROLLBACK")
            raise
        else:
            cur.execute("COMMIT")

    def _write(self, fn: Callable[[sqlite3.Cursor], T]) -> T:
        def attempt() -> T:
            with self._transaction() as cur:
                return fn(cur)

        return _retry(attempt)

    # ---- runs ----------------------------------------------------------------------------

    def start_run(
        self,
        kind: str,
        *,
        policy: str | None = None,
        policy_revision: str | None = None,
        exits_id: str = NO_EXITS,
        exits_hash: str | None = None,
        device: str | None = None,
        extra: dict[str, Any] | None = None,
        argv: list[str] | None = None,
    ) -> int:
        """Record the start of a run with its provenance; returns the run id for the record calls."""
        if kind not in RUN_KINDS:
            raise ValueError(f"run kind {kind!r} is not one of {RUN_KINDS}")
        prov = collect(device=device, argv=argv)
        row = {
            "kind": kind,
            "status": "running",
            "started_at": utc_now(),
            "policy": policy,
            "policy_revision": policy_revision,
            "exits_id": exits_id or NO_EXITS,
            "exits_hash": exits_hash,
            **prov,
            "extra": json.dumps(extra or {}, sort_keys=True, default=str),
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "heartbeat_at": utc_now(),
        }
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        return self._write(lambda cur: cur.execute(f"INSERT INTO runs ({cols}) VALUES ({marks})", list(row.values())).lastrowid)

    def finish_run(self, run_id: int, status: str = "ok") -> None:
        """Mark a run ``ok``, ``failed`` or ``interrupted`` and stamp its end time."""
        if status not in RUN_STATUSES:
            raise ValueError(f"run status {status!r} is not one of {RUN_STATUSES}")
        now = utc_now()
        self._write(
            lambda cur: cur.execute("UPDATE runs SET status = ?, ended_at = ?, heartbeat_at = ? WHERE id = ?",
                                    (status, now, now, run_id))
        )

    @contextmanager
    def finishing(self, run_id: int | None, kept: Callable[[], str] | None = None, resume: str = "") -> Iterator[OpenRun]:
        """Finish the run when the block ends: ``ok`` if it returns, ``failed`` if it raises, ``interrupted``
        on Ctrl-C or SIGTERM.

        With ``kept`` an interrupt becomes :class:`~eebench.errors.Interrupted` ("interrupted by SIGINT:
        <kept()> (<resume>)", exit status 130/143); without, the KeyboardInterrupt goes on as it is. A run
        started inside the block (on its first record, say) is named by setting the yielded handle's ``id``;
        while it is None there is nothing to finish.

            >>> import tempfile, os
            >>> store = ResultsStore.open(os.path.join(tempfile.mkdtemp(), "r.sqlite"))
            >>> run = store.start_run("eval")
            >>> with store.finishing(run, kept=lambda: "3 new episodes kept", resume="run it again"):
            ...     raise KeyboardInterrupt  # Ctrl-C during the rollouts
            Traceback (most recent call last):
            eebench.errors.Interrupted: interrupted by SIGINT: 3 new episodes kept (run it again)
            >>> store.runs()["status"].tolist()
            ['interrupted']
        """
        handle = OpenRun(run_id)
        try:
            yield handle
        except KeyboardInterrupt as err:
            if handle.id is not None:
                self.finish_run(handle.id, "interrupted")
            if kept is None:
                raise
            raise Interrupted(kept(), resume, signum_of(err)) from None
        except BaseException:
            if handle.id is not None:
                self.finish_run(handle.id, "failed")
            raise
        if handle.id is not None:
            self.finish_run(handle.id, "ok")

    def heartbeat(self, run_id: int) -> None:
        """Say the run is alive (records do this too): a long step without records should call it."""
        self._write(lambda cur: self._beat(cur, run_id))

    @staticmethod
    def _beat(cur: sqlite3.Cursor, run_id: int) -> None:
        cur.execute("UPDATE runs SET heartbeat_at = ? WHERE id = ?", (utc_now(), run_id))

    # ---- records -------------------------------------------------------------------------

    def add_episode(self, run_id: int, rec: EpisodeRecord) -> bool:
        """Store one episode in its own transaction; ``False`` when it was already stored."""
        return self.add_episodes(run_id, [rec]) == 1

    def add_episodes(self, run_id: int, recs: list[EpisodeRecord]) -> int:
        """Store several episodes in one transaction (imports); returns how many were new."""
        rows = [r.row(run_id) + r.controller_row() for r in recs]

        def insert(cur: sqlite3.Cursor) -> int:
            before = self._conn.total_changes
            cur.executemany(_insert_sql("episodes", EPISODE_COLUMNS + CONTROLLER_COLUMNS, "INSERT OR IGNORE"), rows)
            added = self._conn.total_changes - before
            self._beat(cur, run_id)
            return added

        return self._write(insert)

    def add_profile(self, run_id: int, rec: ProfileRecord) -> None:
        """Store a profile; an existing row with the same key is replaced (newest measurement wins)."""
        row = rec.row(run_id) + rec.identity_row()

        def insert(cur: sqlite3.Cursor) -> None:
            cur.execute(_insert_sql("profile_records", PROFILE_COLUMNS + PROFILE_IDENTITY_COLUMNS, "INSERT OR REPLACE"), row)
            self._beat(cur, run_id)

        self._write(insert)

    def add_distil_metric(self, run_id: int, rec: DistilMetric) -> None:
        """Store one distillation metric value."""
        if rec.axis not in ("vlm", "expert"):
            raise ValueError(f"distil axis {rec.axis!r} is not 'vlm' or 'expert'")
        self._write(
            lambda cur: cur.execute(
                "INSERT INTO distil_records (run_id, policy, exits_id, axis, depth, metric, value, step) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (run_id, rec.policy, rec.exits_id or NO_EXITS, rec.axis, rec.depth, rec.metric, float(rec.value), rec.step),
            )
        )

    # ---- resume --------------------------------------------------------------------------

    def finished_episodes(
        self,
        policy: str,
        exits_id: str,
        benchmark: str,
        task: str,
        budget: Budget,
        render: str | None = None,
        *,
        mode: str = DEFAULT_MODE,
        step_limit: int | None = None,
        policy_id: str | None = None,
        group: str = "",
        controller: str = STATIC_CONTROLLER,
    ) -> set[tuple[int, int]]:
        """``{(episode, seed)}`` already stored under this key (skip these when resuming).

        The key is the episodes' UNIQUE key without (episode, seed); left out, ``policy_id``,
        ``render`` and ``step_limit`` take the defaults :class:`EpisodeRecord` gives them
        (``group`` is needed for LIBERO's per-suite default limit).
        """
        probe = EpisodeRecord(policy, exits_id, benchmark, group, task, budget, 0, 0, False, render=render, mode=mode,
                              step_limit=step_limit, policy_id=policy_id)
        row = dict(zip(EPISODE_COLUMNS, probe.row(0)))
        key = ("policy_id", "exits_id", "benchmark", "task", "V", "A", "D", "mode", "render", "step_limit")
        rows = self._conn.execute(
            "SELECT episode, seed FROM episodes WHERE " + " AND ".join(f'"{k}" = ?' for k in (*key, "controller")),
            tuple(row[k] for k in key) + (controller,),
        ).fetchall()
        return {(r[0], r[1]) for r in rows}

    # ---- queries (pandas) ----------------------------------------------------------------

    def _frame(self, sql: str, params: tuple = ()) -> pd.DataFrame:
        import pandas as pd

        cur = self._conn.execute(sql, params)
        cols = [d[0] for d in cur.description]
        return pd.DataFrame([tuple(r) for r in cur.fetchall()], columns=cols)

    @staticmethod
    def _where(filters: dict[str, Any]) -> tuple[str, tuple]:
        parts = [(f'"{k}" = ?', v) for k, v in filters.items() if v is not None]
        if not parts:
            return "", ()
        return " WHERE " + " AND ".join(p for p, _ in parts), tuple(v for _, v in parts)

    def runs(self, kind: str | None = None) -> pd.DataFrame:
        """All runs (newest last) with provenance columns, episode/profile/distil row counts and ``state``.

        ``state`` is the status, except that a ``running`` run whose process is gone reads
        ``stale``: on this host, its pid no longer exists; on another host, no heartbeat for
        :data:`STALE_AFTER_S` seconds; with no pid at all (a schema-v1 run), always.
        """
        where, params = (" WHERE r.kind = ?", (kind,)) if kind else ("", ())
        df = self._frame(
            "SELECT r.*, "
            "(SELECT COUNT(*) FROM episodes e WHERE e.run_id = r.id) AS n_episodes, "
            "(SELECT COUNT(*) FROM profile_records p WHERE p.run_id = r.id) AS n_profiles, "
            "(SELECT COUNT(*) FROM distil_records d WHERE d.run_id = r.id) AS n_distil "
            f"FROM runs r{where} ORDER BY r.id",
            params,
        )
        df["state"] = [run_state(r["status"], r["pid"], r["host"], r["heartbeat_at"]) for _, r in df.iterrows()]
        return df

    def episodes(
        self,
        benchmark: str | None = None,
        policy: str | None = None,
        exits_id: str | None = None,
        task: str | None = None,
        render: str | None = None,
        mode: str | None = DEFAULT_MODE,
        step_limit: int | None = None,
        policy_id: str | None = None,
        controller: str | None = STATIC_CONTROLLER,
    ) -> pd.DataFrame:
        """Episode rows of one mode (``mode=None``: every mode), optionally filtered; ``success`` as bool.

        By default only fixed-budget rows (``controller='static'``); ``controller=None`` gives all.
        """
        where, params = self._where(
            {"benchmark": benchmark, "policy": policy, "exits_id": exits_id, "task": task, "render": render,
             "mode": None if mode is None else check_mode(mode), "step_limit": step_limit, "policy_id": policy_id,
             "controller": controller}
        )
        df = self._frame(f"SELECT * FROM episodes{where} ORDER BY id", params)
        df["success"] = df["success"].astype(bool)
        return df

    def profiles(self, policy: str | None = None, exits_id: str | None = None, device: str | None = None,
                 mode: str | None = DEFAULT_MODE, policy_id: str | None = None) -> pd.DataFrame:
        """Profile rows of one mode (``mode=None``: every mode); ``breakdown`` and ``inputs`` as JSON text."""
        where, params = self._where({"policy": policy, "exits_id": exits_id, "device": device,
                                     "mode": None if mode is None else check_mode(mode), "policy_id": policy_id})
        return self._frame(f"SELECT * FROM profile_records{where} ORDER BY id", params)

    def distil_metrics(self, policy: str | None = None, exits_id: str | None = None) -> pd.DataFrame:
        """Distillation metric rows."""
        where, params = self._where({"policy": policy, "exits_id": exits_id})
        return self._frame(f"SELECT * FROM distil_records{where} ORDER BY id", params)

    def benchmarks(self, mode: str | None = None) -> list[str]:
        """Benchmarks that have at least one episode (of ``mode``, when given)."""
        where, params = self._where({"mode": mode})
        return [r[0] for r in self._conn.execute(f"SELECT DISTINCT benchmark FROM episodes{where} ORDER BY benchmark", params)]

    def modes(self, table: str = "episodes") -> list[str]:
        """The modes that have rows in ``episodes`` or ``profile_records``, in :data:`~eebench.mode.MODES` order."""
        if table not in ("episodes", "profile_records"):
            raise ValueError(f"table {table!r} has no mode")
        have = {r[0] for r in self._conn.execute(f"SELECT DISTINCT mode FROM {table}")}
        return [m for m in MODES if m in have]

    def count(self, table: str) -> int:
        """Row count of one of the store's tables."""
        if table not in ("runs", "episodes", "profile_records", "distil_records"):
            raise ValueError(f"unknown table {table!r}")
        return self._conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]

    def integrity_ok(self) -> bool:
        """SQLite's own consistency check of the file."""
        return self._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def run_state(status: str, pid: int | None, host: str | None, heartbeat_at: str | None, now: float | None = None) -> str:
    """``status``, or ``stale`` for a ``running`` run whose process is gone (see :meth:`ResultsStore.runs`)."""
    if status != "running":
        return status
    if pid is None or pid != pid:  # NULL (pandas NaN): a run recorded before pids were kept
        return "stale"
    if host == socket.gethostname():
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return "stale"
        except PermissionError:
            pass  # another user's live process
        return "running"
    from datetime import datetime

    if not heartbeat_at:
        return "stale"
    age = (now if now is not None else time.time()) - datetime.fromisoformat(heartbeat_at).timestamp()
    return "running" if age < STALE_AFTER_S else "stale"
