"""The statistics every verdict uses: Wilson intervals, paired differences, McNemar's exact test, power.

Budgets and controllers evaluated on the same (task, seed) episodes are compared **paired**: each
pair of episodes is one of four outcomes (both succeeded, only the first, only the second,
neither), and only the discordant pairs carry the difference. That is much tighter than two
separate Wilson intervals at the same cost.

* :func:`wilson_interval`: 95% Wilson score interval of one success rate;
* :func:`paired_difference_interval`: 95% interval of p1 - p2 from paired outcomes, Newcombe's
  method 10 (1998: the two rates' Wilson intervals combined with the pairs' correlation);
* :func:`mcnemar_exact_p`: McNemar's exact two-sided p-value (a binomial test on the discordant
  pairs: 2 P(X <= min(b, c)), X ~ Bin(b + c, 1/2), capped at 1);
* :func:`paired_detectable_difference`: the smallest true difference p1 - p2 that a two-sided 5%
  McNemar test detects with 80% power from ``n`` pairs (Connor 1987's normal approximation:
  ``sqrt(n) d = z_a sqrt(psi) + z_b sqrt(psi - d^2)``, psi the share of discordant pairs);
* :func:`pairs_needed`: the inverse, pairs needed to detect a difference ``d``.

    >>> lo, hi = wilson_interval(5, 10)
    >>> round(lo, 4), round(hi, 4)
    (0.2366, 0.7634)
    >>> lo, hi = paired_difference_interval(both=59, only_first=6, only_second=16, neither=80)
    >>> round(lo, 4), round(hi, 4)  # Fagerland et al.'s Cavo example: -0.1186 to -0.0046
    (-0.1186, -0.0046)
    >>> round(mcnemar_exact_p(12, 2), 5)  # 2 (1 + 14 + 91) / 2**14
    0.01294
    >>> d = Paired.of([True, True, False, True], [True, False, False, False])
    >>> d.difference, d.only_first, d.only_second, d.n
    (0.5, 2, 0, 4)
    >>> Paired.mean([Paired(1, 2, 0, 1), Paired(2, 1, 1, 0)]).only_first
    1.5
    >>> round(paired_detectable_difference(100, discordance=0.3) * 100, 1)  # pp, 100 pairs, 30% discordant
    15.2
    >>> pairs_needed(0.152, discordance=0.3)
    100

The detectable difference uses the discordance observed where the pairs exist; for planning
(:func:`planning_discordance`) it assumes the two budgets' outcomes independent at the stated
rates, which is the most discordance (and so the most episodes) a positive correlation between
budgets of one policy can need.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

Z95 = 1.959963984540054  # two-sided 95% normal quantile
Z80 = 0.8416212335729143  # one-sided 80% normal quantile (power)
ALPHA, POWER = 0.05, 0.80


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (stays inside [0, 1], sane at 0/n and n/n)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # At 0/n and n/n the bound is exactly 0 or 1; computed, it can miss by the last bit and put
    # the rate outside its own interval (negative error bars).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def paired_difference_interval(both: int, only_first: int, only_second: int, neither: int) -> tuple[float, float]:
    """95% interval of p1 - p2 from paired binary outcomes (Newcombe 1998, method 10).

    ``only_first``: pairs where the first succeeded and the second failed, and so on.
    """
    n = both + only_first + only_second + neither
    if n == 0:
        return (math.nan, math.nan)
    p1, p2 = (both + only_first) / n, (both + only_second) / n
    l1, u1 = wilson_interval(both + only_first, n)
    l2, u2 = wilson_interval(both + only_second, n)
    margins = (both + only_first, only_second + neither, both + only_second, only_first + neither)
    # the pairs' correlation, with Newcombe's continuity correction of a positive cross product
    cross = both * neither - only_first * only_second
    phi = 0.0
    if min(margins) > 0 and (cross > n / 2 or cross < 0):
        phi = (cross - n / 2 if cross > 0 else cross) / math.sqrt(math.prod(margins))
    delta = p1 - p2
    low = delta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    high = delta + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return (max(-1.0, low), min(1.0, high))


def mcnemar_exact_p(only_first: int, only_second: int) -> float:
    """McNemar's exact two-sided p-value from the discordant pair counts (1.0 when there are none)."""
    m = only_first + only_second
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(only_first, only_second) + 1)) / 2**m
    return min(1.0, 2 * tail)


