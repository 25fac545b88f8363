"""Paired verdicts and repeated cross-fitting on small stores: the parity split reproduces the
figures of the code before it, the paired columns agree with statsmodels, duplicates count once,
and the router never routes a task by one that shares its instruction."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest
from helpers import invoke

from eebench.analysis.scope import ScopeOptions
from eebench.budget import Budget
from eebench.heldout import PARITY, FoldScheme
from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

FIXTURE = json.loads((Path(__file__).parent / "fixtures" / "heldout_parity.json").read_text())


@pytest.fixture(scope="module")
def parity_stores(tmp_path_factory):
    """The stores tests/fixtures/heldout_parity.json was computed on, by the two-fold cross-fitting
    (``--folds 2 --repeats 1``)."""
    from analysis_data import make_store
    from storedata import populate

    root = tmp_path_factory.mktemp("parity")
    cells = [((V, A, D), "exits") for V, A, D in itertools.product((16, 8, 4), (16, 8, 4), (10, 5, 2))]
    return {"a": populate(root / "a.sqlite", n_tasks=8, episodes=10, seed=3),
            "b": populate(root / "b.sqlite", n_tasks=5, episodes=7, seed=11),
            "c": make_store(root / "c.sqlite", cells, profiles=cells, episodes=8)}


def _folds(held: dict) -> set:
    """A held-out document's folds as (fold the choice was made on, choice, successes, n), either layout."""
    out = set()
    for f in held["folds"]:
        chosen_on = f["chosen_on_fold"] if "chosen_on_fold" in f else f["chosen_on_folds"][0]
        out.add((chosen_on, json.dumps(f["choice"], sort_keys=True), f["successes"], f["n"]))
    return out


@pytest.mark.parametrize("name", ["a", "b", "c"])
def test_best_parity_split_reproduces_the_figures_before_repeats(parity_stores, name):
    from eebench.select import best_document

    with ResultsStore.open(parity_stores[name], create=False) as store:
        doc = best_document(store, "metaworld", ScopeOptions(), scheme=FoldScheme(2, 1))
    want = FIXTURE["stores"][name]
    for key in ("success", "ci_low", "ci_high", "successes", "n"):
        assert doc["held_out"][key] == want["held_out"][key], key
    assert _folds(doc["held_out"]) == _folds(want["held_out"])
    assert (doc["in_sample"]["successes"], doc["in_sample"]["n"]) == (
        want["in_sample"]["successes"],
        want["in_sample"]["n"],
    )


@pytest.mark.parametrize("rule", ["within-full-ci", "best", "at-least-full"])
def test_compose_parity_split_reproduces_the_figures_before_repeats(parity_stores, rule):
    from eebench.analysis import compose as co

    with ResultsStore.open(parity_stores["c"], create=False) as store:
        found = co.compose_in_store(store, "metaworld", ScopeOptions(), rule)
    doc = co.compose_document(found, found.scope.episodes, "gflops", "profiler", FoldScheme(2, 1))
    want = FIXTURE["stores"]["compose" if rule == "within-full-ci" else f"compose {rule}"]
    assert doc["joint"] == want["joint"]
    for key in ("success", "successes", "n"):
        assert doc["held_out"][key] == want["held_out"][key], key
    assert _folds(doc["held_out"]) == _folds(want["held_out"])


def test_repeated_folds_give_mean_spread_and_interval(parity_stores):
    from eebench.select import best_document

    with ResultsStore.open(parity_stores["a"], create=False) as store:
        doc = best_document(store, "metaworld", ScopeOptions(), scheme=FoldScheme())
    held = doc["held_out"]
    assert held["scheme"]["folds"] == 5 and held["scheme"]["repeats"] == 20 and len(held["per_repeat"]) == 20
    assert held["success"] == pytest.approx(sum(held["per_repeat"]) / 20)
    assert held["min"] <= held["success"] <= held["max"] and held["sd"] > 0  # the split matters on this store
    assert held["ci_low"] < held["success"] < held["ci_high"] and held["n"] == doc["in_sample"]["n"]
    assert "over 20 repeats" in held["text"]
    # every repeat reports each episode of the chosen budgets once
    vs = held["vs_full"]
    assert vs["pairs"] == held["n"] and vs["ci_low"] <= vs["difference"] <= vs["ci_high"] and vs["detectable"] > 0


