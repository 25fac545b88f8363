"""Controllers: registry, specs, the per-chunk rules, the router, the split and cost accounting."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from eebench.budget import Budget
from eebench.controllers import controller_names, parse_controller, register_controller
from eebench.controllers.base import CONTROLLERS, Controller, first_agreement
from eebench.errors import EEBenchError


class FakePolicy:
    """The geometry a controller binds to: smolvla-tiny's (depth 8, exits 2/4/6, D 10)."""

    full_budget = Budget(8, 8, 10)
    vlm_exits = [2, 4, 6]
    expert_exits = [2, 4, 6]

    def budget(self, spec):
        b = Budget.parse(spec) if isinstance(spec, str) else spec
        return b.validate(8, 8, self.vlm_exits, self.expert_exits)


def test_registry_refuses_a_second_name_and_answers_unknown_names():
    cls = controller_names() and parse_controller("static").__class__
    with pytest.raises(ValueError, match="already registered"):
        @register_controller("static")
        class Other(Controller):  # noqa: F841
            def act(self, ctx, run):
                raise AssertionError
    assert CONTROLLERS["static"] is cls
    with pytest.raises(EEBenchError, match="did you mean 'adaptive-steps'"):
        parse_controller("adaptive-stepz")
    with pytest.raises(EEBenchError, match="did you mean 'threshold'"):
        parse_controller("adaptive-steps:treshold=0.1")
    with pytest.raises(EEBenchError, match="not a valid float"):
        parse_controller("adaptive-steps:threshold=abc")


def test_specs_are_canonical_with_every_parameter():
    p = FakePolicy()
    assert parse_controller("static").bind(p).spec == "static:vad=8,8,10"
    assert parse_controller("static:4,6,3").bind(p).spec == parse_controller("static:vad=4,6,3").bind(p).spec
    assert parse_controller("adaptive-steps").bind(p).spec == "adaptive-steps:threshold=0.05,steps=1-2-10,v=8,a=8"
    assert parse_controller("consistency-exit:threshold=0.1").bind(p).spec == (
        "consistency-exit:threshold=0.1,exits=2-4-6-8,v=8,d=10")
    with pytest.raises(EEBenchError, match="impossible budget"):
        parse_controller("consistency-exit:exits=3-8").bind(p)
    with pytest.raises(EEBenchError, match="two increasing levels"):
        parse_controller("adaptive-steps:steps=2-1").bind(p)


class Ladder:
    """A runner whose chunk at budget b is a constant tensor; records what was run."""

    def __init__(self, values):
        import torch

        self.values, self.ran, self.torch = values, [], torch

    def __call__(self, budget):
        self.ran.append(budget)
        return self.torch.full((1, 10, 4), float(self.values[budget]))


def test_adaptive_steps_stops_at_the_first_agreeing_step_count():
    c = parse_controller("adaptive-steps:threshold=0.05").bind(FakePolicy())
    agree = Ladder({Budget(8, 8, 1): 0.50, Budget(8, 8, 2): 0.53, Budget(8, 8, 10): 9.0})
    actions, budget = c.act(None, agree)
    assert budget == Budget(8, 8, 2) and agree.ran == [Budget(8, 8, 1), Budget(8, 8, 2)]
    assert float(actions.mean()) == pytest.approx(0.53)
    differ = Ladder({Budget(8, 8, 1): 0.0, Budget(8, 8, 2): 0.2, Budget(8, 8, 10): 0.21})
    assert c.act(None, differ)[1] == Budget(8, 8, 10) and len(differ.ran) == 3


def test_consistency_exit_goes_deeper_only_on_disagreement():
    c = parse_controller("consistency-exit:threshold=0.05").bind(FakePolicy())
    run = Ladder({Budget(8, 2, 10): 0.0, Budget(8, 4, 10): 0.3, Budget(8, 6, 10): 0.32, Budget(8, 8, 10): 5.0})
    assert c.act(None, run)[1] == Budget(8, 6, 10)
    assert run.ran == [Budget(8, 2, 10), Budget(8, 4, 10), Budget(8, 6, 10)]
    assert first_agreement(Ladder({Budget(1, 1, 1): 0, Budget(1, 1, 2): 1}), [Budget(1, 1, 1), Budget(1, 1, 2)], 0.1)[
        1
    ] == Budget(1, 1, 2)