def _connor(d: float, n: int, discordance: float, z_alpha: float, z_power: float) -> float:
    psi = max(discordance, d)  # a difference d needs at least d of the pairs discordant
    return math.sqrt(n) * d - z_alpha * math.sqrt(psi) - z_power * math.sqrt(max(0.0, psi - d * d))


def paired_detectable_difference(n: int, discordance: float, z_alpha: float = Z95, z_power: float = Z80) -> float:
    """Smallest |p1 - p2| detectable with 80% power by a two-sided 5% paired test on ``n`` pairs.

    ``discordance`` is the share of pairs whose outcomes differ (observed, or assumed for
    planning); NaN when there are no pairs.
    """
    if n <= 0:
        return math.nan
    lo, hi = 0.0, 1.0
    if _connor(hi, n, discordance, z_alpha, z_power) < 0:  # not even a 100 pp difference (n < 4)
        return math.inf
    for _ in range(60):  # bisection: to far below a percentage point
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if _connor(mid, n, discordance, z_alpha, z_power) < 0 else (lo, mid)
    return hi


def pairs_needed(d: float, discordance: float, z_alpha: float = Z95, z_power: float = Z80) -> int:
    """Pairs a two-sided 5% paired test needs to detect a true difference ``d`` with 80% power."""
    if not 0 < d <= 1:
        raise ValueError(f"a difference in (0, 1] is needed, not {d}")
    psi = max(discordance, d)
    return math.ceil(((z_alpha * math.sqrt(psi) + z_power * math.sqrt(max(0.0, psi - d * d))) / d) ** 2)


def planning_discordance(rate: float, d: float) -> float:
    """The discordance of two budgets at rates ``rate`` and ``rate - d`` whose outcomes are independent."""
    other = min(1.0, max(0.0, rate - d))
    return rate * (1 - other) + other * (1 - rate)


def design_power(detect: float, tasks: int, episodes: int, rate: float = 0.5) -> dict[str, Any]:
    """What a grid of ``episodes`` per task and budget over ``tasks`` tasks can tell two budgets apart by,
    and the episodes per cell it needs to detect ``detect`` (a share: 0.1 is 10 pp) at 80% power.

    Paired on the same (task, seed) and pooled over tasks; the two budgets' outcomes are assumed
    independent at ``rate`` and ``rate - detect`` (the most discordance, so the most episodes, that
    budgets of one policy need: their outcomes correlate positively).

        >>> d = design_power(0.10, tasks=10, episodes=10)
        >>> d["pairs_needed"], d["episodes_per_cell_needed"], round(d["detectable_now"] * 100, 1)
        (391, 40, 19.6)
    """
    if not 0 < detect <= 1:
        raise ValueError(f"a difference in (0, 1] is needed, not {detect}")
    need = pairs_needed(detect, planning_discordance(rate, detect))
    have = tasks * episodes

    def now(d: float) -> float:  # the detectable difference at this design, with the discordance it implies
        return paired_detectable_difference(have, planning_discordance(rate, d)) - d

    lo, hi = 1e-6, 1.0
    if now(hi) > 0:
        lo = hi = math.inf
    for _ in range(60):
        if not math.isfinite(hi):
            break
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if now(mid) > 0 else (lo, mid)
    return {
        "detect": detect,
        "rate": rate,
        "tasks": tasks,
        "episodes_per_cell": episodes,
        "pairs": have,
        "pairs_needed": need,
        "episodes_per_cell_needed": math.ceil(need / tasks),
        "detectable_now": hi,
        "assumption": f"paired per (task, seed) and pooled over tasks; outcomes of the two budgets independent at "
        f"{rate:.0%} and {rate - detect:.0%} success (budgets of one policy correlate, so need fewer); "
        "two-sided 5% McNemar test, 80% power",
    }


