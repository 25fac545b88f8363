"""The store's handle: opening (and migrating) a file, runs, writes with retry, resume sets, queries."""

from __future__ import annotations

import json
import logging
import numbers
import os
import random
import socket
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from eebench.budget import Budget
from eebench.errors import EEBenchError, Interrupted, signum_of
from eebench.mode import DEFAULT_MODE, MODES
from eebench.mode import check as check_mode
from eebench.outputs import disk_full_error, free_bytes, full_or_io_error, is_disk_full, is_disk_io_error, size_text
from eebench.provenance import collect, utc_now
from eebench.store.migrations import upgrade
from eebench.store.records import DistilMetric, EpisodeRecord, ProfileRecord
from eebench.store.schema import (
    _SCHEMA,
    CONTROLLER_COLUMNS,
    EPISODE_COLUMNS,
    EXECUTION_COLUMNS,
    EXECUTION_KEY,
    NO_EXITS,
    PROFILE_COLUMNS,
    PROFILE_FVCORE_COLUMNS,
    PROFILE_IDENTITY_COLUMNS,
    SCHEMA_VERSION,
    STATIC_CONTROLLER,
    WORK_COLUMNS,
    _insert_sql,
    _statements,
)

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

DEFAULT_PATH = Path("results") / "eebench.sqlite"
ENV_VAR = "EEBENCH_RESULTS"
RUN_KINDS = ("profile", "eval", "distil", "import")
RUN_STATUSES = ("running", "ok", "failed", "interrupted")
# A running run on another host whose heartbeat is older than this reads as stale (on this host
# the pid answers instead): episodes refresh it, and the slowest (pi0.5 on LIBERO on a CPU) take minutes.
STALE_AFTER_S = 30 * 60

# How long one statement waits for another process's lock, and how long the retry loop around a
# whole transaction keeps trying before giving up (a long eval can hold the file for a moment).
BUSY_TIMEOUT_S = 30.0
RETRY_FOR_S = 120.0

T = TypeVar("T")


def resolve_path(path: str | os.PathLike | None = None) -> Path:
    """The store path: ``path`` if given, else ``$EEBENCH_RESULTS``, else ``results/eebench.sqlite``."""
    if path:
        return Path(path)
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else DEFAULT_PATH


def disk_trouble(err: sqlite3.Error, path: Path, doing: str = "write", flag: str = "--results") -> EEBenchError | None:
    """The one line for SQLite failing on a full disk or an I/O error (None for anything else:
    corruption, a foreign file). A full disk is never called damage: the store is intact, and a user
    told otherwise may delete a good store."""
    if full_or_io_error(err, path):
        free = free_bytes(path)
        room = "" if free is None else f", {size_text(free)} free"
        if doing == "create":
            return EEBenchError(f"cannot create results store {path}: the disk is full{room}; nothing was written: "
                                f"free some space there, or choose another {flag}")
        why = (f" (reading a WAL store makes {path.name}-shm beside it)" if doing == "read" else "")
        return EEBenchError(f"cannot {doing} results store {path}: the disk is full{room}{why}; the store is "
                            "intact: free some space there and run the command again")
    if is_disk_io_error(err):
        return EEBenchError(f"cannot {doing} results store {path}: {err} (the disk refused a {doing}, the file is "
                            "not damaged by it; check the file system, then run the command again)")
    return None


def _is_lock_error(err: sqlite3.OperationalError) -> bool:
    text = str(err).lower()
    return "locked" in text or "busy" in text