def test_task_map_reads_best_out_and_refuses_missing_tasks(tmp_path):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"policy": "p", "benchmark": "metaworld", "budgets": {"reach-v3": [4, 6, 3]}}))
    c = parse_controller(f"task-map:{path}").bind(FakePolicy())
    assert c.budget_for("reach-v3", "") == Budget(4, 6, 3)
    assert c.spec.startswith("task-map:map=") and c.params()["path"] == str(path)
    with pytest.raises(EEBenchError, match="no budget for push-v3"):
        c.check_tasks(["reach-v3", "push-v3"])


def test_router_routes_unseen_instructions_by_their_words():
    from eebench.controllers.router import RouterFit

    rates = pd.DataFrame({"task": ["door-open", "door-open", "drawer-close", "drawer-close"],
                          "V": [8, 4, 8, 4], "A": [8, 8, 8, 8], "D": [10, 10, 10, 10],
                          "n": [4] * 4, "successes": [4, 1, 0, 3]})
    fit = RouterFit.build(rates, pd.DataFrame(), {"door-open": "open the door with a revolving joint",
                                                  "drawer-close": "push and close a drawer"})
    assert fit.route("open a window with a joint") == Budget(8, 8, 10)  # nearest: door-open
    assert fit.route("close the box drawer") == Budget(4, 8, 10)  # nearest: drawer-close
    # no shared word: all fitted tasks weigh the same -> best pooled (4+0 vs 1+3: tie, the cheaper 4,8,10)
    assert fit.route("xyzzy") == Budget(4, 8, 10)


def _split_store(path):
    """Two tasks, two budgets, 4 seeds; each fold says the opposite about which budget works."""
    from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

    store = ResultsStore.open(path)
    run = store.start_run("eval", policy="p", exits_id="none", device="cpu")
    recs = []
    tasks = {"door-open-v3": "easy", "door-close-v3": "easy", "drawer-open-v3": "medium"}
    for task, group in tasks.items():
        for b in [(8, 8, 10), (4, 8, 10)]:
            for e in range(4):
                seed = 1000 + e
                good = (8, 8, 10) if seed % 2 == 0 else (4, 8, 10)
                if task == "drawer-open-v3":  # the odd one out: the other way round
                    good = (4, 8, 10) if seed % 2 == 0 else (8, 8, 10)
                recs.append(EpisodeRecord("p", "none", "metaworld", group, task, Budget(*b), e, seed, b == good))
    store.add_episodes(run, recs)
    for b, g in [((8, 8, 10), 2.0), ((4, 8, 10), 1.0)]:
        store.add_profile(run, ProfileRecord("p", "none", Budget(*b), "cpu", "float32", gflops_profiler=g,
                                             latency_median_ms=10 * g))
    store.finish_run(run, "ok")
    return store


def test_fitted_selections_never_read_the_episodes_they_are_scored_on(tmp_path):
    from eebench.controllers.compare import compare

    with _split_store(tmp_path / "s.sqlite") as store:
        doc = compare(store, "metaworld")
    rows = {(r["name"], r["judged"]): r for r in doc["rows"]}
    for fold in doc["folds"]:
        assert not set(fold["fit_seeds"]) & set(fold["scored_seeds"]) and fold["fit_seeds"]
    # in-sample every task has a 50% budget at best; chosen on one fold and scored on the other,
    # every choice is wrong: a selection that peeked at the scored fold could not score 0
    assert rows[("oracle per task", "in-sample")]["rate"] == 0.5
    assert rows[("oracle per task", "held-out")]["rate"] == 0.0
    assert rows[("router", "held-out")]["rate"] == 0.0
    assert rows[("best static", "held-out")]["episodes"] == 12


def test_router_leave_one_task_out_is_fitted_without_the_scored_task(tmp_path):
    from eebench.controllers.compare import compare

    with _split_store(tmp_path / "s.sqlite") as store:
        doc = compare(store, "metaworld")
    loto = next(r for r in doc["rows"] if r["judged"] == "leave-one-task-out")
    # Independently: without door-open, its nearest task is door-close ("door"), whose fold-f best
    # is the budget that is wrong for door-open on the other fold too -> 0 of 4. drawer-open's
    # neighbours disagree with it by construction: their fold-f best is right for drawer-open on
    # the other fold -> 4 of 4. door-close mirrors door-open -> 0 of 4. A router that had seen
    # the scored task would route it to its own fold-f best: 0 of 12.
    assert (loto["successes"], loto["episodes"]) == (4, 12)