def test_fold_scheme_deals_balanced_folds_and_repeat_zero_is_sorted():
    import pandas as pd

    ep = pd.DataFrame({"task": ["t"] * 10 + ["u"] * 10, "seed": list(range(10)) * 2})
    scheme = FoldScheme(5, 3, seed=1)
    assert scheme.assign(ep, 0).tolist() == [s % 5 for s in range(10)] * 2
    for r in (1, 2):
        folds = scheme.assign(ep, r)
        assert sorted(folds[ep["task"] == "t"].value_counts().tolist()) == [2] * 5
    assert scheme.assign(ep, 1).tolist() != scheme.assign(ep, 2).tolist()  # the repeats are different dealings
    assert scheme.assign(ep, 1).tolist() == FoldScheme(5, 3, seed=1).assign(ep, 1).tolist()  # and seeded


def _cli(store, *args):
    return invoke(*args, "--results", store)


def test_best_cli_folds_and_repeats(parity_stores):
    store = parity_stores["b"]
    two = _cli(store, "best", "metaworld", "--held-out", "--folds", "2", "--repeats", "1")
    assert two.returncode == 0, two.stderr
    ho = FIXTURE["stores"]["b"]["held_out"]
    assert f"({ho['successes']}/{ho['n']})" in two.stdout and "vs full, paired" in two.stdout
    many = _cli(store, "best", "metaworld", "--held-out")
    assert "5-fold by seed, mean of 20 repeats" in many.stdout and "SD" in many.stdout and "detects" in many.stdout
    bad = _cli(store, "best", "metaworld", "--held-out", "--folds", "9")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
    assert "9 folds needs at least 9 seeds per task" in bad.stderr and "--folds 7" in bad.stderr


def test_summary_vs_full_agrees_with_statsmodels(parity_stores):
    tables = pytest.importorskip("statsmodels.stats.contingency_tables")
    from eebench.summary import summary_table

    with ResultsStore.open(parity_stores["b"], create=False) as store:
        table = summary_table(store, "metaworld", "budget", ScopeOptions(), vs="full")
        ep = store.episodes(benchmark="metaworld")
    full = ep[(ep["V"] == 16) & (ep["A"] == 16) & (ep["D"] == 10)].set_index(["task", "seed"])["success"]
    for row in table.itertuples():
        if row.axis == "full":
            assert row.vs_pairs != row.vs_pairs  # NaN: the reference itself
            continue
        mine = ep[(ep["V"] == row.V) & (ep["A"] == row.A) & (ep["D"] == row.D)].set_index(["task", "seed"])["success"]
        a, b = mine.loc[full.index].astype(bool), full.astype(bool)
        b10, b01 = int((a & ~b).sum()), int((~a & b).sum())
        assert row.vs_pairs == len(full) and row.vs_diff == pytest.approx((b10 - b01) / len(full))
        assert row.vs_p == pytest.approx(tables.mcnemar([[0, b10], [b01, 0]], exact=True).pvalue)
        assert row.vs_low <= row.vs_diff <= row.vs_high
    proc = _cli(parity_stores["b"], "results", "summary", "metaworld", "--vs", "full")
    assert proc.returncode == 0 and "Δ pp [95%]" in proc.stdout and "detect" in proc.stdout
    assert max(len(line) for line in proc.stdout.splitlines()) <= 80  # the caption too


def _write(store, policy_id, exits_id, task, group, budget, seeds, wins, controller="static"):
    run = store.start_run("eval", policy="p", exits_id=exits_id, device="cpu")
    store.add_episodes(run, [EpisodeRecord("p", exits_id, "metaworld", group, task, Budget(*budget), i, s, wins(s),
                                           10, 1.0, 5.0, render="fast@64", policy_id=policy_id, controller=controller)
                             for i, s in enumerate(seeds)])
    store.finish_run(run, "ok")


