"""Schema v1 -> v2 on a store written by the v1 release (tests/fixtures/store_v1.sqlite, see make_store_v1.py)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

from helpers import CLI, ROOT, cli_env

from eebench.budget import Budget
from eebench.store import SCHEMA_VERSION, EpisodeRecord, ResultsStore, run_state

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "store_v1.sqlite"
TABLES = ("runs", "episodes", "profile_records", "distil_records")


def v1_copy(tmp_path) -> Path:
    path = tmp_path / "v1.sqlite"
    shutil.copyfile(FIXTURE, path)
    return path


def raw(path: Path, sql: str) -> list[tuple]:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return [tuple(r) for r in conn.execute(sql)]
    finally:
        conn.close()


def dump(path: Path) -> dict:
    return {t: raw(path, f"SELECT * FROM {t} ORDER BY id") for t in TABLES} | {
        "version": raw(path, "SELECT version FROM schema_version")
    }


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_fixture_is_a_v1_store():
    assert raw(FIXTURE, "SELECT version FROM schema_version") == [(1,)]
    assert "mode" not in [r[1] for r in raw(FIXTURE, "PRAGMA table_info(episodes)")]


def test_migration_keeps_every_row_with_the_right_new_values(tmp_path):
    path = v1_copy(tmp_path)
    before = dump(path)
    store = ResultsStore.open(path)  # a writer: migrates in place
    after = dump(path)
    assert after["version"] == [(SCHEMA_VERSION,)] and store.integrity_ok()
    for table in TABLES:
        assert [r[0] for r in after[table]] == [r[0] for r in before[table]], table  # same rows, same ids
    assert after["distil_records"] == before["distil_records"]

    ep = store.episodes(mode=None).set_index("id")
    # v1 could only run exits; the eval run's --max-steps 30 is the limit of its episodes
    assert set(ep["mode"]) == {"exits"}
    fast = ep[ep["run_id"] == 1]
    assert (
        set(fast["step_limit"]) == {30}
        and set(fast["render"]) == {"fast@64"}
        and set(fast["policy_id"]) == {"tiny-rev-1"}
    )
    # no --max-steps: the benchmark's own limit (Meta-World 500, LIBERO's libero_goal 300)
    assert ep.loc[5, "step_limit"] == 500 and ep.loc[5, "policy_id"] == "name:ckpt/dir"
    libero = ep[ep["benchmark"] == "libero"].iloc[0]
    assert libero["step_limit"] == 300 and libero["render"] == "faithful@256"
    # the v1 names of the stock look become faithful@<size>
    assert ep.loc[6, "render"] == "faithful@480" and ep.loc[6, "policy_id"] == "tiny-rev-1"
    imported = ep[ep["benchmark"].eq("metaworld") & ep["policy"].eq("lerobot/smolvla_metaworld")]
    assert set(imported["render"]) == {"faithful@480"} and set(imported["policy_id"]) == {"hubrev"}
    # every other column unchanged
    old = {r[0]: r for r in before["episodes"]}
    for id_, row in ep.iterrows():
        o = old[id_]
        assert (
            row["policy"],
            row["task"],
            row["V"],
            row["A"],
            row["D"],
            row["episode"],
            row["seed"],
            row["success"],
        ) == (o[2], o[6], o[7], o[8], o[9], o[10], o[11], bool(o[12]))
    prof = store.profiles(mode=None)
    assert set(prof["mode"]) == {"exits"} and len(prof) == 2
    runs = store.runs()
    assert runs["pid"].isna().all() and "heartbeat_at" in runs
    # v1 runs left 'running' have no process on record: stale
    assert runs.set_index("id").loc[[2, 3], "state"].tolist() == ["stale", "stale"]
    # a new episode gets a new id after the old ones
    run = store.start_run("eval", policy="smolvla-tiny")
    assert store.add_episode(
        run,
        EpisodeRecord(
            "smolvla-tiny",
            "none",
            "metaworld",
            "easy",
            "reach-v3",
            Budget(8, 8, 10),
            0,
            1000,
            True,
            mode="truncate",
            policy_id="tiny-rev-1",
        ),
    )
    assert store.episodes(mode="truncate")["id"].tolist() == [max(old) + 1]
    store.close()


def test_reopening_a_migrated_store_changes_nothing(tmp_path):
    path = v1_copy(tmp_path)
    ResultsStore.open(path).close()
    once = dump(path)
    ResultsStore.open(path).close()
    assert dump(path) == once


def test_v1_rows_resume_under_their_v2_key(tmp_path):
    path = v1_copy(tmp_path)
    store = ResultsStore.open(path)
    key = dict(render="fast@64", policy_id="tiny-rev-1")
    assert store.finished_episodes(
        "smolvla-tiny", "none", "metaworld", "reach-v3", Budget(4, 6, 3), step_limit=30, **key
    ) == {(0, 1000), (1, 1001)}
    # another step limit or mode is another experiment
    assert (
        store.finished_episodes("smolvla-tiny", "none", "metaworld", "reach-v3", Budget(4, 6, 3), step_limit=100, **key)
        == set()
    )
    assert store.finished_episodes("smolvla-tiny", "none", "metaworld", "reach-v3", Budget(4, 6, 3), step_limit=30,
                                   mode="truncate", **key) == set()


def test_a_reader_never_writes_a_v1_store(tmp_path):
    path = v1_copy(tmp_path)
    before = digest(path)
    store = ResultsStore.open(path, create=False)
    assert set(store.episodes(mode=None)["render"]) == {"fast@64", "faithful@480", "faithful@256"}  # read as v2
    store.close()
    res = subprocess.run([*CLI, "results", "summary", "metaworld", "--policy", "smolvla-tiny", "--render", "fast@64",
                          "--results", str(path), "--json"],
                         capture_output=True, text=True, env=cli_env(), cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) and "schema-v1" in res.stderr
    assert digest(path) == before and sorted(os.listdir(tmp_path)) == ["v1.sqlite"]
    assert raw(path, "SELECT version FROM schema_version") == [(1,)]


def test_run_state_running_or_stale(tmp_path):
    store = ResultsStore.open(tmp_path / "s.sqlite")
    run = store.start_run("eval", policy="p")
    assert store.runs().set_index("id").loc[run, "state"] == "running"  # this process is alive
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True
    )
    store._conn.execute("UPDATE runs SET pid = ? WHERE id = ?", (int(gone.stdout), run))
    assert store.runs().set_index("id").loc[run, "state"] == "stale"  # its process is gone
    store.finish_run(run, "interrupted")
    assert store.runs().set_index("id").loc[run, "state"] == "interrupted"
    # another host: the heartbeat decides
    now = 1_800_000_000.0
    from datetime import UTC, datetime

    fresh = datetime.fromtimestamp(now - 60, UTC).isoformat()
    old = datetime.fromtimestamp(now - 3 * 3600, UTC).isoformat()
    assert run_state("running", 123, "elsewhere-" + socket.gethostname(), fresh, now=now) == "running"
    assert run_state("running", 123, "elsewhere-" + socket.gethostname(), old, now=now) == "stale"
    assert run_state("running", None, None, None) == "stale"


def test_a_record_refreshes_its_runs_heartbeat(tmp_path):
    store = ResultsStore.open(tmp_path / "s.sqlite")
    run = store.start_run("eval", policy="p")
    store._conn.execute("UPDATE runs SET heartbeat_at = '2000-01-01T00:00:00+00:00' WHERE id = ?", (run,))
    store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(8, 8, 10), 0, 1000, True))
    assert store.runs().iloc[0]["heartbeat_at"] > "2000-01-01T00:00:00+00:00"
    row = store.runs().iloc[0]
    assert row["pid"] == os.getpid() and row["host"] == socket.gethostname()


def test_two_writers_opening_a_v1_store_at_once_migrate_it_once(tmp_path):
    path = v1_copy(tmp_path)
    code = (f"from eebench.store import ResultsStore; s = ResultsStore.open({str(path)!r}); "
            "print(s.count('episodes')); s.close()")
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=cli_env(), stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=120)[0].split() for p in procs]
    assert [p.returncode for p in procs] == [0, 0] and outs == [["9"], ["9"]]
    assert raw(path, "SELECT version FROM schema_version") == [(SCHEMA_VERSION,)]
    assert [r[0] for r in raw(path, "SELECT id FROM episodes ORDER BY id")] == list(range(1, 10))


def test_a_v4_store_gains_budget_work_and_keeps_every_row(tmp_path):
    """v4 -> v6 on tests/fixtures/store_v4.sqlite (make_store_v4.py): v6 adds budget_work, NULL on old rows."""
    path = tmp_path / "v4.sqlite"
    shutil.copyfile(FIXTURE.with_name("store_v4.sqlite"), path)
    assert raw(path, "SELECT version FROM schema_version") == [(4,)]
    before = dump(path)
    reader = ResultsStore.open(path, create=False)  # a reader migrates in memory only
    assert reader.episodes(controller=None)["budget_work"].isna().all()
    reader.close()
    assert dump(path) == before
    store = ResultsStore.open(path)
    after = dump(path)
    assert after["version"] == [(SCHEMA_VERSION,)] and store.integrity_ok()
    assert [r[0] for r in after["episodes"]] == [r[0] for r in before["episodes"]]  # v5 rewrote V, A, D only
    assert {r[0] for r in raw(path, "SELECT budget_work FROM episodes")} == {None}  # v6: NULL = every run from scratch
    # v7: every older episode ran synchronously
    assert set(raw(path, "SELECT execution, latency_model, chunk_delays FROM episodes")) == {("sync", "none", None)}
    run = store.start_run("eval", policy="p")
    work = {"8,8,2": {"prefix": 0.0, "denoising": 0.5}}
    store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", None, 0, 1000, True,
                                         controller="adaptive-steps:x", budget_counts={"8,8,2": 1}, budget_work=work))
    row = store.episodes(controller="adaptive-steps:x").iloc[0]
    assert json.loads(row["budget_work"]) == work
    store.close()
    digest_once = digest(path)
    ResultsStore.open(path).close()  # re-opening a current file changes nothing
    assert digest(path) == digest_once