def test_chunk_cost_accounting_against_profile_records(tmp_path):
    from eebench.controllers.compare import controller_rows
    from eebench.store import EpisodeRecord
    from eebench.summary import cost_table, load_scope

    store = _split_store(tmp_path / "s.sqlite")
    run = store.start_run("eval", policy="p", exits_id="none", device="cpu")
    spec = "adaptive-steps:threshold=0.05,steps=1-2-10,v=8,a=8"
    # episode 0: 3 chunks, runs 3 x (4,8,10) + 1 x (8,8,10), overhead 1 ms/chunk;
    # episode 1: 1 chunk, runs 1 x (8,8,10), overhead 2 ms/chunk
    executed = {0: ["4,8,10", "4,8,10", "8,8,10"], 1: ["8,8,10"]}  # the budget each chunk executed
    for e, counts, chunks, oh in [(0, {"4,8,10": 3, "8,8,10": 1}, 3, 1.0), (1, {"8,8,10": 1}, 1, 2.0)]:
        store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "door-open-v3", None, e,
                                             1000 + e, e == 0, controller=spec, budget_counts=counts, chunks=chunks,
                                             chunk_budgets=executed[e], controller_overhead_ms=oh))
    scope = load_scope(store, "metaworld")
    assert not (scope.episodes["V"] == 0).any()  # controller rows stay out of the static budgets
    [row] = controller_rows(store, "metaworld", scope, cost_table(store, scope).drop(columns=["device"]))
    # by hand: GFLOPs (3*1 + 1*2 + 1*2) / 4 chunks; latency (3*10 + 20 + 20) / 4 + (3*1 + 1*2) / 4
    assert row.gflops == pytest.approx(7 / 4)
    assert row.latency_ms == pytest.approx(70 / 4 + 5 / 4)
    assert (row.n, row.successes, row.detail["chunks"]) == (2, 1, 4)
    assert row.detail["executed"] == {"4,8,10": 0.5, "8,8,10": 0.5}  # where the 4 chunks stopped
    store.close()


def _version(path) -> int:
    import sqlite3

    with sqlite3.connect(path) as conn:
        return conn.execute("SELECT version FROM schema_version").fetchone()[0]


@pytest.mark.parametrize("start", [1, 2])
def test_v1_and_v2_stores_migrate_to_v3_with_controller_in_the_key(tmp_path, start):
    import shutil
    import sqlite3
    from pathlib import Path

    from eebench.store import SCHEMA_VERSION, EpisodeRecord, ResultsStore, migrate_v1

    path = tmp_path / "old.sqlite"
    shutil.copy(Path(__file__).parent / "fixtures" / "store_v1.sqlite", path)  # written by the v1 release
    if start == 2:  # the v2 step alone, as a v2 release wrote its files
        conn = sqlite3.connect(path, isolation_level=None)
        conn.row_factory = sqlite3.Row
        conn.execute("BEGIN")
        migrate_v1(conn.cursor())
        conn.execute("COMMIT")
        conn.close()
    with sqlite3.connect(path) as conn:
        n = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    with ResultsStore.open(path, create=False) as reader:  # readers migrate a copy in memory only
        assert len(reader.episodes(mode=None, controller=None)) == n
    assert _version(path) == start
    with ResultsStore.open(path) as store:
        df = store.episodes(mode=None, controller=None)
        assert len(df) == n and set(df["controller"]) == {"static"} and _version(path) == SCHEMA_VERSION
        r = df.iloc[0]
        rec = EpisodeRecord(
            r["policy"],
            r["exits_id"],
            r["benchmark"],
            r["group"],
            r["task"],
            Budget(int(r["V"]), int(r["A"]), int(r["D"])),
            int(r["episode"]),
            int(r["seed"]),
            True,
            render=r["render"],
            mode=r["mode"],
            step_limit=int(r["step_limit"]),
            policy_id=r["policy_id"],
        )
        run = store.start_run("eval", policy="p")
        assert not store.add_episode(run, rec)  # the same key: already there
        assert store.add_episode(
            run, EpisodeRecord(**{**rec.__dict__, "budget": None, "controller": "adaptive-steps:x"})
        )


