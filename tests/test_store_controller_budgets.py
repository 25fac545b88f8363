"""Schema v4 -> v5: a controller episode stores no budget (V, A, D NULL, not the placeholder
(0, 0, 0)), its key still idempotent (tests/fixtures/store_v4.sqlite, see make_store_v4.py)."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from pathlib import Path

import pytest

from eebench.budget import Budget
from eebench.store import SCHEMA_VERSION, EpisodeRecord, ResultsStore

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "store_v4.sqlite"
ADAPTIVE = "adaptive-steps:threshold=0.05,steps=1-2-10,v=8,a=8"
KEY = {"render": "fast@64", "step_limit": 20, "policy_id": "tiny-fp"}


def raw(path: Path, sql: str) -> list[tuple]:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return [tuple(r) for r in conn.execute(sql)]
    finally:
        conn.close()


ROWS = ("SELECT id, run_id, policy_id, task, V, A, D, mode, episode, seed, success, steps, reward, controller, "
        "budget_counts, chunk_budgets, chunks, controller_overhead_ms FROM episodes ORDER BY id")


@pytest.fixture
def v4(tmp_path) -> Path:
    path = tmp_path / "v4.sqlite"
    shutil.copyfile(FIXTURE, path)
    return path


def test_fixture_is_a_v4_store_with_placeholder_budgets():
    assert raw(FIXTURE, "SELECT version FROM schema_version") == [(4,)]
    assert set(raw(FIXTURE, "SELECT V, A, D FROM episodes WHERE controller != 'static'")) == {(0, 0, 0)}


def test_migration_empties_controller_budgets_and_keeps_everything_else(v4):
    before = raw(v4, ROWS)
    profiles = raw(v4, "SELECT * FROM profile_records")
    store = ResultsStore.open(v4)  # a writer: migrates in place
    assert (
        raw(v4, "SELECT version FROM schema_version") == [(SCHEMA_VERSION,)] == [(8,)] and store.integrity_ok()
    )  # v5, then v6 (budget_work), v7 (the execution condition), v8 (fvcore's count)
    after = raw(v4, ROWS)
    assert [r[0] for r in after] == [r[0] for r in before]  # same rows, same ids
    for old, new in zip(before, after, strict=True):
        if old[13] == "static":
            assert new == old
        else:  # V, A, D (columns 4-6) empty, the rest as it was
            assert new[4:7] == (None, None, None) and new[:4] + new[7:] == old[:4] + old[7:]
    assert raw(v4, "SELECT * FROM profile_records") == [(*row, None) for row in profiles]  # v8: no fvcore count
    # the fixed budgets read as before; the controller's episodes still resume by their spec
    static = store.episodes(mode=None)
    assert sorted({(int(v), int(a), int(d)) for v, a, d in zip(static["V"], static["A"], static["D"])}) == [
        (8, 8, 2),
        (8, 8, 10),
    ]
    assert store.finished_episodes("smolvla-tiny", "untrained", "metaworld", "reach-v3", None, controller=ADAPTIVE,
                                   **KEY) == {(0, 1000), (1, 1001)}
    assert store.finished_episodes("smolvla-tiny", "untrained", "metaworld", "reach-v3", Budget(8, 8, 10), **KEY) == \
        {(0, 1000), (1, 1001)}
    store.close()


def test_the_key_stays_idempotent_with_empty_budgets(v4):
    with ResultsStore.open(v4) as store:
        run = store.start_run("eval", policy="smolvla-tiny")
        again = EpisodeRecord("smolvla-tiny", "untrained", "metaworld", "easy", "reach-v3", None, 1, 1001, True,
                              controller=ADAPTIVE, **KEY)
        assert not store.add_episode(run, again)  # NULL V, A, D: still the same key
        assert store.add_episode(run, EpisodeRecord(**{**again.__dict__, "episode": 2, "seed": 1002}))
        assert not store.add_episode(run, EpisodeRecord(**{**again.__dict__, "episode": 2, "seed": 1002}))
        assert len(store.episodes(controller=ADAPTIVE)) == 3
    with pytest.raises(ValueError, match="budget or a controller"):  # a controller's episode with a budget
        EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(0, 0, 0), 0, 1000, True, controller=ADAPTIVE)
    with pytest.raises(ValueError, match="budget or a controller"):  # a fixed-budget episode without one
        EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", None, 0, 1000, True)
    conn = sqlite3.connect(v4)  # the table refuses the mix too, whoever writes it
    with pytest.raises(sqlite3.IntegrityError, match="CHECK"):
        conn.execute("UPDATE episodes SET V = 0, A = 0, D = 0 WHERE controller != 'static'")
    conn.close()


def test_a_reader_migrates_in_memory_only_and_reopening_changes_nothing(v4):
    digest = hashlib.sha256(v4.read_bytes()).hexdigest()
    with ResultsStore.open(v4, create=False) as reader:
        rows = reader.episodes(controller=ADAPTIVE)
        assert len(rows) == 2 and rows["V"].isna().all()
    assert hashlib.sha256(v4.read_bytes()).hexdigest() == digest
    ResultsStore.open(v4).close()
    migrated = raw(v4, ROWS), raw(v4, "SELECT sql FROM sqlite_master ORDER BY name")
    ResultsStore.open(v4).close()  # a v5 file: nothing to do
    assert (raw(v4, ROWS), raw(v4, "SELECT sql FROM sqlite_master ORDER BY name")) == migrated
