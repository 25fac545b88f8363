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
is in :meth:`ResultsStore.finished_episodes`.

Schema (version 1)
------------------

============================  ===============================================================
table / column                meaning
============================  ===============================================================
``schema_version.version``    integer schema version of this file (1)
``runs.id``                   run id (``INTEGER PRIMARY KEY``), referenced by the record tables
``runs.kind``                 ``profile`` | ``eval`` | ``distil`` | ``import``
``runs.status``               ``running`` until :meth:`finish_run`: ``ok``, ``failed``, ``interrupted``
``runs.started_at/ended_at``  UTC ISO 8601
``runs.policy``               policy id (preset name, hub id or directory)
``runs.policy_revision``      hub revision or weights hash of the policy
``runs.exits_id``             exits checkpoint id (``none`` for the plain policy)
``runs.exits_hash``           hash of the exits weights, when there are any
``runs.device``               device in words, given by the caller
``runs.eebench_version``      eebench version; ``git_revision`` its source revision (+dirty)
``runs.lerobot_version`` ...  ``lerobot``, ``torch``, ``transformers`` versions (package metadata)
``runs.command``              the command line (``sys.argv``)
``runs.extra``                JSON object with anything else the command wants to keep
``profile_records``           one row per (policy, exits_id, V, A, D, device, dtype, inputs_hash):
                              ``gflops_profiler`` (torch-profiler convention, the paper's),
                              ``gflops_full`` (complete count), ``breakdown`` JSON,
                              ``latency_median_ms``/``latency_p10_ms``/``latency_p90_ms``,
                              ``peak_memory_mb``, ``params_added``, ``inputs`` JSON; a re-profile of
                              the same key replaces the row (newest measurement wins)
``episodes``                  one row per episode: policy, exits_id, benchmark, ``group`` (Meta-World
                              difficulty or LIBERO suite), task, V, A, D, episode, seed, success
                              (0/1), steps, reward, ``latency_ms`` (median inference latency per
                              action chunk), ``render`` (the camera look), run_id; UNIQUE on
                              (policy, exits_id, benchmark, task, V, A, D, episode, seed, render),
                              inserted with ``INSERT OR IGNORE`` so a re-run is idempotent
``episodes`` (v3)             ``controller`` (canonical spec, ``static`` for a fixed budget; in the
                              UNIQUE key), ``budget_counts`` JSON ``{"V,A,D": runs}``, ``chunk_budgets``, ``chunks``,
                              ``controller_overhead_ms``: see :func:`migrate_v3_controllers`
``distil_records``            run_id, policy, exits_id, ``axis`` (``vlm``/``expert``), depth,
                              metric, value, step
============================  ===============================================================

``exits_id`` and ``render`` are ``NOT NULL`` (``"none"`` and ``"default"`` when not given)
because SQLite treats NULLs as distinct in UNIQUE keys, which would defeat idempotency.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.provenance import collect, utc_now

if TYPE_CHECKING:
    import pandas as pd

SCHEMA_VERSION = 3  # 2: run modes (helper `store`), 3: controllers (below)
DEFAULT_PATH = Path("results") / "eebench.sqlite"
ENV_VAR = "EEBENCH_RESULTS"
RUN_KINDS = ("profile", "eval", "distil", "import")
RUN_STATUSES = ("running", "ok", "failed", "interrupted")
NO_EXITS = "none"
DEFAULT_RENDER = "default"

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
    extra TEXT NOT NULL DEFAULT '{}'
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
    UNIQUE (policy, exits_id, V, A, D, device, dtype, inputs_hash)
);
CREATE TABLE IF NOT EXISTS episodes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    policy TEXT NOT NULL,
    exits_id TEXT NOT NULL,
    benchmark TEXT NOT NULL,
    "group" TEXT NOT NULL,
    task TEXT NOT NULL,
    V INTEGER NOT NULL, A INTEGER NOT NULL, D INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    success INTEGER NOT NULL CHECK (success IN (0, 1)),
    steps INTEGER,
    reward REAL,
    latency_ms REAL,
    render TEXT NOT NULL,
    UNIQUE (policy, exits_id, benchmark, task, V, A, D, episode, seed, render)
);
CREATE INDEX IF NOT EXISTS episodes_by_benchmark ON episodes (benchmark, policy, exits_id);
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


# ---- schema v3: controllers (helper `controllers`; stacks on v2, touches only `episodes`) ----------

STATIC_CONTROLLER = "static"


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
    new_sql = re.sub(r"CREATE TABLE( IF NOT EXISTS)? episodes", "CREATE TABLE episodes_v3", new_sql, count=1)
    indexes = [r[0] for r in cur.execute("SELECT sql FROM sqlite_master WHERE type = 'index' AND tbl_name = 'episodes' AND sql IS NOT NULL")]
    quoted = ", ".join(f'"{c}"' for c in cols)
    cur.execute(new_sql)
    cur.execute(f"INSERT INTO episodes_v3 ({quoted}) SELECT {quoted} FROM episodes")
    cur.execute("DROP TABLE episodes")
    cur.execute("ALTER TABLE episodes_v3 RENAME TO episodes")
    for index in indexes:
        cur.execute(index)