def test_figure_plots_the_table_values(tmp_path):
    from eebench.controllers.compare import compare
    from eebench.plots.controllers import controllers_plot, draw_controllers

    with _split_store(tmp_path / "s.sqlite") as store:
        doc = compare(store, "metaworld")
    fig = draw_controllers(doc, ["flops", "latency"])
    plotted = set()
    for line in fig.axes[0].lines:
        xs, ys = line.get_data()
        plotted |= {(round(float(x), 6), round(float(y), 6)) for x, y in zip(xs, ys)}
    for r in doc["rows"]:
        assert (round(r["gflops_per_chunk"], 6), round(100 * r["rate"], 6)) in plotted, r["name"]
    assert fig.axes[0].get_xlabel() == "GFLOPs per action chunk" and "ms" in fig.axes[1].get_xlabel()
    paths = controllers_plot(doc, tmp_path)
    assert sorted(p.suffix for p in paths) == [".pdf", ".png"] and all(p.stat().st_size > 0 for p in paths)


def test_every_row_costs_per_chunk_episodes_weighed_by_their_length(tmp_path):
    """Per-task rows and controllers share one weighting: a mean over chunks, not episodes."""
    from eebench.controllers.compare import compare
    from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

    cheap, dear = (4, 8, 10), (8, 8, 10)
    store = ResultsStore.open(tmp_path / "w.sqlite")
    run = store.start_run("eval", policy="smolvla-tiny", exits_id="none", device="cpu")
    recs = []
    # door-open works only at the cheap budget and runs 48 steps (10 chunks of smolvla-tiny's 5
    # actions); door-close only at the dear one, 7 steps (2 chunks)
    for task, good, steps in [("door-open-v3", cheap, 48), ("door-close-v3", dear, 7)]:
        for b in (cheap, dear):
            for e in range(2):
                recs.append(EpisodeRecord("smolvla-tiny", "none", "metaworld", "easy", task, Budget(*b), e, 1000 + e,
                                          b == good, steps=steps))
    store.add_episodes(run, recs)
    spec = "adaptive-steps:threshold=0.05,steps=1-2-10,v=8,a=8"
    store.add_episode(run, EpisodeRecord("smolvla-tiny", "none", "metaworld", "easy", "door-open-v3", None, 0, 1000,
                                         True, steps=48, controller=spec, budget_counts={"4,8,10": 3},
                                         chunks=3, chunk_budgets=["4,8,10"] * 3))
    for b, g in [(dear, 3.0), (cheap, 1.0)]:
        store.add_profile(run, ProfileRecord("smolvla-tiny", "none", Budget(*b), "cpu", "float32", gflops_profiler=g,
                                             latency_median_ms=10 * g))
    store.finish_run(run, "ok")
    with store:
        doc = compare(store, "metaworld")
    rows = {(r["name"], r["judged"]): r for r in doc["rows"]}
    # by hand: the oracle runs door-open cheap (2 episodes x 10 chunks x 1 GFLOP) and door-close
    # dear (2 x 2 chunks x 3): 32 GFLOPs over 24 chunks; a mean over episodes would say 2.0
    for judged in ("in-sample", "held-out"):
        oracle = rows[("oracle per task", judged)]
        assert oracle["gflops_per_chunk"] == pytest.approx(32 / 24), judged
        assert oracle["latency_ms_per_chunk"] == pytest.approx(320 / 24)
        assert oracle["chunks"] == 24 and oracle["rate"] == 1.0
    static = next(r for r in doc["rows"] if r["kind"] == "static" and r["budget"] == list(cheap))
    assert (static["gflops_per_chunk"], static["chunks"]) == (1.0, 24)
    [ctl] = [r for r in doc["rows"] if r["kind"] == "controller"]
    assert (ctl["gflops_per_chunk"], ctl["chunks"]) == (1.0, 3)  # its stored chunks
    assert "ceil(steps / 5)" in doc["cost_weighting"]