def _retry[R](fn: Callable[[], R]) -> R:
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
    def open(
        cls, path: str | os.PathLike | None = None, *, create: bool = True, readonly: bool | None = None,
        flag: str = "--results",
    ) -> ResultsStore:
        """Open (and with ``create``, create) the store at :func:`resolve_path` ``(path)``.

        Readers pass ``create=False``: a missing file is an :class:`EEBenchError`, not a new empty
        store, and the handle is read-only (``readonly`` defaults to ``not create``): nothing is
        written to the file, not even a schema-v1 file's migration, which happens in memory.
        A writer's handle migrates a v1 file in place. ``flag`` is the option that named the file
        (in the line for a store that cannot be created).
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
            cls._create(path, flag)
        elif path.is_dir():
            raise EEBenchError(f"results store {path} is a directory; give a .sqlite file path")
        why = foreign(path)
        if why:  # another program's file is left as it is: not migrated, not given eebench's tables
            raise EEBenchError(f"{path} is not an eebench results store ({why}); point --results at an eebench "
                               "store, or at a new file to create one")
        try:
            if readonly:
                conn = sqlite3.connect(path.resolve().as_uri() + "?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S,
                                       isolation_level=None)
            else:
                # isolation_level=None: we issue BEGIN IMMEDIATE ourselves, so a transaction takes the
                # write lock up front instead of failing when it upgrades from a read lock.
                conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.OperationalError as err:
            raise disk_trouble(err, path, "read" if readonly else "write") or EEBenchError(
                f"cannot open results store {path}: {err} (give a readable --results)") from None
        conn.row_factory = sqlite3.Row
        store = cls(path, conn)
        try:
            store._setup_readonly() if readonly else store._setup()
        except sqlite3.DatabaseError as err:
            store.close()
            raise disk_trouble(err, path, "read" if readonly else "write") or EEBenchError(
                f"{path} is not an eebench results store ({err}); point --results at an eebench "
                "store, or at a new file to create one") from None
        except BaseException:
            store.close()
            raise
        return store

    @classmethod
    def _create(cls, path: Path, flag: str = "--results") -> None:
        """A new store at ``path``, made whole under a temporary name and then linked in place, so
        an existing file is always a complete store (a writer racing this one opens the winner's).
        The temporary name is this call's own: threads of one process (a server storing two
        sessions' episodes at once) must not build, link and delete one shared file."""
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.new")
        try:
            store = cls(tmp, sqlite3.connect(str(tmp), timeout=BUSY_TIMEOUT_S, isolation_level=None))
            try:
                store._setup()
            finally:
                store.close()
            try:
                os.link(tmp, path)
            except FileExistsError:
                pass
        except OSError as err:
            if is_disk_full(err):
                raise disk_full_error("the results store", path, fix="free some space there, or choose another "
                                      f"{flag}") from None
            raise EEBenchError(
                f"cannot create results store {path}: {err.strerror} (choose another {flag})"
            ) from None
        except sqlite3.Error as err:
            raise disk_trouble(err, path, "create", flag) or EEBenchError(
                f"cannot create results store {path}: {err} (choose another {flag})") from None
        finally:
            for leftover in (tmp, tmp.with_name(tmp.name + "-wal"), tmp.with_name(tmp.name + "-shm")):
                leftover.unlink(missing_ok=True)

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
            log.info(
                "%s is a schema-v%d results store, read through a migrated copy in memory; the next command "
                "that writes to it (eval, profile, distil, results import) migrates the file",
                self.path,
                version,
            )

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
            if self._conn.in_transaction:  # SQLite may have rolled back already (a full disk's SQLITE_FULL)
                cur.execute("ROLLBACK")
            raise
        else:
            cur.execute("COMMIT")

    def _write(self, fn: Callable[[sqlite3.Cursor], T]) -> T:
        def attempt() -> T:
            with self._transaction() as cur:
                return fn(cur)

        try:
            return _retry(attempt)
        except sqlite3.OperationalError as err:  # the transaction rolled back: nothing of it was written
            raise disk_trouble(err, self.path) or err from None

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
        row = self._run_row(kind, policy, policy_revision, exits_id, exits_hash, device, extra, argv)
        return self._write(lambda cur: self._insert_run(cur, row))

    def import_run(self, records: list[EpisodeRecord], **run: Any) -> tuple[int, int]:
        """A finished run of kind ``import`` and its episodes in one transaction, so a failed import
        (a full disk, Ctrl-C) leaves not even its run; ``run``: :meth:`start_run`'s keywords.
        Returns (run id, new episodes)."""
        for rec in records:
            check_episode_types(rec)
        row = self._run_row("import", **run)

        def insert(cur: sqlite3.Cursor) -> tuple[int, int]:
            run_id = self._insert_run(cur, row)
            added = self._insert_episodes(cur, run_id, records)
            now = utc_now()
            cur.execute("UPDATE runs SET status = 'ok', ended_at = ?, heartbeat_at = ? WHERE id = ?",
                        (now, now, run_id))
            return run_id, added

        return self._write(insert)

    @staticmethod
    def _insert_run(cur: sqlite3.Cursor, row: dict) -> int:
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        return cur.execute(f"INSERT INTO runs ({cols}) VALUES ({marks})", list(row.values())).lastrowid

    @staticmethod
    def _run_row(kind: str, policy: str | None = None, policy_revision: str | None = None, exits_id: str = NO_EXITS,
                 exits_hash: str | None = None, device: str | None = None, extra: dict[str, Any] | None = None,
                 argv: list[str] | None = None) -> dict:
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
        return row

    def describe_run(
        self,
        run_id: int,
        *,
        policy: str | None = None,
        policy_revision: str | None = None,
        exits_id: str | None = None,
        exits_hash: str | None = None,
        extra: dict | None = None,
    ) -> None:
        """Fill in what a run learnt about itself once it ran (a distillation's exits); None keeps a column."""
        row = {
            "policy": policy,
            "policy_revision": policy_revision,
            "exits_id": exits_id,
            "exits_hash": exits_hash,
            "extra": None if extra is None else json.dumps(extra, sort_keys=True, default=str),
        }
        row = {k: v for k, v in row.items() if v is not None}
        if row:
            sets = ", ".join(f"{k} = ?" for k in row)
            self._write(lambda cur: cur.execute(f"UPDATE runs SET {sets} WHERE id = ?", [*row.values(), run_id]))

    def finish_run(self, run_id: int, status: str = "ok") -> None:
        """Mark a run ``ok``, ``failed`` or ``interrupted`` and stamp its end time."""
        if status not in RUN_STATUSES:
            raise ValueError(f"run status {status!r} is not one of {RUN_STATUSES}")
        now = utc_now()
        self._write(
            lambda cur: cur.execute(
                "UPDATE runs SET status = ?, ended_at = ?, heartbeat_at = ? WHERE id = ?", (status, now, now, run_id)
            )
        )

    @contextmanager
    def finishing(
        self, run_id: int | None, kept: Callable[[], str] | None = None, resume: str = ""
    ) -> Iterator[OpenRun]:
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

    @staticmethod
    def _beat(cur: sqlite3.Cursor, run_id: int) -> None:
        cur.execute("UPDATE runs SET heartbeat_at = ? WHERE id = ?", (utc_now(), run_id))

    # ---- records -------------------------------------------------------------------------

    def add_episode(self, run_id: int, rec: EpisodeRecord) -> bool:
        """Store one episode in its own transaction; ``False`` when it was already stored."""
        return self.add_episodes(run_id, [rec]) == 1

    def add_episodes(self, run_id: int, recs: list[EpisodeRecord]) -> int:
        """Store several episodes in one transaction (imports); returns how many were new. A value of
        the wrong type (:func:`check_episode_types`) is refused before anything is written."""
        for rec in recs:
            check_episode_types(rec)

        def insert(cur: sqlite3.Cursor) -> int:
            added = self._insert_episodes(cur, run_id, recs)
            self._beat(cur, run_id)
            return added

        return self._write(insert)

    def _insert_episodes(self, cur: sqlite3.Cursor, run_id: int, recs: list[EpisodeRecord]) -> int:
        rows = [r.row(run_id) + r.controller_row() + r.work_row() + r.execution_row() for r in recs]
        before = self._conn.total_changes
        cur.executemany(
            _insert_sql("episodes", EPISODE_COLUMNS + CONTROLLER_COLUMNS + WORK_COLUMNS + EXECUTION_COLUMNS,
                        "INSERT OR IGNORE"), rows
        )
        return self._conn.total_changes - before

    def add_profile(self, run_id: int, rec: ProfileRecord) -> None:
        """Store a profile; an existing row with the same key is replaced (newest measurement wins)."""
        row = rec.row(run_id) + rec.identity_row() + rec.fvcore_row()
        columns = PROFILE_COLUMNS + PROFILE_IDENTITY_COLUMNS + PROFILE_FVCORE_COLUMNS

        def insert(cur: sqlite3.Cursor) -> None:
            cur.execute(_insert_sql("profile_records", columns, "INSERT OR REPLACE"), row)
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
                (
                    run_id,
                    rec.policy,
                    rec.exits_id or NO_EXITS,
                    rec.axis,
                    rec.depth,
                    rec.metric,
                    float(rec.value),
                    rec.step,
                ),
            )
        )

    # ---- resume --------------------------------------------------------------------------

    def finished_episodes(
        self,
        policy: str,
        exits_id: str,
        benchmark: str,
        task: str,
        budget: Budget | None,
        render: str | None = None,
        *,
        mode: str = DEFAULT_MODE,
        step_limit: int | None = None,
        policy_id: str | None = None,
        group: str = "",
        controller: str = STATIC_CONTROLLER,
        execution: dict | None = None,
    ) -> set[tuple[int, int]]:
        """``{(episode, seed)}`` already stored under this key (skip these when resuming).

        The key is the episodes' UNIQUE key without (episode, seed); left out, ``policy_id``,
        ``render`` and ``step_limit`` take the defaults :class:`EpisodeRecord` gives them
        (``group`` is needed for LIBERO's per-suite default limit). A controller's episodes have
        ``budget`` None and ``controller`` its spec; ``execution`` is the execution condition's key
        (:meth:`eebench.execution.Execution.key`; None: ``sync``).
        """
        probe = EpisodeRecord(
            policy,
            exits_id,
            benchmark,
            group,
            task,
            budget,
            0,
            0,
            False,
            render=render,
            mode=mode,
            step_limit=step_limit,
            policy_id=policy_id,
            controller=controller,
            **(execution or {}),
        )
        row = dict(zip(EPISODE_COLUMNS, probe.row(0)))
        row.update(zip(EXECUTION_KEY, probe.execution_key()))
        key = ("policy_id", "exits_id", "benchmark", "task", "V", "A", "D", "mode", "render", "step_limit",
               *EXECUTION_KEY)
        rows = self._conn.execute(  # IS: a controller's V, A, D are NULL
            "SELECT episode, seed FROM episodes WHERE " + " AND ".join(f'"{k}" IS ?' for k in (*key, "controller")),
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
        execution: str | None = "sync",
    ) -> pd.DataFrame:
        """Episode rows of one mode (``mode=None``: every mode), optionally filtered; ``success`` as bool.

        By default only fixed-budget rows (``controller='static'``); ``controller=None`` gives all.
        By default only synchronous rows (``execution='sync'``, every row stored before execution
        modes existed), so a report never mixes a run with latency into one without;
        ``execution=None`` gives all.
        """
        where, params = self._where(
            {
                "benchmark": benchmark,
                "policy": policy,
                "exits_id": exits_id,
                "task": task,
                "render": render,
                "mode": None if mode is None else check_mode(mode),
                "step_limit": step_limit,
                "policy_id": policy_id,
                "controller": controller,
                "execution": execution,
            }
        )
        df = self._frame(f"SELECT * FROM episodes{where} ORDER BY id", params)
        df["success"] = df["success"].astype(bool)
        return df

    def profiles(
        self,
        policy: str | None = None,
        exits_id: str | None = None,
        device: str | None = None,
        mode: str | None = DEFAULT_MODE,
        policy_id: str | None = None,
    ) -> pd.DataFrame:
        """Profile rows of one mode (``mode=None``: every mode); ``breakdown`` and ``inputs`` as JSON text."""
        where, params = self._where(
            {
                "policy": policy,
                "exits_id": exits_id,
                "device": device,
                "mode": None if mode is None else check_mode(mode),
                "policy_id": policy_id,
            }
        )
        return self._frame(f"SELECT * FROM profile_records{where} ORDER BY id", params)

    def distil_metrics(self, policy: str | None = None, exits_id: str | None = None) -> pd.DataFrame:
        """Distillation metric rows."""
        where, params = self._where({"policy": policy, "exits_id": exits_id})
        return self._frame(f"SELECT * FROM distil_records{where} ORDER BY id", params)

    def benchmarks(self, mode: str | None = None) -> list[str]:
        """Benchmarks that have at least one episode (of ``mode``, when given)."""
        where, params = self._where({"mode": mode})
        return [
            r[0]
            for r in self._conn.execute(f"SELECT DISTINCT benchmark FROM episodes{where} ORDER BY benchmark", params)
        ]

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


