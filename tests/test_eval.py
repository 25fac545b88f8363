"""``eebench eval`` end to end on a real simulator: store rows, resume, one-line errors."""

from __future__ import annotations

import json

from helpers import ROOT, invoke


def eebench(*args, store):
    # in this process (helpers.invoke): the same entry point without re-importing lerobot per call
    return invoke(*args, env={"EEBENCH_RESULTS": store}, cwd=ROOT)


def test_two_budgets_two_tasks_write_eight_episodes_then_none(tmp_path):
    store = tmp_path / "store.sqlite"
    args = ["eval", "--policy", "smolvla-tiny", "--benchmark", "metaworld", "--tasks", "reach-v3,door-open-v3",
            "--vad", "8,8,10", "--vad", "4,6,3", "--episodes", "2", "--max-steps", "30", "--render", "fast", "--json"]
    first = eebench(*args, store=store)
    assert first.returncode == 0, first.stderr
    summary = json.loads(first.stdout)
    assert summary["written"] == 8 and summary["skipped"] == 0
    assert set(summary["success"]) == {"(8,8,10)", "(4,6,3)"}

    from eebench.store import ResultsStore

    rows = ResultsStore.open(store, create=False).episodes(benchmark="metaworld")
    assert len(rows) == 8
    assert sorted(set(rows["seed"])) == [1000, 1001] and set(rows["render"]) == {"fast@64"}
    assert set(rows["group"]) == {"easy"} and rows["steps"].max() <= 30
    assert rows["latency_ms"].notna().all()

    again = eebench(*args, store=store)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["written"] == 0 and json.loads(again.stdout)["skipped"] == 8
    assert len(ResultsStore.open(store, create=False).episodes(benchmark="metaworld")) == 8


def one_line(result) -> str:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("eebench: error: "), result.stderr
    return lines[0]


def test_unknown_task_and_benchmark_say_did_you_mean(tmp_path):
    store = tmp_path / "s.sqlite"
    line = one_line(eebench("eval", "--policy", "smolvla-tiny", "--tasks", "door-opn", "--episodes", "1", store=store))
    assert "did you mean" in line and "door-open" in line
    line = one_line(
        eebench("eval", "--policy", "smolvla-tiny", "--benchmark", "metawrld", "--tasks", "reach", store=store)
    )
    assert "did you mean 'metaworld'" in line


def test_impossible_budget_is_one_line(tmp_path):
    line = one_line(eebench("eval", "--policy", "smolvla-tiny", "--tasks", "reach", "--vad", "5,8,10",
                            store=tmp_path / "s.sqlite"))
    assert "impossible budget" in line and "[2, 4, 6, 8]" in line


def test_libero_one_task_one_episode_then_none(tmp_path):
    import pytest

    pytest.importorskip("libero")
    store = tmp_path / "store.sqlite"
    args = ["eval", "--policy", "smolvla-libero-tiny", "--benchmark", "libero", "--tasks", "libero_spatial:0",
            "--vad", "8,8,10", "--episodes", "1", "--max-steps", "10", "--render", "fast", "--json"]
    first = eebench(*args, store=store)
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["written"] == 1

    from eebench.store import ResultsStore

    (row,) = ResultsStore.open(store, create=False).episodes(benchmark="libero").to_dict("records")
    assert row["group"] == "libero_spatial" and row["steps"] == 10 and row["seed"] == 1000
    assert json.loads(eebench(*args, store=store).stdout)["written"] == 0


def test_pi05_budgets_evaluate_on_libero(tmp_path):
    import pytest

    pytest.importorskip("libero")
    store = tmp_path / "store.sqlite"
    result = eebench("eval", "--policy", "pi05-tiny", "--benchmark", "libero", "--tasks", "libero_spatial:0",
                     "--vad", "6,6,10", "--vad", "2,4,2", "--episodes", "1", "--max-steps", "5", "--render", "fast",
                     "--json", store=store)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["written"] == 2


def test_another_step_limit_is_another_episode(tmp_path):
    """A re-run with another --max-steps writes new episodes (the limit is part of the key), not '1 already in'."""
    store = tmp_path / "store.sqlite"
    base = ["eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--episodes", "1", "--render", "fast", "--json"]
    for limit in (5, 12):
        res = eebench(*base, "--max-steps", limit, store=store)
        assert res.returncode == 0, res.stderr
        out = json.loads(res.stdout)
        assert out["written"] == 1 and out["skipped"] == 0 and out["step_limits"] == {"reach-v3": limit}

    from eebench.store import ResultsStore

    rows = ResultsStore.open(store, create=False).episodes(benchmark="metaworld").sort_values("step_limit")
    assert (
        rows["step_limit"].tolist() == [5, 12]
        and rows["steps"].tolist()[0] == 5
        and 5 < rows["steps"].tolist()[1] <= 12
    )
    assert rows["policy_id"].nunique() == 1 and not rows["policy_id"].iloc[0].startswith(
        "name:"
    )  # the preset's fingerprint
    assert json.loads(eebench(*base, "--max-steps", 12, store=store).stdout)["skipped"] == 1


def test_modes_are_separate_episodes_and_reports(tmp_path):
    """--mode truncate then --mode exits both write their episode; a report of one mode never shows the other."""
    store = tmp_path / "store.sqlite"
    base = ["eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--vad", "4,8,10", "--episodes", "1",
            "--max-steps", "10", "--render", "fast", "--json"]
    for mode in ("truncate", "exits"):
        res = eebench(*base, "--mode", mode, store=store)
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["written"] == 1 and json.loads(res.stdout)["mode"] == mode

    from eebench.store import ResultsStore

    rows = ResultsStore.open(store, create=False).episodes(mode=None)
    assert sorted(rows["mode"]) == ["exits", "truncate"]
    for mode in ("truncate", "exits"):
        res = eebench("results", "summary", "metaworld", "--mode", mode, "--json", store=store)
        assert res.returncode == 0, res.stderr
        (row,) = json.loads(res.stdout)
        assert row["mode"] == mode and row["n"] == 1
    res = eebench("results", "summary", "metaworld", "--mode", "no-kv-synthesis", "--json", store=store)
    assert res.returncode == 2 and "no no-kv-synthesis episodes" in res.stderr and "--mode" in res.stderr
