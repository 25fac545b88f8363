"""The store's tables, as SQL, and the column orders the records write in.

Editing anything here changes files already on users' disks: see the package docstring
(:mod:`eebench.store`) for which edits need a migration and how to write one.

Schema (version 8)
------------------

============================  ===============================================================
table / column                meaning
============================  ===============================================================
``schema_version.version``    integer schema version of this file (8)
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
``episodes`` (v5)             a controller episode's V, A, D are NULL (it ran no one budget); the
                              key is the unique index ``episodes_key`` (V, A, D as ``IFNULL(V, -1)``)
                              and a CHECK allows NULLs only there: see :func:`migrate_v5_controller_budgets`
``episodes`` (v6)             ``budget_work`` JSON ``{"V,A,D": {phase: share}}``, what a controller's
                              runs computed (not reused): see :func:`migrate_v6_budget_work`
``episodes`` (v7)             the execution condition, in the key: ``execution`` (``sync``, ``async``,
                              ``rtc``), ``latency_model`` (``none`` under sync, else ``ms:X``,
                              ``table:<hash>``, ``profile:<device>:<hash>``), ``latency_scale``,
                              ``control_hz``, ``executed_horizon``; and ``chunk_delays`` (JSON list
                              of each chunk's delay d in control steps), ``stale_chunks`` (chunks
                              whose d reached the chunk size): see :func:`migrate_v7_execution`
``profile_records`` (v8)     ``gflops_fvcore``: fvcore's count (one FLOP per multiply-add); NULL for
                              rows profiled before it was counted: see :func:`migrate_v8_fvcore`
``distil_records``            run_id, policy, exits_id, ``axis`` (``vlm``/``expert``), depth,
                              metric, value, step
============================  ===============================================================

Key columns are ``NOT NULL`` because SQLite treats NULLs as distinct in UNIQUE keys, which
would defeat idempotency; V, A, D, NULL for a controller's episodes, enter the key as
``IFNULL(V, -1)``. A record that leaves them out gets: ``exits_id`` ``none``, ``mode``
``exits``, ``render`` the benchmark's stock look (``faithful@480`` on Meta-World,
``faithful@256`` on LIBERO), ``step_limit`` the benchmark's own limit for the task (Meta-World
500, LIBERO per suite; 0 for a benchmark eebench does not know), ``policy_id`` ``name:<policy>``.
"""

from __future__ import annotations

SCHEMA_VERSION = 8  # 2: run modes, policy_id, step_limit (migrate_v1); 3: controllers (migrate_v3_controllers);
# 4: profiles keyed by policy_id (migrate_v4_profile_identity); 5: controller episodes store no budget
# (migrate_v5_controller_budgets); 6: controllers' work (migrate_v6_budget_work); 7: execution modes
# (migrate_v7_execution); 8: fvcore's count (migrate_v8_fvcore)
NO_EXITS = "none"
STATIC_CONTROLLER = "static"  # the controller of a fixed-budget episode (schema v3)
UNKNOWN_STEP_LIMIT = 0  # a benchmark eebench does not know: its own limit cannot be looked up

# The v2 tables: a new file is created from this and then stepped to SCHEMA_VERSION by the
# migrations, so a new file and a migrated one are made by the same statements.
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
CONTROLLER_COLUMNS = ("controller", "budget_counts", "chunk_budgets", "chunks", "controller_overhead_ms")
# schema v6: the episodes' column after CONTROLLER_COLUMNS; see migrate_v6_budget_work
WORK_COLUMNS = ("budget_work",)
# schema v7: the episodes' columns after WORK_COLUMNS; see migrate_v7_execution
EXECUTION_KEY = ("execution", "latency_model", "latency_scale", "control_hz", "executed_horizon")
"""The execution condition's key columns (:meth:`eebench.execution.Execution.key`)."""
EXECUTION_COLUMNS = (*EXECUTION_KEY, "chunk_delays", "stale_chunks")
PROFILE_COLUMNS = ("run_id", "policy", "exits_id", "V", "A", "D", "device", "dtype", "gflops_profiler", "gflops_full",
                   "breakdown", "latency_median_ms", "latency_p10_ms", "latency_p90_ms", "peak_memory_mb",
                   "params_added", "inputs", "inputs_hash", "mode")
# schema v4: the profiles' column after PROFILE_COLUMNS; see migrate_v4_profile_identity
PROFILE_IDENTITY_COLUMNS = ("policy_id",)
# schema v8: the profiles' column after PROFILE_IDENTITY_COLUMNS; see migrate_v8_fvcore
PROFILE_FVCORE_COLUMNS = ("gflops_fvcore",)
# a report's --flops convention -> the profile column of its total (the key of its phases in ``breakdown``)
GFLOPS_COLUMNS = {"profiler": "gflops_profiler", "full": "gflops_full", "fvcore": "gflops_fvcore"}


def _statements(script: str) -> list[str]:
    return [st for st in script.split(";") if st.strip()]


def _insert_sql(table: str, columns: tuple[str, ...], verb: str = "INSERT") -> str:
    cols = ", ".join(f'"{c}"' for c in columns)
    return f"{verb} INTO {table} ({cols}) VALUES ({', '.join('?' for _ in columns)})"