def test_an_episode_stored_under_two_exits_ids_counts_once(tmp_path):
    """The full budget under the plain policy and under an exits id (same weights, seeds): every report
    counts each (task, seed) once."""
    from eebench.analysis import compose as co
    from eebench.controllers.compare import compare
    from eebench.select import best_document
    from eebench.summary import summary_table

    path = tmp_path / "dup.sqlite"
    seeds = range(1000, 1010)
    with ResultsStore.open(path) as store:
        for task, group in (("reach-v3", "easy"), ("push-v3", "medium")):
            _write(store, "w", "none", task, group, (8, 8, 10), seeds, lambda s: s % 2 == 0)
            _write(store, "w", "e1", task, group, (8, 8, 10), seeds, lambda s: s % 2 == 0)  # the same episodes again
            for b in [(4, 8, 10), (8, 4, 10), (8, 8, 2), (4, 4, 2)]:
                _write(store, "w", "e1", task, group, b, seeds, lambda s: s % 3 == 0)
        run = store.start_run("profile", policy="p", device="cpu")
        for b in [(8, 8, 10), (4, 8, 10), (8, 4, 10), (8, 8, 2), (4, 4, 2)]:
            store.add_profile(run, ProfileRecord("p", "e1", Budget(*b), "cpu", "float32", gflops_profiler=sum(b),
                                                 latency_median_ms=float(sum(b)), policy_id="w"))
        store.finish_run(run, "ok")
        opts = ScopeOptions(exits="e1")
        summary = summary_table(store, "metaworld", "budget", opts)
        assert summary.loc[summary["axis"] == "full", "n"].item() == 20  # not 40
        best = best_document(store, "metaworld", opts, scheme=PARITY)
        assert best["in_sample"]["n"] == best["held_out"]["n"] == 20
        assert best["full_mean_success"] == pytest.approx(0.5)
        found = co.compose_in_store(store, "metaworld", opts)
        doc = co.compose_document(found, found.scope.episodes, "gflops", "profiler")
        assert doc["base"]["n"] == 20 and doc["paired"]["pairs"] == 20
        rows = {r["name"]: r for r in compare(store, "metaworld", opts)["rows"]}
        assert rows["static Full 8,8,10"]["episodes"] == 20


def test_router_never_routes_a_task_by_one_that_shares_its_instruction(tmp_path):
    """push-v3 and push-back-v3 read the same instruction. Budget X wins only on them, Y only on
    door-open. A router left without push-v3 alone would route it by push-back-v3 (cosine 1) to X
    and win; left without both, it routes every task by the others' budget and loses every time."""
    from eebench.controllers.compare import compare

    X, Y = (8, 8, 10), (4, 8, 10)
    tasks = {"push-v3": ("medium", X), "push-back-v3": ("medium", X), "door-open-v3": ("easy", Y)}
    with ResultsStore.open(tmp_path / "r.sqlite") as store:
        for task, (group, good) in tasks.items():
            for b in (X, Y):
                _write(store, "w", "none", task, group, b, range(1000, 1004), lambda s, b=b, good=good: b == good)
        run = store.start_run("profile", policy="p", device="cpu")
        for b in (X, Y):
            store.add_profile(run, ProfileRecord("p", "none", Budget(*b), "cpu", "float32", gflops_profiler=sum(b),
                                                 latency_median_ms=float(sum(b)), policy_id="w"))
        store.finish_run(run, "ok")
        doc = compare(store, "metaworld")
    assert doc["instruction_groups"] == [["push-back-v3", "push-v3"]]
    [unseen] = [r for r in doc["rows"] if r["judged"] == "leave-one-instruction-out"]
    assert unseen["name"] == "router LOIO" and unseen["instruction_groups"] == [["push-back-v3", "push-v3"]]
    assert (unseen["successes"], unseen["episodes"]) == (0, 12)
    held = next(r for r in doc["rows"] if r["name"] == "router" and r["judged"] == "held-out")
    assert held["successes"] == 12  # fitted with every task (other seeds), the router is right everywhere
    ref = next(r for r in doc["rows"] if r["name"] == "best static" and r["judged"] == "held-out")
    assert "vs_best_static" not in ref and unseen["vs_best_static"]["pairs"] == 12
    assert unseen["vs_best_static"]["difference"] < 0 < held["vs_best_static"]["difference"]


