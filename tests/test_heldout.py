"""Held-out selection: the split by seed and the cross-fitted oracle against a hand computation."""

from __future__ import annotations

import json
import random

import pandas as pd
import pytest
from helpers import invoke

from eebench.errors import EEBenchError
from eebench.heldout import cross_fit, seed_folds
from eebench.select import oracle_cross_fit

FULL, CHEAP = (16, 16, 10), (8, 16, 10)
COSTS = pd.DataFrame({"V": [16, 8], "A": [16, 16], "D": [10, 10], "latency_ms": [40.0, 30.0], "gflops": [300.0, 200.0]})


def hand_episodes() -> pd.DataFrame:
    """Two tasks, two budgets, seeds 1000..1003, rows shuffled (the split must sort seeds)."""
    outcomes = {("t1", FULL): [1, 0, 1, 0], ("t1", CHEAP): [1, 1, 0, 0],
                ("t2", FULL): [1, 1, 1, 1], ("t2", CHEAP): [0, 1, 0, 1]}
    rows = [dict(task=t, V=b[0], A=b[1], D=b[2], seed=1000 + i, success=bool(s), latency_ms=1.0)
            for (t, b), wins in outcomes.items() for i, s in enumerate(wins)]
    random.Random(3).shuffle(rows)
    return pd.DataFrame(rows)


def test_seed_folds_alternate_sorted_seeds_per_task():
    ep = hand_episodes()
    folds = seed_folds(ep)
    for (task, seed), fold in zip(zip(ep["task"], ep["seed"]), folds):
        assert fold == (seed - 1000) % 2, (task, seed)


def test_oracle_cross_fit_matches_hand_computation():
    # By hand (fold 0 = seeds 1000, 1002; fold 1 = seeds 1001, 1003; ties go to the cheaper budget):
    #   in-sample: t1 ties 2/4 vs 2/4 -> cheap, 2/4; t2 full 4/4 -> 6/8
    #   chosen on fold 0: t1 full (2/2 vs 1/2), t2 full (2/2 vs 0/2); on fold 1: t1 0/2 + t2 2/2
    #   chosen on fold 1: t1 cheap (1/2 vs 0/2), t2 cheap (tie 2/2) ; on fold 0: t1 1/2 + t2 0/2
    fit = oracle_cross_fit(hand_episodes(), COSTS, FULL)
    assert fit.choice == {"t1": CHEAP, "t2": FULL}
    assert (fit.in_sample.successes, fit.in_sample.n) == (6, 8)
    # part k is judged on fold k and chosen on the other: the choice made on fold 0 is judged on fold 1
    chosen_on = {1 - p.fold: (p.choice, (p.report.successes, p.report.n)) for p in fit.parts}
    assert [chosen_on[k][0] for k in (0, 1)] == [{"t1": FULL, "t2": FULL}, {"t1": CHEAP, "t2": CHEAP}]
    assert [chosen_on[k][1] for k in (0, 1)] == [(2, 4), (1, 4)]
    assert (fit.held_out.successes, fit.held_out.n) == (3, 8)
    doc = fit.to_json(lambda m: {t: list(b) for t, b in m.items()})
    assert set(doc) == {"in_sample", "held_out"} and doc["held_out"]["success"] == 3 / 8
    low, high = doc["in_sample"]["ci_low"], doc["in_sample"]["ci_high"]
    assert low < 6 / 8 < high


def test_cross_fit_needs_two_seeds_per_task():
    ep = hand_episodes()
    ep = ep[~((ep["task"] == "t2") & (ep["seed"] != 1000))]
    with pytest.raises(EEBenchError, match="t2 has 1"):
        cross_fit(ep, lambda df: None, lambda df, c: (0, len(df)))


def run_cli(*args, env_store):
    return invoke(*args, "--results", env_store)


def test_best_held_out_cli(small_store):
    held = run_cli("best", "metaworld", "--held-out", "--json", env_store=small_store)
    assert held.returncode == 0, held.stderr
    doc = json.loads(held.stdout)
    assert {"in_sample", "held_out"} <= set(doc)
    assert doc["in_sample"]["n"] == doc["held_out"]["n"]  # every episode of the chosen budgets judged once
    assert doc["in_sample"]["success"] >= doc["held_out"]["success"] - 0.5
    plain = run_cli("best", "metaworld", env_store=small_store)
    assert plain.returncode == 0 and "in-sample" in plain.stdout and "--held-out" in plain.stdout
    text = run_cli("best", "metaworld", "--held-out", env_store=small_store)
    assert "held-out" in text.stdout and "in-sample" in text.stdout


def test_best_held_out_needs_two_seeds_one_line(tmp_path):
    from storedata import populate

    store = populate(tmp_path / "one.sqlite", n_tasks=2, episodes=1)
    proc = run_cli("best", "metaworld", "--held-out", env_store=store)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("eebench: error: --held-out needs at least 2 seeds per task") and "--episodes" in line
