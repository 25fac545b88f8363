"""The FLOP-count cache (eebench.profiling.cache): a counted budget answers with the same record
without building the model or importing torch; anything in its key changed is a miss."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from helpers import ROOT, cli_env

from eebench.budget import Budget
from eebench.profiling import cache as caching

# a record's fields that say when and how it was made, not what was measured
_PROVENANCE = {"created", "flops_from", "machine"}


def _measured(rec) -> dict:
    return {k: v for k, v in rec.to_dict().items() if k not in _PROVENANCE}


def _cli_in_process_without_torch(*args, home):
    """Run the CLI in a fresh interpreter; stderr's last line says whether torch / lerobot got imported."""
    code = ("import sys\nfrom eebench.cli import main\nsys.argv = ['eebench', *sys.argv[1:]]\ntry:\n    main()\n"
            "finally:\n    print('imported', 'torch' in sys.modules, 'lerobot' in sys.modules, file=sys.stderr)\n")
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT,
                          env={**cli_env(), "EEBENCH_HOME": str(home)}, timeout=600)


def test_a_repeated_meta_profile_answers_from_the_cache_without_torch(tmp_path, monkeypatch):
    from eebench.profiling.record import profile_budgets

    monkeypatch.setenv("EEBENCH_HOME", str(tmp_path / "home"))
    [cold] = profile_budgets("smolvla-tiny", device="meta")
    assert cold.flops_from == "counted" and cold.count_s > 0
    [hot] = profile_budgets("smolvla-tiny", device="meta")
    assert hot.flops_from == "cache" and _measured(hot) == _measured(cold)  # same record, same cold time

    out = _cli_in_process_without_torch("profile", "--device", "meta", "--json", "--results",
                                        str(tmp_path / "p.sqlite"), home=tmp_path / "home")
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip().splitlines()[-1] == "imported False False"
    [rec] = json.loads(out.stdout)["records"]
    assert rec["flops_from"] == "cache" and rec["flops_profiler"] == cold.flops_profiler
    assert rec["policy_id"] == cold.policy_id and rec["params_added"] == cold.params_added
    from eebench.store import ResultsStore

    stored = ResultsStore.open(tmp_path / "p.sqlite", create=False).profiles(policy="smolvla-tiny")
    assert list(stored["gflops_profiler"].round(9)) == [round(cold.gflops_profiler, 9)]  # stored as if counted