MIGRATIONS: dict[int, Callable[[sqlite3.Cursor], None]] = {3: migrate_v3_controllers}

# ---- end of schema v3 ----------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode at one budget. ``latency_ms`` is the median inference time per chunk."""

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
    render: str = DEFAULT_RENDER
    # schema v3 (controllers): see migrate_v3_controllers
    controller: str = STATIC_CONTROLLER
    budget_counts: dict[str, int] | None = None
    chunk_budgets: list[str] | None = None
    chunks: int | None = None
    controller_overhead_ms: float | None = None


@dataclass(frozen=True)
class ProfileRecord:
    """Cost of one action chunk at one budget on one device/dtype for given inputs.

    ``inputs`` describes what was fed (cameras, resolution, token counts, batch); its hash is part
    of the unique key so profiles of different inputs sit side by side.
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

    @property
    def inputs_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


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


class ResultsStore:
    """A handle on one results file. One handle per thread (sqlite3 connections are not shared)."""

    def __init__(self, path: Path, conn: sqlite3.Connection):
        self.path = path
        self._conn = conn

    # ---- opening -------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike | None = None, *, create: bool = True) -> ResultsStore:
        """Open (and with ``create``, create) the store at :func:`resolve_path` ``(path)``.

        Readers pass ``create=False``: a missing file is an :class:`EEBenchError`, not a new empty store.
        """
        path = resolve_path(path)
        if not path.exists():
            if not create:
                raise EEBenchError(
                    f"no results store at {path}: run `eebench eval` or `eebench profile`, "
                    "or `eebench results import`, or point --results / EEBENCH_RESULTS at a store"
                )
            path.parent.mkdir(parents=True, exist_ok=True)
        elif path.is_dir():
            raise EEBenchError(f"results store {path} is a directory; give a .sqlite file path")
        try:
            # isolation_level=None: we issue BEGIN IMMEDIATE ourselves, so a transaction takes the
            # write lock up front instead of failing when it upgrades from a read lock.
            conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.OperationalError as err:
            raise EEBenchError(f"cannot open results store {path}: {err}") from None
        conn.row_factory = sqlite3.Row
        store = cls(path, conn)
        try:
            store._setup()
        except sqlite3.DatabaseError as err:
            conn.close()
            raise EEBenchError(f"{path} is not an eebench results store: {err}") from None
        return store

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
                for statement in filter(str.strip, _SCHEMA.split(";")):
                    cur.execute(statement)
                row = cur.execute("SELECT version FROM schema_version").fetchone()
                if row is None:  # a new file: the version-1 tables above, then every step
                    cur.execute("INSERT INTO schema_version (version) VALUES (1)")
                    row = (1,)
                if row[0] > SCHEMA_VERSION:
                    raise EEBenchError(
                        f"results store {self.path} has schema version {row[0]}, this eebench reads "
                        f"{SCHEMA_VERSION}; use a new --results file"
                    )
                for version in range(row[0] + 1, SCHEMA_VERSION + 1):
                    if version in MIGRATIONS:  # in the same transaction: all steps or none
                        MIGRATIONS[version](cur)
                    cur.execute("UPDATE schema_version SET version = ?", (version,))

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
        }
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        return self._write(lambda cur: cur.execute(f"INSERT INTO runs ({cols}) VALUES ({marks})", list(row.values())).lastrowid)

    def finish_run(self, run_id: int, status: str = "ok") -> None:
        """Mark a run ``ok``, ``failed`` or ``interrupted`` and stamp its end time."""
        if status not in RUN_STATUSES:
            raise ValueError(f"run status {status!r} is not one of {RUN_STATUSES}")
        self._write(
            lambda cur: cur.execute("UPDATE runs SET status = ?, ended_at = ? WHERE id = ?", (status, utc_now(), run_id))
        )

    # ---- records -------------------------------------------------------------------------

    def add_episode(self, run_id: int, rec: EpisodeRecord) -> bool:
        """Store one episode in its own transaction; ``False`` when it was already stored."""
        return self.add_episodes(run_id, [rec]) == 1

    def add_episodes(self, run_id: int, recs: list[EpisodeRecord]) -> int:
        """Store several episodes in one transaction (imports); returns how many were new."""
        rows = [
            (
                run_id, r.policy, r.exits_id or NO_EXITS, r.benchmark, r.group, r.task,
                r.budget.V, r.budget.A, r.budget.D, int(r.episode), int(r.seed), int(bool(r.success)),
                r.steps, r.reward, r.latency_ms, r.render or DEFAULT_RENDER,
                r.controller or STATIC_CONTROLLER, None if r.budget_counts is None else json.dumps(r.budget_counts, sort_keys=True),
                None if r.chunk_budgets is None else json.dumps(r.chunk_budgets), r.chunks, r.controller_overhead_ms,
            )
            for r in recs
        ]

        def insert(cur: sqlite3.Cursor) -> int:
            before = self._conn.total_changes
            cur.executemany(
                'INSERT OR IGNORE INTO episodes (run_id, policy, exits_id, benchmark, "group", task, V, A, D, '
                "episode, seed, success, steps, reward, latency_ms, render, "
                "controller, budget_counts, chunk_budgets, chunks, controller_overhead_ms) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
            return self._conn.total_changes - before

        return self._write(insert)

    def add_profile(self, run_id: int, rec: ProfileRecord) -> None:
        """Store a profile; an existing row with the same key is replaced (newest measurement wins)."""
        b = rec.budget
        values = (
            run_id, rec.policy, rec.exits_id or NO_EXITS, b.V, b.A, b.D, rec.device, rec.dtype,
            rec.gflops_profiler, rec.gflops_full, json.dumps(rec.breakdown, sort_keys=True, default=str),
            rec.latency_median_ms, rec.latency_p10_ms, rec.latency_p90_ms, rec.peak_memory_mb,
            rec.params_added, json.dumps(rec.inputs, sort_keys=True, default=str), rec.inputs_hash,
        )
        self._write(
            lambda cur: cur.execute(
                "INSERT OR REPLACE INTO profile_records (run_id, policy, exits_id, V, A, D, device, dtype, "
                "gflops_profiler, gflops_full, breakdown, latency_median_ms, latency_p10_ms, latency_p90_ms, "
                "peak_memory_mb, params_added, inputs, inputs_hash) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                values,
            )
        )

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
        render: str = DEFAULT_RENDER,
        controller: str = STATIC_CONTROLLER,
    ) -> set[tuple[int, int]]:
        """``{(episode, seed)}`` already stored for this policy/exits/task/budget/render/controller: skip these."""
        rows = self._conn.execute(
            "SELECT episode, seed FROM episodes WHERE policy = ? AND exits_id = ? AND benchmark = ? "
            "AND task = ? AND V = ? AND A = ? AND D = ? AND render = ? AND controller = ?",
            (policy, exits_id or NO_EXITS, benchmark, task, budget.V, budget.A, budget.D, render or DEFAULT_RENDER,
             controller),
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
        """All runs (newest last) with provenance columns and episode/profile/distil row counts."""
        where, params = (" WHERE r.kind = ?", (kind,)) if kind else ("", ())
        return self._frame(
            "SELECT r.*, "
            "(SELECT COUNT(*) FROM episodes e WHERE e.run_id = r.id) AS n_episodes, "
            "(SELECT COUNT(*) FROM profile_records p WHERE p.run_id = r.id) AS n_profiles, "
            "(SELECT COUNT(*) FROM distil_records d WHERE d.run_id = r.id) AS n_distil "
            f"FROM runs r{where} ORDER BY r.id",
            params,
        )

    def episodes(
        self,
        benchmark: str | None = None,
        policy: str | None = None,
        exits_id: str | None = None,
        task: str | None = None,
        render: str | None = None,
        controller: str | None = STATIC_CONTROLLER,
    ) -> pd.DataFrame:
        """Episode rows, optionally filtered; ``success`` as bool, budget as V, A, D columns.

        By default only fixed-budget rows (``controller='static'``); ``controller=None`` gives all.
        """
        where, params = self._where(
            {"benchmark": benchmark, "policy": policy, "exits_id": exits_id, "task": task, "render": render,
             "controller": controller}
        )
        df = self._frame(f"SELECT * FROM episodes{where} ORDER BY id", params)
        df["success"] = df["success"].astype(bool)
        return df

    def profiles(self, policy: str | None = None, exits_id: str | None = None, device: str | None = None) -> pd.DataFrame:
        """Profile rows (``breakdown`` and ``inputs`` as JSON text)."""
        where, params = self._where({"policy": policy, "exits_id": exits_id, "device": device})
        return self._frame(f"SELECT * FROM profile_records{where} ORDER BY id", params)

    def distil_metrics(self, policy: str | None = None, exits_id: str | None = None) -> pd.DataFrame:
        """Distillation metric rows."""
        where, params = self._where({"policy": policy, "exits_id": exits_id})
        return self._frame(f"SELECT * FROM distil_records{where} ORDER BY id", params)

    def benchmarks(self) -> list[str]:
        """Benchmarks that have at least one episode."""
        return [r[0] for r in self._conn.execute("SELECT DISTINCT benchmark FROM episodes ORDER BY benchmark")]

    def count(self, table: str) -> int:
        """Row count of one of the store's tables."""
        if table not in ("runs", "episodes", "profile_records", "distil_records"):
            raise ValueError(f"unknown table {table!r}")
        return self._conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]

    def integrity_ok(self) -> bool:
        """SQLite's own consistency check of the file."""
        return self._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
