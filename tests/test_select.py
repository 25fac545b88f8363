"""`best` on a hand-made store whose answer is known, with cost caps that change it."""

from __future__ import annotations

import json

import pytest

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.select import choose_best, load_budget_map, selection_to_json, write_budget_map
from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore
from eebench.summary import cost_table, load_scope, rate_table

FULL, V8, D2, JOINT = (16, 16, 10), (8, 16, 10), (16, 16, 2), (8, 8, 3)
# successes out of 10 per (task, budget)
WINS = {
    ("t1", FULL): 6, ("t1", V8): 8, ("t1", D2): 8, ("t1", JOINT): 9,
    ("t2", FULL): 5, ("t2", V8): 7, ("t2", D2): 7, ("t2", JOINT): 2,
}
COST = {FULL: (100.0, 300.0), V8: (80.0, 200.0), D2: (30.0, 250.0), JOINT: (20.0, 150.0)}  # (latency ms, GFLOPs)


@pytest.fixture
def hand_store(tmp_path):
    path = tmp_path / "hand.sqlite"
    store = ResultsStore.open(path)
    run = store.start_run("eval", policy="p", device="cpu")
    for (task, b), wins in WINS.items():
        group = "easy" if task == "t1" else "medium"
        for e in range(10):
            store.add_episode(
                run, EpisodeRecord("p", "none", "metaworld", group, task, Budget(*b), e, 1000 + e, e < wins)
            )
    prof = store.start_run("profile", policy="p", device="cpu")
    for b, (lat, gf) in COST.items():
        store.add_profile(
            prof, ProfileRecord("p", "none", Budget(*b), "cpu", "float32", gflops_profiler=gf, latency_median_ms=lat)
        )
    store.close()
    return path


def select(path, **caps):
    store = ResultsStore.open(path, create=False)
    scope = load_scope(store, "metaworld")
    return choose_best(rate_table(scope.episodes, ["task", "V", "A", "D"]),
                       cost_table(store, scope).drop(columns=["device"]), scope.full, **caps)


def test_best_without_cap(hand_store):
    sel = select(hand_store)
    # t2: V8 and D2 tie at 70%; D2 is cheaper (30 ms < 80 ms)
    assert sel.budgets == {"t1": JOINT, "t2": D2}
    assert sel.oracle_mean == pytest.approx(0.8) and sel.full_mean == pytest.approx(0.55)
    assert sel.full_is_best == 0


@pytest.mark.parametrize("caps,expected,oracle", [
    ({"max_latency_ms": 25}, {"t1": JOINT, "t2": JOINT}, 0.55),
    ({"max_latency_ms": 50}, {"t1": JOINT, "t2": D2}, 0.8),
    ({"max_gflops": 220}, {"t1": JOINT, "t2": V8}, 0.8),
    ({"max_gflops": 160, "max_latency_ms": 10}, {}, None),
])
def test_cost_cap_changes_the_answer(hand_store, caps, expected, oracle):
    sel = select(hand_store, **caps)
    assert sel.budgets == expected
    if oracle is not None:
        assert sel.oracle_mean == pytest.approx(oracle)
    else:
        assert sel.skipped == ["t1", "t2"]


def test_budget_map_round_trip(hand_store, tmp_path):
    sel = select(hand_store)
    doc = selection_to_json(sel, "p", "metaworld", "none", "default")
    path = write_budget_map(tmp_path / "maps" / "m.json", doc)
    raw = json.loads(path.read_text())
    assert raw["budgets"] == {"t1": [8, 8, 3], "t2": [16, 16, 2]} and raw["policy"] == "p"
    bmap = load_budget_map(path)
    assert bmap.benchmark == "metaworld" and bmap.budget_for("t2") == Budget(16, 16, 2)
    with pytest.raises(EEBenchError, match="the budget map has no budget for task 't3'"):
        bmap.budget_for("t3")


def test_budget_map_errors(tmp_path):
    with pytest.raises(EEBenchError, match="no budget map"):
        load_budget_map(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"policy": "p", "benchmark": "m", "budgets": {"t": [1, 2]}}')
    with pytest.raises(EEBenchError, match=r"expected \[V, A, D\]"):
        load_budget_map(bad)
    bad.write_text("{")
    with pytest.raises(EEBenchError, match="not JSON"):
        load_budget_map(bad)


def test_a_budget_map_runs_in_the_mode_it_was_chosen_in(tmp_path):
    import json

    from eebench.errors import EEBenchError
    from eebench.evaluate import plan_budgets
    from eebench.select import load_budget_map

    path = tmp_path / "map.json"
    path.write_text(
        json.dumps({"policy": "p", "benchmark": "metaworld", "mode": "truncate", "budgets": {"reach-v3": [4, 8, 10]}})
    )
    assert load_budget_map(path).mode == "truncate"
    with pytest.raises(EEBenchError, match="chosen in mode truncate: run it with --mode truncate"):
        plan_budgets(None, [], [], str(path), mode="exits")
