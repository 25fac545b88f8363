"""Schema v3 -> v4: profiles keyed by the weights' identity, so costs meet their episodes however
the policy was typed (tests/fixtures/store_v3.sqlite, see make_store_v3.py)."""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
from pathlib import Path

import pytest
from helpers import CLI, ROOT, cli_env

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.store import SCHEMA_VERSION, EpisodeRecord, ProfileRecord, ResultsStore
from eebench.summary import cost_table, load_scope

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "store_v3.sqlite"


def v3_copy(tmp_path) -> Path:
    path = tmp_path / "v3.sqlite"
    shutil.copyfile(FIXTURE, path)
    return path


def version(path: Path) -> int:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return conn.execute("SELECT version FROM schema_version").fetchone()[0]
    finally:
        conn.close()


def test_fixture_is_a_v3_store():
    assert version(FIXTURE) == 3


def test_migration_ties_each_profile_to_the_weights_its_policy_string_was_evaluated_with(tmp_path):
    path = v3_copy(tmp_path)
    store = ResultsStore.open(path)  # a writer: migrates in place
    assert version(path) == SCHEMA_VERSION >= 4 and store.integrity_ok()
    prof = store.profiles()
    ids = {(r["policy"], r["V"], r["A"], r["D"]): r["policy_id"] for r in prof.to_dict("records")}
    # /abs/ckpt/dir's (8,8,10) profile and ckpt/dir's newer one are one key now: the newer (30 ms) wins
    assert ids == {
        ("ckpt/dir", 8, 8, 10): "sha256:aaa",
        ("/abs/ckpt/dir", 4, 6, 3): "sha256:aaa",
        ("smolvla-tiny", 8, 8, 10): "tiny-fp",
        ("ckpt/retrained", 8, 8, 10): "name:ckpt/retrained",  # two weights at that path: not guessed
        ("never/evaluated", 8, 8, 10): "name:never/evaluated",
    }
    assert prof.set_index(["policy_id", "V"]).loc[("sha256:aaa", 8), "latency_median_ms"] == 30.0
    # the key: one row per weights, however the profile was typed
    store.add_profile(9, ProfileRecord("/elsewhere/ckpt/dir", "none", Budget(4, 6, 3), "cpu", "float32",
                                       latency_median_ms=25.0, inputs={"cameras": 1}, policy_id="sha256:aaa"))
    again = store.profiles(policy_id="sha256:aaa").set_index("V")
    assert len(again) == 2 and again.loc[4, "latency_median_ms"] == 25.0
    store.close()


def test_costs_join_the_episodes_of_every_spelling(tmp_path):
    path = v3_copy(tmp_path)
    ResultsStore.open(path).close()
    with ResultsStore.open(path, create=False) as store:
        scope = load_scope(store, "metaworld", policy="ckpt/dir")
        # the episodes typed /abs/ckpt/dir are the same weights, so they are in the scope
        assert scope.policy_id == "sha256:aaa" and scope.policy == "ckpt/dir" and len(scope.episodes) == 3
        assert load_scope(store, "metaworld", policy="/abs/ckpt/dir").policy_id == "sha256:aaa"
        assert load_scope(store, "metaworld", policy="sha256:aaa").policy_id == "sha256:aaa"
        costs = cost_table(store, scope).set_index(["V", "A", "D"])
        assert costs.loc[(8, 8, 10), "latency_ms"] == 30.0 and costs.loc[(4, 6, 3), "latency_ms"] == 40.0


def test_an_existing_path_names_its_spelling(tmp_path, monkeypatch):
    path = tmp_path / "r.sqlite"
    (tmp_path / "ckpt").mkdir()
    monkeypatch.chdir(tmp_path)
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy="ckpt")
        store.add_episode(run, EpisodeRecord("ckpt", "none", "metaworld", "easy", "reach-v3", Budget(8, 8, 10), 0, 1000,
                                             True, policy_id="sha256:bbb"))
    with ResultsStore.open(path, create=False) as store:
        assert load_scope(store, "metaworld", policy=str(tmp_path / "ckpt")).policy_id == "sha256:bbb"
        with pytest.raises(EEBenchError, match="unknown policy"):
            load_scope(store, "metaworld", policy=str(tmp_path / "other"))
        with pytest.raises(EEBenchError, match="unknown policy"):  # not a traceback from expanduser
            load_scope(store, "metaworld", policy="~no-such-user-here/ckpt")


def test_a_name_of_several_weights_picks_the_newest_and_says_so(tmp_path, caplog):
    path = v3_copy(tmp_path)
    with ResultsStore.open(path, create=False) as store, caplog.at_level("INFO", logger="eebench"):
        scope = load_scope(store, "metaworld", policy="ckpt/retrained")
        assert scope.policy_id == "r2"
        assert "names 2 different weights" in caplog.text  # the CLI shows it as an "eebench: note:" line
        assert load_scope(store, "metaworld", policy="r1").policy_id == "r1"
        with pytest.raises(EEBenchError, match=r"several policies .*ckpt/retrained \(r1\)"):
            load_scope(store, "metaworld")


def test_the_cli_reports_costs_across_spellings(tmp_path):
    path = v3_copy(tmp_path)
    before = path.read_bytes()
    res = subprocess.run([*CLI, "results", "summary", "metaworld", "--policy", "/abs/ckpt/dir", "--results", str(path),
                          "--json"], capture_output=True, text=True, env=cli_env(), cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    rows = {(r["V"], r["A"], r["D"]): r for r in json.loads(res.stdout)}
    # both spellings' episodes pooled, both spellings' profiles joined
    assert (
        rows[(8, 8, 10)]["n"] == 2 and rows[(8, 8, 10)]["latency_ms"] == 30.0 and rows[(4, 6, 3)]["latency_ms"] == 40.0
    )
    assert path.read_bytes() == before and version(path) == 3  # a reader never writes