def test_info_is_the_meta_build_then_answers_without_torch(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("EEBENCH_HOME", str(tmp_path / "home"))
    shape = caching.describe("smolvla-tiny")
    assert shape.parameter_counts() == tiny.parameter_counts()
    assert (shape.full_budget, shape.vlm_exits, shape.policy_id) == (tiny.full_budget, tiny.vlm_exits, tiny.policy_id())
    assert shape.budgets("v") == tiny.budgets("v")
    out = _cli_in_process_without_torch("info", "--policy", "smolvla-tiny", "--json", home=tmp_path / "home")
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip().splitlines()[-1] == "imported False False"
    info = json.loads(out.stdout)
    assert info["params"]["base"] == tiny.parameter_counts()["base"] and info["full_budget"] == [8, 8, 10]


def _count(n: int) -> caching.Count:
    return caching.Count(totals={"profiler": n, "complete": n + 1}, gflops={"profiler": {}, "complete": {}},
                         analytic=None, count_s=1.5)


def test_every_part_of_the_key_and_the_versions_matter(tmp_path, monkeypatch):
    store = caching.CountCache(tmp_path)
    policy = caching.policy_key("smolvla-tiny")
    key = caching.count_key(policy, Budget(4, 6, 3), 8, "exits", "float32", "meta")
    store.put_count(key, _count(7))
    assert store.count(key).totals == {"profiler": 7, "complete": 8} and store.count(key).source == "cache"
    for other in (
        caching.count_key(policy, Budget(4, 6, 2), 8, "exits", "float32", "meta"),
        caching.count_key(policy, Budget(4, 6, 3), 9, "exits", "float32", "meta"),
        caching.count_key(policy, Budget(4, 6, 3), 8, "truncate", "float32", "meta"),
        caching.count_key(policy, Budget(4, 6, 3), 8, "exits", "bfloat16", "meta"),
        caching.count_key(policy, Budget(4, 6, 3), 8, "exits", "float32", "cpu"),
        caching.count_key(caching.policy_key("smolvla-testbed"), Budget(4, 6, 3), 8, "exits", "float32", "meta"),
    ):
        assert store.count(other) is None, other
    assert caching.CountCache(tmp_path, read=False).count(key) is None  # --no-cache
    real = caching.versions()
    monkeypatch.setattr(caching, "versions", lambda: {**real, "lerobot": "0.0.0"})  # an upgrade is a miss
    assert store.count(key) is None
    monkeypatch.setattr(caching, "versions", lambda: {**real, "eebench_code": "edited"})  # so is an edit
    assert store.count(key) is None
    monkeypatch.setattr(caching, "versions", lambda: real)
    [entry] = tmp_path.glob("count-*.json")
    entry.write_text(entry.read_text()[:20])  # a torn or corrupt entry is a miss, overwritten by the next count
    assert store.count(key) is None
    store.put_count(key, _count(9))
    assert store.count(key).totals["profiler"] == 9


def test_a_checkpoint_directory_is_keyed_by_its_config_and_weights_content(tmp_path):
    import os

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text('{"type": "smolvla"}')
    weights = ckpt / "model.safetensors"
    weights.write_bytes(b"x" * 10)
    first = caching.policy_key(str(ckpt))
    assert caching.policy_key(str(ckpt)) == first
    stamp = weights.stat()
    weights.write_bytes(b"y" * 10)  # other weights of the same size, the modification time restored
    os.utime(weights, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    assert weights.stat().st_mtime_ns == stamp.st_mtime_ns and caching.policy_key(str(ckpt)) != first
    weights.write_bytes(b"x" * 10)
    (ckpt / "config.json").write_text('{"type": "smolvla", "n_action_steps": 3}')  # reconfigured
    assert caching.policy_key(str(ckpt)) != first
    assert caching.policy_key("lerobot/smolvla_base") is None  # a hub id is never cached
    from eebench.errors import EEBenchError

    with pytest.raises(EEBenchError, match="no exits checkpoint"):
        caching.policy_key("smolvla-tiny", exits=tmp_path / "nope")


@pytest.mark.parametrize("garbage", ["[]", "null", "7", '{"key": 1}', "wrong fields", "unknown field",
                                     "missing field", "wrong type", "value null"])
def test_an_entry_of_another_shape_is_a_miss(tmp_path, garbage):
    """Valid JSON that is not an entry this version writes is counted again, never a traceback."""
    store = caching.CountCache(tmp_path)
    key = caching.count_key(caching.policy_key("smolvla-tiny"), Budget(4, 6, 3), 8, "exits", "float32", "meta")
    store.put_count(key, _count(7))
    [path] = tmp_path.glob("count-*.json")
    entry = json.loads(path.read_text())
    value = entry["value"]
    text = {"wrong fields": json.dumps({**entry, "value": {"a": 1}}),
            "unknown field": json.dumps({**entry, "value": {**value, "surprise": 1}}),
            "missing field": json.dumps({**entry, "value": {k: v for k, v in value.items() if k != "totals"}}),
            "wrong type": json.dumps({**entry, "value": {**value, "count_s": "slow"}}),
            "value null": json.dumps({**entry, "value": None})}.get(garbage, garbage)
    path.write_text(text)
    assert store.count(key) is None
    store.put_count(key, _count(9))  # the recount overwrites it
    assert store.count(key).totals["profiler"] == 9


def test_a_shape_entry_of_another_shape_is_recounted_through_the_cli(tmp_path):
    """`profile --device meta` over cache entries of the wrong shape counts again (exit 0), and refreshes them."""
    from helpers import invoke

    env = {"EEBENCH_HOME": tmp_path / "home"}
    args = ["profile", "--device", "meta", "--vad", "4,6,3", "--json", "--results", tmp_path / "p.sqlite"]
    first = invoke(*args, env=env)
    assert first.returncode == 0, first.stderr
    entries = sorted((tmp_path / "home" / "cache" / "flops").rglob("*.json"))
    assert {p.name.split("-")[0] for p in entries} == {"shape", "count"}
    for path, garbage in zip(entries, ("[]", "null")):
        path.write_text(garbage)
    again = invoke(*args, env=env)
    assert again.returncode == 0 and "Traceback" not in again.stderr, again.stderr
    counted = json.loads(again.stdout)["records"]
    assert {r["flops_from"] for r in counted} == {"counted"}
    assert all(isinstance(json.loads(path.read_text()).get("value"), dict) for path in entries)  # refreshed


@pytest.mark.parametrize("name", ["eebench.profiling.cache", "eebench.policies.exits_files"])
def test_docstring_examples(name):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_an_unwritable_cache_is_noted_once_per_command(tmp_path):
    """Every budget's count would be an entry: the note that none can be kept comes once."""
    from helpers import invoke

    home = tmp_path / "home"
    home.mkdir()
    (home / "cache").write_text("a file where the cache folder goes\n")
    out = invoke("profile", "--policy", "smolvla-tiny", "--device", "meta", "--vad", "8,8,10", "--vad", "8,4,10",
                 "--vad", "4,8,5", "--json", "--results", tmp_path / "p.sqlite", env={"EEBENCH_HOME": str(home)})
    assert out.returncode == 0, out.stderr
    assert out.stderr.count("note: cannot write the FLOP-count cache") == 1, out.stderr
    assert len(json.loads(out.stdout)["records"]) == 3
