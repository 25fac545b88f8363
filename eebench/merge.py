"""Join results stores (``eebench results merge A.sqlite B.sqlite --out OUT``): the union of
their records, each run copied once with its provenance, record ids and run ids remapped.

Written over the tables' own columns (``PRAGMA table_info``), so it follows the schema without
listing it: every table with a ``run_id`` column is a record table. Merging is idempotent:

* a run is identified by what it was (kind, start time, policy, exits, command, git revision,
  host columns where the schema has them), not by its id; a run already in OUT is not copied again,
  and its records map to the copy that is there;
* records with a UNIQUE key (episodes, profiles) are inserted with ``INSERT OR IGNORE``: an
  episode stored in both A and B appears once (the first store's row wins);
* records without one (distillation metrics) are copied only with a run that was new to OUT.

A copied run's ``extra`` gains ``merged_from`` (source path and its run id there). Each source is
merged in one transaction; the sources are opened read-only and must have OUT's schema version.

    >>> import os, tempfile
    >>> from eebench.budget import Budget
    >>> from eebench.merge import merge_stores
    >>> from eebench.store import EpisodeRecord, ResultsStore
    >>> tmp = tempfile.mkdtemp()
    >>> for name, episodes in (("a", [0, 1]), ("b", [1, 2])):
    ...     with ResultsStore.open(os.path.join(tmp, f"{name}.sqlite")) as store:
    ...         run = store.start_run("eval", policy="p")
    ...         for i in episodes:
    ...             _ = store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3",
    ...                                                      Budget(8, 8, 10), i, 1000 + i, True))
    >>> sources = [os.path.join(tmp, "a.sqlite"), os.path.join(tmp, "b.sqlite")]
    >>> summary = merge_stores(sources, os.path.join(tmp, "all.sqlite"))
    >>> summary["sources"], summary["episodes"]   # episode 1 is in both: stored once
    (2, 3)
"""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Sequence
from pathlib import Path

from eebench.errors import EEBenchError

# Columns that say which run a row of ``runs`` is; those missing from a schema are left out.
RUN_IDENTITY = ("kind", "started_at", "policy", "policy_revision", "exits_id", "command", "git_revision", "host", "pid")


def _columns(conn: sqlite3.Connection, table: str, schema: str = "main") -> list[str]:
    return [r[1] for r in conn.execute(f'PRAGMA {schema}.table_info("{table}")')]


def _tables(conn: sqlite3.Connection, schema: str = "main") -> list[str]:
    rows = conn.execute(f"SELECT name FROM {schema}.sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'")
    return [r[0] for r in rows]


def _has_unique_key(conn: sqlite3.Connection, table: str) -> bool:
    return any(r[2] for r in conn.execute(f'PRAGMA main.index_list("{table}")'))


def _version(conn: sqlite3.Connection, schema: str) -> int | None:
    row = conn.execute(f"SELECT version FROM {schema}.schema_version").fetchone()
    return None if row is None else row[0]


def check_sources(sources: Sequence[str | os.PathLike], into: str | os.PathLike) -> list[Path]:
    """The stores to merge, each an existing, whole eebench store other than ``into`` and given
    once; ``into`` is a new file or an eebench store. Reads only: nothing is created."""
    from eebench.store.results_store import foreign

    into = Path(into)
    paths = [Path(s) for s in sources]
    seen: dict[Path, Path] = {}
    for p in paths:
        if p.is_dir():
            raise EEBenchError(f"{p} is a folder, not a results store (give .sqlite files to merge)")
        if not p.exists():
            raise EEBenchError(f"results store {p} does not exist (give existing .sqlite files to merge)")
        if p.resolve() == into.resolve():
            raise EEBenchError(f"{p} is also --out (merge into a different file)")
        if p.resolve() in seen:
            raise EEBenchError(f"{p} is given twice (as {seen[p.resolve()]}): give each store once")
        seen[p.resolve()] = p
        why = foreign(p) or _damage(p)
        if why:
            raise EEBenchError(f"{p} is not an eebench results store ({why}); give eebench stores to merge")
    if into.is_file():
        why = foreign(into) or _damage(into)
        if why:
            raise EEBenchError(f"--out {into} is not an eebench results store ({why}); give a new file or an "
                               "eebench store as --out")
    return paths


def _damage(path: Path) -> str:
    """'' when SQLite finds the file whole, else what it found (a truncated or corrupt store)."""
    from eebench.store.results_store import absent_sidecars, disk_trouble, drop_sidecars

    missing = absent_sidecars(path)
    try:
        conn = sqlite3.connect(path.resolve().as_uri() + "?mode=ro", uri=True)
        try:
            verdict = conn.execute("PRAGMA quick_check").fetchone()[0]
        finally:
            conn.close()
    except sqlite3.DatabaseError as err:
        trouble = disk_trouble(err, path, "read")  # a full disk is not damage
        if trouble is not None:
            drop_sidecars(missing)
            raise trouble from None
        verdict = str(err)
    if verdict == "ok":
        return ""
    drop_sidecars(missing)
    return f"it is damaged: {verdict}"