def test_compose_paired_rule_needs_non_inferiority():
    """The paired rule takes a point only if the paired interval of (point - full) stays above -margin."""
    import pandas as pd

    from eebench.analysis import compose as co
    from eebench.stats import paired_difference_interval

    full, close, far = (16, 16, 10), (8, 16, 10), (16, 8, 10)
    rows = []
    for seed in range(200):
        base = seed % 2 == 0
        rows += [dict(task="t", seed=seed, V=full[0], A=full[1], D=full[2], success=base),
                 # close: the same outcomes but 2 of 200 pairs lost; far: 30 pairs lost
                 dict(task="t", seed=seed, V=close[0], A=close[1], D=close[2], success=base and seed not in (0, 2)),
                 dict(task="t", seed=seed, V=far[0], A=far[1], D=far[2], success=base and seed % 20 != 0)]
    ep = pd.DataFrame(rows)
    rates = co.pooled_rates(ep)
    comp = co.compose_budget(rates, full, "paired-non-inferior", episodes=ep, margin=0.05)
    assert paired_difference_interval(98, 0, 2, 100)[0] > -0.05  # close is shown non-inferior
    assert paired_difference_interval(90, 0, 10, 100)[0] < -0.05  # far is not
    assert comp.points == {"V": close, "A": full, "D": full} and comp.margin == 0.05
    assert "-5 pp" in comp.to_json()["rule_text"]
    # the rule before: both lie within full's Wilson interval (50% of 200: 43.1-56.9%)
    assert co.compose_budget(rates, full, "within-full-ci").points["A"] == far


def test_sweep_dry_run_says_the_episodes_a_difference_needs(tmp_path):
    import math

    from eebench.stats import design_power

    proc = _cli(tmp_path / "none.sqlite", "sweep", "paper-metaworld-heatmap", "--policy", "smolvla-tiny", "--dry-run",
                "--detect", "10", "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)["detect"]
    assert d["tasks"] == 50 and d["episodes_per_cell"] == 30 and d["detect"] == pytest.approx(0.1)
    assert d["episodes_per_cell_needed"] == math.ceil(d["pairs_needed"] / 50)
    # at the design's own detectable difference, the design is just enough
    again = design_power(d["detectable_now"], 50, 30)
    assert again["episodes_per_cell_needed"] in (30, 31)
    bad = _cli(
        tmp_path / "none.sqlite", "sweep", "paper-metaworld-heatmap", "--policy", "smolvla-tiny", "--detect", "10"
    )
    assert bad.returncode == 2 and "add --dry-run" in bad.stderr


@pytest.mark.parametrize("args,words", [
    (["best", "metaworld", "--held-out", "--folds", "1"], ["--folds must be at least 2"]),
    (["compose", "metaworld", "--held-out", "--repeats", "0"], ["--repeats must be at least 1"]),
    (["results", "summary", "metaworld", "--vs", "3,3,3"], ["--vs 3,3,3", "no episodes at (3,3,3)", "full"]),
    (["results", "summary", "--vs", "full"], ["--vs compares budgets within one benchmark"]),
    (["report", "metaworld", "--repeats", "0"], ["--repeats must be at least 1"]),
])
def test_bad_paired_options_are_one_line(parity_stores, args, words):
    proc = _cli(parity_stores["b"], *args)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("eebench: error: ") and all(w in line for w in words), line
