"""eebench.stats against independent implementations: statsmodels, an independent port of
Newcombe's method 10, exact enumeration of McNemar's power, and published tables."""

from __future__ import annotations

import math
import random

import pytest

from eebench import stats


def newcombe10_port(a: int, b: int, c: int, d: int) -> tuple[float, float]:
    """Newcombe (1998) method 10, written from the paper: Wilson limits as the roots of the score
    quadratic (not the closed form eebench uses), phi with the continuity correction."""
    n = a + b + c + d
    z = 1.959963984540054

    def wilson_roots(k: int) -> tuple[float, float]:
        # (1 + z^2/n) p^2 - (2 phat + z^2/n) p + phat^2 = 0
        ph = k / n
        qa, qb, qc = 1 + z * z / n, -(2 * ph + z * z / n), ph * ph
        disc = math.sqrt(max(0.0, qb * qb - 4 * qa * qc))
        return (0.0 if k == 0 else (-qb - disc) / (2 * qa), 1.0 if k == n else (-qb + disc) / (2 * qa))

    p1, p2 = (a + b) / n, (a + c) / n
    (l2, u2), (l3, u3) = wilson_roots(a + b), wilson_roots(a + c)
    denom = (a + b) * (c + d) * (a + c) * (b + d)
    if denom == 0:
        phi = 0.0
    else:
        num = a * d - b * c
        num = max(num - n / 2, 0) if num > 0 else num
        phi = num / math.sqrt(denom)
    theta = p1 - p2
    dl = math.sqrt(max(0.0, (p1 - l2) ** 2 - 2 * phi * (p1 - l2) * (u3 - p2) + (u3 - p2) ** 2))
    du = math.sqrt(max(0.0, (u2 - p1) ** 2 - 2 * phi * (u2 - p1) * (p2 - l3) + (p2 - l3) ** 2))
    return (max(-1.0, theta - dl), min(1.0, theta + du))


def random_tables(count: int, seed: int = 7):
    rng = random.Random(seed)
    for _ in range(count):
        n = rng.randint(1, 120)
        cuts = sorted(rng.randint(0, n) for _ in range(3))
        yield (cuts[0], cuts[1] - cuts[0], cuts[2] - cuts[1], n - cuts[2])


def test_newcombe_matches_an_independent_port_on_random_tables():
    for table in random_tables(3000):
        got, want = stats.paired_difference_interval(*table), newcombe10_port(*table)
        assert got == pytest.approx(want, abs=1e-9), table


@pytest.mark.parametrize("table,expected", [
    ((1, 1, 7, 12), (-0.5069, -0.0256)),  # Fagerland, Lydersen & Laake (2014): Bentur et al. (2009)
    ((59, 6, 16, 80), (-0.1186, -0.0046)),  # ... Cavo et al. (2012)
])
def test_newcombe_published_tables(table, expected):
    low, high = stats.paired_difference_interval(*table)
    assert (round(low, 4), round(high, 4)) == expected


def test_wilson_matches_statsmodels():
    proportion = pytest.importorskip("statsmodels.stats.proportion")
    rng = random.Random(3)
    for _ in range(500):
        n = rng.randint(1, 300)
        k = rng.randint(0, n)
        want = proportion.proportion_confint(k, n, alpha=0.05, method="wilson")
        assert stats.wilson_interval(k, n) == pytest.approx(want, abs=1e-12)


def test_mcnemar_exact_matches_statsmodels():
    tables = pytest.importorskip("statsmodels.stats.contingency_tables")
    for a, b, c, d in random_tables(800, seed=11):
        want = tables.mcnemar([[a, b], [c, d]], exact=True).pvalue
        assert stats.mcnemar_exact_p(b, c) == pytest.approx(want, rel=1e-12, abs=1e-15), (a, b, c, d)


@pytest.mark.parametrize("b,c,p", [
    (12, 2, 212 / 2**14),  # 2 (C(14,0) + C(14,1) + C(14,2)) / 2^14
    (3, 3, 1.0),
    (0, 0, 1.0),
    (0, 5, 2 / 2**5),
    (6, 16, 0.052478790283203125),  # Cavo et al.: Fagerland et al. report 0.052
])
def test_mcnemar_exact_known_tables(b, c, p):
    assert stats.mcnemar_exact_p(b, c) == pytest.approx(p, rel=1e-12)


def exact_mcnemar_power(n: int, discordance: float, d: float) -> float:
    """Power of the exact McNemar test at the 5% level, by enumerating every outcome of n pairs."""
    p_first = (discordance + d) / 2 / discordance  # share of discordant pairs won by the first arm

    def pmf(k: int, m: int, p: float) -> float:
        return math.comb(m, k) * p**k * (1 - p) ** (m - k)

    power = 0.0
    for m in range(n + 1):
        pm = pmf(m, n, discordance)
        if pm < 1e-13:
            continue
        power += pm * sum(pmf(b, m, p_first) for b in range(m + 1) if stats.mcnemar_exact_p(b, m - b) < 0.05)
    return power


@pytest.mark.parametrize("n,discordance", [(100, 0.3), (100, 0.1), (50, 0.5), (200, 0.2), (60, 0.05)])
def test_detectable_difference_has_about_80_percent_exact_power(n, discordance):
    d = stats.paired_detectable_difference(n, discordance)
    psi = max(discordance, d)
    # the normal approximation against the exact (slightly conservative) test: close to 80%
    assert 0.72 <= exact_mcnemar_power(n, psi, d) <= 0.86
    assert exact_mcnemar_power(n, max(discordance, 0.6 * d), 0.6 * d) < 0.55  # a smaller difference is missed
    assert stats.pairs_needed(d * 1.001, discordance) <= n <= stats.pairs_needed(d * 0.98, discordance)


def test_detectable_difference_edges():
    assert math.isnan(stats.paired_detectable_difference(0, 0.2))
    assert stats.paired_detectable_difference(2, 0.5) == math.inf
    # no discordance observed: a difference still needs discordant pairs, so it is finite and positive
    assert 0 < stats.paired_detectable_difference(100, 0.0) < 0.2
    # more pairs detect less
    assert stats.paired_detectable_difference(400, 0.3) < stats.paired_detectable_difference(100, 0.3)


def test_paired_table_and_document():
    pair = stats.Paired.of([1, 1, 0, 0, 1], [1, 0, 1, 0, 0])
    assert (pair.both, pair.only_first, pair.only_second, pair.neither) == (1, 2, 1, 1)
    assert pair.difference == pytest.approx(0.2) and pair.first_rate == pytest.approx(0.6)
    doc = pair.to_json()
    assert doc["pairs"] == 5 and doc["mcnemar_p"] == 1.0 and doc["ci_low"] < 0.2 < doc["ci_high"]
    assert "McNemar p" in pair.text() and "5 pairs" in pair.text()
    with pytest.raises(ValueError):
        stats.Paired.of([1, 0], [1])