def merge_stores(sources: Sequence[str | os.PathLike], into: str | os.PathLike) -> dict:
    """Merge ``sources`` into the store ``into`` (created if missing); returns counts of new rows.
    Every source is checked before ``into`` is touched, and a new ``into`` that a failure leaves
    incomplete is removed."""
    into = Path(into)
    paths = check_sources(sources, into)
    created = not into.exists()
    try:
        counts = _merge_all(paths, into)
    except BaseException as err:
        if created:
            for leftover in (into, into.with_name(into.name + "-wal"), into.with_name(into.name + "-shm")):
                leftover.unlink(missing_ok=True)
        if isinstance(err, sqlite3.Error):  # a merge is one transaction per source: a failed one left nothing
            from eebench.store import disk_trouble

            trouble = disk_trouble(err, into, "create" if created else "write", "--out")
            if trouble is not None:
                raise trouble from None
        raise
    return counts


def _merge_all(paths: list[Path], into: Path) -> dict:
    from eebench.store import ResultsStore

    ResultsStore.open(into, flag="--out").close()  # create OUT with the current schema (or check it)
    conn = sqlite3.connect(str(into), timeout=30.0, isolation_level=None, uri=True)
    counts = {"sources": len(paths), "runs": 0, "runs_known": 0}
    try:
        conn.execute("PRAGMA foreign_keys = ON")
        mine = _version(conn, "main")
        for path in paths:
            conn.execute("ATTACH DATABASE ? AS src", (f"{path.resolve().as_uri()}?mode=ro",))
            try:
                theirs = _version(conn, "src")
                if theirs != mine:
                    raise EEBenchError(f"{path} has schema version {theirs}, {into} has {mine} "
                                       "(open it once with this eebench to migrate it, then merge)")
                _merge_one(conn, path, counts)
            finally:
                conn.execute("DETACH DATABASE src")
    finally:
        conn.close()
    return counts


def _merge_one(conn: sqlite3.Connection, path: Path, counts: dict) -> None:
    run_cols = [c for c in _columns(conn, "runs") if c != "id"]
    src_run_cols = set(_columns(conn, "runs", "src"))
    identity = [c for c in RUN_IDENTITY if c in run_cols and c in src_run_cols]
    shared_run_cols = [c for c in run_cols if c in src_run_cols]
    record_tables = [t for t in _tables(conn) if "run_id" in _columns(conn, t) and t in _tables(conn, "src")]
    conn.execute("BEGIN IMMEDIATE")
    try:
        remap: dict[int, int] = {}
        new_runs: set[int] = set()
        src_runs = conn.execute(f"SELECT id, {', '.join(shared_run_cols)} FROM src.runs ORDER BY id").fetchall()
        for row in src_runs:
            old_id, values = row[0], dict(zip(shared_run_cols, row[1:], strict=True))
            where = " AND ".join(f'"{c}" IS ?' for c in identity)
            found = conn.execute(f"SELECT id FROM main.runs WHERE {where}", [values[c] for c in identity]).fetchone()
            if found is not None:
                remap[old_id] = found[0]
                counts["runs_known"] += 1
                continue
            extra = json.loads(values.get("extra") or "{}")
            extra["merged_from"] = {"store": str(path.resolve()), "run_id": old_id}
            values["extra"] = json.dumps(extra, sort_keys=True)
            cols = ", ".join(f'"{c}"' for c in values)
            marks = ", ".join("?" for _ in values)
            remap[old_id] = conn.execute(
                f"INSERT INTO main.runs ({cols}) VALUES ({marks})", list(values.values())
            ).lastrowid
            new_runs.add(old_id)
            counts["runs"] += 1
        for table in record_tables:
            cols = [c for c in _columns(conn, table) if c not in ("id", "run_id") and c in _columns(conn, table, "src")]
            unique = _has_unique_key(conn, table)
            verb = "INSERT OR IGNORE" if unique else "INSERT"
            quoted = ", ".join(f'"{c}"' for c in cols)
            before = conn.total_changes
            for row in conn.execute(f"SELECT run_id, {quoted} FROM src.{table} ORDER BY id").fetchall():
                if not unique and row[0] not in new_runs:
                    continue  # no key to dedupe on: copied with its run, once
                conn.execute(f'{verb} INTO main.{table} (run_id, {quoted}) VALUES ({", ".join("?" * (len(cols) + 1))})',
                             [remap[row[0]], *row[1:]])
            counts[table] = counts.get(table, 0) + conn.total_changes - before
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:  # SQLite may have rolled back already (a full disk's SQLITE_FULL)
            conn.execute("ROLLBACK")
        raise