def _integral(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_episode_types(rec: EpisodeRecord) -> None:
    """Refuse (``TypeError``) an episode whose columns would store a value SQLite keeps as given
    (its INTEGER and REAL columns take text): whole numbers for the counts, numbers for the
    measurements, a truth value for success. Producers check their input first (an import names
    the file's entry); this is the store's own guarantee, so a reader never meets a text ``steps``.

        >>> from eebench.budget import Budget
        >>> rec = EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(1, 1, 1), 0, 1000, True, steps="7")
        >>> check_episode_types(rec)
        Traceback (most recent call last):
        TypeError: episode 0 of reach-v3: steps is '7', not a whole number >= 0 (or None)
    """
    def refuse(field: str, want: str) -> None:
        raise TypeError(f"episode {rec.episode!r} of {rec.task}: {field} is {getattr(rec, field)!r}, not {want}")

    for field in ("episode", "seed"):
        if not (_integral(getattr(rec, field)) and getattr(rec, field) >= 0):
            refuse(field, "a whole number >= 0")
    for field in ("steps", "step_limit", "chunks"):
        value = getattr(rec, field)
        if value is not None and not (_integral(value) and value >= 0):
            refuse(field, "a whole number >= 0 (or None)")
    for field in ("reward", "latency_ms", "controller_overhead_ms"):
        value = getattr(rec, field)
        if value is not None and not (isinstance(value, numbers.Real) and not isinstance(value, bool)):
            refuse(field, "a number (or None)")
    if isinstance(rec.success, (str, bytes)) or rec.success not in (0, 1):
        refuse("success", "True or False")


def foreign(path: Path) -> str:
    """Why the existing file ``path`` is not an eebench store ('' when it is one), read without writing."""
    if path.stat().st_size == 0:
        return "it is an empty file"
    missing = absent_sidecars(path)
    try:
        conn = sqlite3.connect(path.resolve().as_uri() + "?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S)
        try:
            tables = sorted(r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'"))
        finally:
            conn.close()
    except sqlite3.DatabaseError as err:
        drop_sidecars(missing)
        trouble = disk_trouble(err, path, "read")
        if trouble is not None:
            raise trouble from None
        return "not an SQLite database" if "not a database" in str(err) else f"it is damaged: {err}"
    if "schema_version" not in tables:
        drop_sidecars(missing)
        shown = ", ".join(tables[:4]) + (f" and {len(tables) - 4} more" if len(tables) > 4 else "")
        return f"an SQLite database of other tables: {shown}" if tables else "an SQLite database without tables"
    return ""


def absent_sidecars(path: Path) -> list[Path]:
    """The ``-wal`` and ``-shm`` files of ``path`` that do not exist yet. A read-only connection to a
    WAL-mode file creates them and, unlike a writer, does not remove them when it closes."""
    return [p for p in (path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")) if not p.exists()]


def drop_sidecars(created: list[Path]) -> None:
    """Remove the ``-wal``/``-shm`` files a read made (``created``: :func:`absent_sidecars` before it)
    while the ``-wal`` holds nothing. Only for a file found not to be a usable store: no eebench
    process is using them, and reading someone else's file leaves nothing beside it."""
    wal = [p for p in created if p.name.endswith("-wal") and p.exists()]
    if any(p.stat().st_size for p in wal):
        return
    for p in created:
        p.unlink(missing_ok=True)


def run_state(
    status: str, pid: int | None, host: str | None, heartbeat_at: str | None, now: float | None = None
) -> str:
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
