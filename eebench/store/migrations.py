"""Schema steps: each turns a file of one schema version into the next, inside the caller's transaction.

How to add one: the package docstring (:mod:`eebench.store`) and docs/store.md.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable
from typing import Any

from eebench.provenance import name_policy_id, policy_identity
from eebench.store.records import default_step_limit, render_label
from eebench.store.schema import (
    _SCHEMA,
    EPISODE_COLUMNS,
    PROFILE_COLUMNS,
    PROFILE_IDENTITY_COLUMNS,
    SCHEMA_VERSION,
    _insert_sql,
    _statements,
)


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
        'SELECT e.id, e.run_id, e.policy, r.policy_revision, e.exits_id, e.benchmark, e."group", e.task, e.V, e.A, '
        'e.D, '
        "e.episode, e.seed, e.success, e.steps, r.extra, e.reward, e.latency_ms, e.render "
        "FROM episodes e LEFT JOIN runs r ON r.id = e.run_id ORDER BY e.id"
    ).fetchall():
        (id_, run, policy, revision, exits, bench, group, task, V, A, D, episode, seed, success, steps, extra,
         reward, latency, render) = tuple(r)
        episodes.append((id_, run, policy, policy_identity(policy, revision), exits, bench, group, task, V, A, D,
                         "exits", episode, seed, success, steps, _v1_step_limit(extra, bench, group, task),
                         reward, latency, render_label(bench, render)))
    profiles = [
        (*tuple(r)[:-1], _v1_profile_mode(r["inputs"]))
        for r in cur.execute(
            "SELECT id, "
            + ", ".join(f'"{c}"' for c in PROFILE_COLUMNS[:-1])
            + ", NULL AS mode FROM profile_records ORDER BY id"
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
    """Episodes gain ``controller`` (in the UNIQUE key), ``budget_counts``, ``chunk_budgets``, ``chunks``,
    ``controller_overhead_ms``.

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
    new_sql = (
        sql[: unique.start()] + f"{added},\n    UNIQUE ({unique.group(1).strip()}, controller)" + sql[unique.end() :]
    )
    # after an earlier rebuild's RENAME, SQLite keeps the name quoted: CREATE TABLE "episodes" (...)
    new_sql = re.sub(r'CREATE TABLE( IF NOT EXISTS)? ["`]?episodes["`]?', "CREATE TABLE episodes_v3", new_sql, count=1)
    indexes = [
        r[0]
        for r in cur.execute(
            "SELECT sql FROM sqlite_master WHERE type = 'index' AND tbl_name = 'episodes' AND sql IS NOT NULL"
        )
    ]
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
    rows = cur.execute(
        "SELECT policy, policy_revision FROM runs WHERE policy IS NOT NULL AND policy_revision IS NOT NULL "
        "UNION SELECT policy, policy_id FROM episodes"
    ).fetchall()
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


# ---- schema v5: a controller episode stores no budget ----------------------------------------------

EPISODE_KEY_INDEX = "episodes_key"


def migrate_v5_controller_budgets(cur: sqlite3.Cursor) -> None:
    """A controller episode's V, A, D become NULL: it ran no one budget (the budgets it ran are in
    ``budget_counts``, the one each chunk executed in ``chunk_budgets``).

    Before, such rows held the placeholder (0, 0, 0). NULLs are distinct in a UNIQUE constraint,
    so the key moves from the table's constraint to the unique index :data:`EPISODE_KEY_INDEX`
    over the same columns with V, A, D read as ``IFNULL(V, -1)``: ``INSERT OR IGNORE`` keeps a
    re-run idempotent as before. A ``CHECK`` keeps the two kinds apart: a ``static`` row has all
    of V, A, D, any other controller none. The table is rebuilt from its own CREATE statement
    (whatever earlier steps made of it), its rows copied with their ids, and its indexes remade.
    """
    import re

    sql = cur.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = 'episodes'").fetchone()[0]
    cols = [r[1] for r in cur.execute("PRAGMA table_info(episodes)")]
    unique = re.search(r",\s*UNIQUE\s*\(([^)]*)\)", sql)
    key = [c.strip().strip('"') for c in unique.group(1).split(",")]
    check = ",\n    CHECK ((controller = 'static') = (V IS NOT NULL AND A IS NOT NULL AND D IS NOT NULL))"
    new_sql = sql[: unique.start()] + check + sql[unique.end():]
    for column in ("V", "A", "D"):
        new_sql, n = re.subn(rf"\b{column} INTEGER NOT NULL", f"{column} INTEGER", new_sql, count=1)
        assert n == 1, f"episodes.{column} is not 'INTEGER NOT NULL' in {sql!r}"
    new_sql = re.sub(r'CREATE TABLE( IF NOT EXISTS)? ["`]?episodes["`]?', "CREATE TABLE episodes_v5", new_sql, count=1)
    indexes = [r[0] for r in cur.execute("SELECT sql FROM sqlite_master WHERE type = 'index' AND tbl_name = 'episodes' "
                                         "AND sql IS NOT NULL")]
    quoted = ", ".join(f'"{c}"' for c in cols)
    values = ", ".join(f"CASE WHEN controller = 'static' THEN \"{c}\" END" if c in ("V", "A", "D") else f'"{c}"'
                       for c in cols)
    cur.execute(new_sql)
    cur.execute(f"INSERT INTO episodes_v5 ({quoted}) SELECT {values} FROM episodes")
    cur.execute("DROP TABLE episodes")
    cur.execute("ALTER TABLE episodes_v5 RENAME TO episodes")
    for index in indexes:
        cur.execute(index)
    columns = ", ".join(f'IFNULL("{c}", -1)' if c in ("V", "A", "D") else f'"{c}"' for c in key)
    cur.execute(f"CREATE UNIQUE INDEX {EPISODE_KEY_INDEX} ON episodes ({columns})")


