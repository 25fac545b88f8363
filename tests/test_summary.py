"""Wilson intervals against independently computed values, and the budget table rules."""

from __future__ import annotations

import math
from statistics import NormalDist

import pytest

from eebench.errors import EEBenchError
from eebench.store import ResultsStore
from eebench.summary import axis_of, budget_table, cost_table, load_scope, order_budgets, wilson_interval


def reference_wilson(k: int, n: int) -> tuple[float, float]:
    """Roots of (k/n - p)^2 = z^2 p (1 - p) / n, solved as a quadratic in p."""
    z = NormalDist().inv_cdf(0.975)
    phat = k / n
    a = 1 + z * z / n
    b = -(2 * phat + z * z / n)
    c = phat * phat
    disc = math.sqrt(b * b - 4 * a * c)
    return ((-b - disc) / (2 * a), (-b + disc) / (2 * a))


@pytest.mark.parametrize("k,n", [(0, 10), (5, 10), (10, 10), (8, 30), (1, 1), (27, 30), (420, 840)])
def test_wilson_matches_reference(k, n):
    lo, hi = wilson_interval(k, n)
    rlo, rhi = reference_wilson(k, n)
    assert lo == pytest.approx(max(0.0, rlo), abs=1e-12)
    assert hi == pytest.approx(min(1.0, rhi), abs=1e-12)


def test_wilson_known_values():
    # published textbook values (Newcombe 1998, method 3): 0/10 -> [0, 0.2775], 10/10 -> [0.7225, 1]
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    assert wilson_interval(8, 30) == pytest.approx((0.14182, 0.44448), abs=1e-5)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_axis_rules_and_order():
    full = (16, 16, 10)
    assert [axis_of(b, full) for b in [(16, 16, 10), (4, 16, 10), (16, 8, 10), (16, 16, 2), (8, 16, 2)]] == [
        "full", "V", "A", "D", "joint"]
    assert order_budgets([(8, 8, 3), (16, 16, 2), (4, 16, 10), (16, 16, 10), (8, 16, 10)], full) == [
        (16, 16, 10), (8, 16, 10), (4, 16, 10), (16, 16, 2), (8, 8, 3)]


def test_budget_table_joins_costs(small_store):
    store = ResultsStore.open(small_store, create=False)
    scope = load_scope(store, "metaworld")
    assert scope.full == (16, 16, 10) and scope.policy == "smolvla-metaworld"
    table = budget_table(scope, cost_table(store, scope))
    assert len(table) == 8 and (table["n"] == 8 * 6).all()
    assert set(table["latency_source"]) == {"profile"}
    full = table[table["axis"] == "full"].iloc[0]
    assert full["latency_ms"] == pytest.approx(5 + 1.5 * 16 + 0.4 * 160)
    assert full["gflops"] == pytest.approx(160 + 1.2 * 160)
    assert full["ci_low"] <= full["rate"] <= full["ci_high"]
    full_flops = budget_table(scope, cost_table(store, scope, flops="full"))
    assert full_flops[full_flops["axis"] == "full"]["gflops"].iloc[0] == pytest.approx(full["gflops"] * 1.3)


def test_latency_falls_back_to_episodes(tmp_path):
    from storedata import populate

    store = ResultsStore.open(populate(tmp_path / "noprof.sqlite", n_tasks=4, profile=False), create=False)
    scope = load_scope(store, "metaworld")
    table = budget_table(scope, cost_table(store, scope))
    assert set(table["latency_source"]) == {"episodes"} and table["gflops"].isna().all()


def test_scope_errors(tmp_path, small_store):
    empty = ResultsStore.open(tmp_path / "empty.sqlite")
    with pytest.raises(EEBenchError, match="no episodes"):
        load_scope(empty, "metaworld")
    store = ResultsStore.open(small_store, create=False)
    with pytest.raises(EEBenchError, match="did you mean 'metaworld'"):
        load_scope(store, "metaworl")
    with pytest.raises(EEBenchError, match="unknown policy"):
        load_scope(store, "metaworld", policy="nope")