@dataclass(frozen=True)
class Paired:
    """Paired outcomes of a first and a second arm over the same episodes, and what they support."""

    both: float  # counts of pairs (means over repeats may be fractional: :meth:`mean`)
    only_first: float
    only_second: float
    neither: float

    @classmethod
    def of(cls, first: Iterable[Any], second: Iterable[Any]) -> Paired:
        """The table of two equally long outcome sequences (truthy: success), pair by pair."""
        counts = [0, 0, 0, 0]
        for a, b in zip(first, second, strict=True):
            counts[(0 if a else 2) + (0 if b else 1)] += 1
        return cls(*counts)

    @classmethod
    def mean(cls, tables: list[Paired]) -> Paired:
        """The four counts averaged over ``tables`` (repeats of one comparison): the interval and
        the detectable difference read the mean counts, McNemar's p the rounded discordant ones."""
        if len(tables) == 1:
            return tables[0]
        m = len(tables)
        return cls(*(sum(getattr(t, f) for t in tables) / m for f in ("both", "only_first", "only_second", "neither")))

    @property
    def n(self) -> int:
        return round(self.both + self.only_first + self.only_second + self.neither)

    @property
    def first_rate(self) -> float:
        return (self.both + self.only_first) / self.n if self.n else math.nan

    @property
    def second_rate(self) -> float:
        return (self.both + self.only_second) / self.n if self.n else math.nan

    @property
    def difference(self) -> float:
        """p1 - p2."""
        return (self.only_first - self.only_second) / self.n if self.n else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return paired_difference_interval(self.both, self.only_first, self.only_second, self.neither)

    @property
    def p_value(self) -> float:
        return mcnemar_exact_p(round(self.only_first), round(self.only_second)) if self.n else math.nan

    @property
    def discordance(self) -> float:
        return (self.only_first + self.only_second) / self.n if self.n else math.nan

    @property
    def detectable(self) -> float:
        """The smallest difference these many pairs detect at 80% power, at the observed discordance."""
        return paired_detectable_difference(self.n, self.discordance) if self.n else math.nan

    def to_json(self) -> dict[str, Any]:
        low, high = self.interval
        nan = lambda x: None if isinstance(x, float) and not math.isfinite(x) else x  # noqa: E731
        return {"pairs": self.n, "both": self.both, "only_first": self.only_first, "only_second": self.only_second,
                "neither": self.neither, "difference": nan(self.difference), "ci_low": nan(low), "ci_high": nan(high),
                "mcnemar_p": nan(self.p_value), "detectable": nan(self.detectable)}

    def text(self) -> str:
        """``+5.0 pp [-2.1, +12.0], McNemar p 0.23, detects 9.8 pp (60 pairs)``."""
        if not self.n:
            return "no pairs"
        low, high = self.interval
        return (f"{self.difference * 100:+.1f} pp [{low * 100:+.1f}, {high * 100:+.1f}], McNemar p {self.p_value:.2g}, "
                f"{detects_text(self.detectable)} ({self.n} pairs)")


def detects_text(detectable: float) -> str:
    """``detects 9.8 pp`` (the smallest difference at 80% power), or that nothing below 100 pp is."""
    if not math.isfinite(detectable):
        return "detects no difference (too few pairs)"
    return f"detects {detectable * 100:.1f} pp"


POWER_NOTE = ("detectable: the smallest true difference a two-sided 5% paired test (McNemar) finds with 80% "
              "power from these pairs, at their observed discordance")