# ---- schema v6: what a controller's runs computed ----------------------------------------------

def migrate_v6_budget_work(cur: sqlite3.Cursor) -> None:
    """Episodes gain ``budget_work``: JSON ``{"V,A,D": {phase: share}}`` of a controller episode.

    Per budget it ran, the summed share of that budget's own work (per phase: prefix, backbone
    layers, VLM exit, K/V synthesis, denoising steps) that its runs computed rather than reused
    from another run of the same chunk (:mod:`eebench.policies.chunk`); a fresh run counts 1 in
    each phase it has. Older controller episodes ran every run from scratch: their NULL means
    exactly that (cost = every run's whole budget). No key changes, so a column is added.
    """
    cur.execute("ALTER TABLE episodes ADD COLUMN budget_work TEXT")


# ---- schema v7: the execution condition (sync, async, rtc) ---------------------------------------

def migrate_v7_execution(cur: sqlite3.Cursor) -> None:
    """Episodes gain the execution condition (:mod:`eebench.execution`) in their key, and each
    episode's delays.

    Key columns (added to the unique index :data:`EPISODE_KEY_INDEX`): ``execution`` (``sync``,
    ``async`` or ``rtc``), ``latency_model``, ``latency_scale``, ``control_hz`` and
    ``executed_horizon``. Every older episode was synchronous: it reads ``sync`` with the
    parameters a ``sync`` episode has (``none``, 1, 0, 0), which are also what a new ``sync``
    episode stores, so a re-run finds it and every report reads it as before. Beside the key:
    ``chunk_delays`` (JSON list, each chunk's delay d in control steps; NULL under ``sync``) and
    ``stale_chunks`` (chunks whose d reached the chunk size: none of their actions ran). The key
    is an index since v5, so columns are added and the index is remade over them.
    """
    for column in (
        "execution TEXT NOT NULL DEFAULT 'sync' CHECK (execution IN ('sync', 'async', 'rtc'))",
        "latency_model TEXT NOT NULL DEFAULT 'none'",
        "latency_scale REAL NOT NULL DEFAULT 1.0",
        "control_hz REAL NOT NULL DEFAULT 0.0",
        "executed_horizon INTEGER NOT NULL DEFAULT 0",
        "chunk_delays TEXT",
        "stale_chunks INTEGER",
    ):
        cur.execute(f"ALTER TABLE episodes ADD COLUMN {column}")
    index = cur.execute("SELECT sql FROM sqlite_master WHERE type = 'index' AND name = ?",
                        (EPISODE_KEY_INDEX,)).fetchone()[0]
    columns = index[index.index("(", index.index(" ON ")) + 1: index.rindex(")")]
    added = ", ".join(f'"{c}"' for c in ("execution", "latency_model", "latency_scale", "control_hz",
                                          "executed_horizon"))
    cur.execute(f"DROP INDEX {EPISODE_KEY_INDEX}")
    cur.execute(f"CREATE UNIQUE INDEX {EPISODE_KEY_INDEX} ON episodes ({columns}, {added})")


# ---- schema v8: fvcore's FLOP convention -----------------------------------------------------------

def migrate_v8_fvcore(cur: sqlite3.Cursor) -> None:
    """Profiles gain ``gflops_fvcore``: fvcore's count of the call (:mod:`eebench.profiling.modules`).

    Rows profiled before hold NULL: their fvcore count is absent, never guessed from another
    convention (re-profile to add it). No key changes, so a column is added.
    """
    cur.execute("ALTER TABLE profile_records ADD COLUMN gflops_fvcore REAL")


# target version -> the step that makes it from the one before
MIGRATIONS: dict[int, Callable[[sqlite3.Cursor], Any]] = {
    2: migrate_v1, 3: migrate_v3_controllers, 4: migrate_v4_profile_identity, 5: migrate_v5_controller_budgets,
    6: migrate_v6_budget_work, 7: migrate_v7_execution, 8: migrate_v8_fvcore,
}


def upgrade(cur: sqlite3.Cursor, version: int) -> None:
    """Every step from ``version`` to :data:`SCHEMA_VERSION`, inside the caller's transaction."""
    for target in range(version + 1, SCHEMA_VERSION + 1):
        MIGRATIONS[target](cur)
        cur.execute("UPDATE schema_version SET version = ?", (target,))
