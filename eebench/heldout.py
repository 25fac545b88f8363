"""Selection judged on episodes it did not choose on: K folds by seed, repeated, and cross-fitting.

Choosing the best of many noisy success rates and reporting that same rate flatters the choice
(the winner's curse). :func:`cross_fit` reports both numbers:

* **in-sample** (the paper's convention): select on all episodes, report on the same episodes;
* **held-out** (repeated K-fold cross-fitting): deal each task's seeds into K folds, select on
  K - 1 of them and report on the one left out, for every fold in turn; every episode is reported
  on exactly once per repeat, by a choice made without it. One split is one draw: the figure
  depends on it, so the dealing is repeated R times with seeded shuffles and the held-out figure
  is the **mean over repeats**, with the spread over repeats (SD, range) beside it. Its 95%
  interval is the Wilson interval of the mean rate at the episodes each repeat reports on: the
  repeats average out the split, not the episodes' own noise.

The folds (:class:`FoldScheme`): within each task the distinct seeds are sorted; repeat 0 deals
them in turn (rank mod K: with K = 2 the even and odd ranks, the two-fold "parity" split of
:data:`PARITY`), later repeats deal a shuffle seeded by (scheme seed, repeat, task). Every budget
of a task ran the same seeds (``eval --seed S --episodes N`` runs seeds S..S+N-1), so an episode
and its counterparts at the other budgets land in the same fold, and dealing (rather than cutting
in blocks) keeps the folds balanced when some budgets ran fewer episodes than others. The
commands default to 5 folds and 20 repeats (``--folds``, ``--repeats``); ``--folds 2 --repeats 1``
is the parity split, which is also this module's default.

A *selector* maps an episodes frame to a choice (anything: a task -> budget map, one budget); a
*scorer* maps an episodes frame and a choice to ``(successes, n)`` of the episodes the choice
would run. Figures are pooled successes with a 95% Wilson interval (with the same episodes per
task, the pooled rate is the mean over tasks).

    >>> import pandas as pd
    >>> ep = pd.DataFrame({
    ...     "task": ["t"] * 8, "seed": [0, 1, 2, 3] * 2,
    ...     "budget": ["a"] * 4 + ["b"] * 4,
    ...     "success": [1, 1, 0, 0,   1, 0, 1, 0]})
    >>> def pick(df):            # the budget with the higher success on these episodes (ties: "a")
    ...     rates = df.groupby("budget")["success"].mean()
    ...     return rates.idxmax()
    >>> def score(df, budget):   # successes and episodes of that budget
    ...     rows = df[df["budget"] == budget]
    ...     return int(rows["success"].sum()), len(rows)
    >>> fit = cross_fit(ep, pick, score)
    >>> fit.in_sample.successes, fit.in_sample.n
    (2, 4)
    >>> [(p.fold, p.choice) for p in fit.parts]   # fold 0 (seeds {0, 2}) judges a, chosen on seeds {1, 3}
    [(0, 'a'), (1, 'b')]
    >>> fit.held_out.successes, fit.held_out.n   # a on seeds {0, 2}: 1/2; b on seeds {1, 3}: 0/2
    (1, 4)
    >>> rep = cross_fit(ep, pick, score, FoldScheme(folds=2, repeats=4))
    >>> len(rep.parts), rep.held_out.repeats
    (8, 4)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from eebench.errors import EEBenchError

if TYPE_CHECKING:
    import pandas as pd

Selector = Callable[["pd.DataFrame"], Any]
Scorer = Callable[["pd.DataFrame", Any], tuple[int, int]]


@dataclass(frozen=True)
class FoldScheme:
    """How held-out selection deals each task's seeds into folds, and how often."""

    folds: int = 5
    """K: folds per task; a choice is made on K - 1 of them and reported on the one left out."""
    repeats: int = 20
    """R: dealings of the seeds; repeat 0 deals the sorted seeds in turn, later ones a seeded shuffle."""
    seed: int = 0
    """Seeds the shuffles of repeats 1 and up."""

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise EEBenchError(
                f"--folds must be at least 2, not {self.folds} (a choice needs episodes to be judged on)"
            )
        if self.repeats < 1:
            raise EEBenchError(f"--repeats must be at least 1, not {self.repeats}")

    def assign(self, episodes: pd.DataFrame, repeat: int = 0) -> pd.Series:
        """Fold (0..K-1) of every episode row in dealing ``repeat``.

        >>> import pandas as pd
        >>> FoldScheme(2, 1).assign(pd.DataFrame({"task": ["a", "a", "a", "b", "b"], "seed": [7, 3, 5, 3, 3]})).tolist()
        [0, 0, 1, 0, 0]
        """
        import random

        import pandas as pd

        folds = pd.Series(0, index=episodes.index, dtype=int)
        for task, rows in episodes.groupby("task", sort=False):
            seeds = sorted(rows["seed"].unique())
            if repeat:
                random.Random(f"{self.seed}/{repeat}/{task}").shuffle(seeds)
            rank = {s: i for i, s in enumerate(seeds)}
            folds.loc[rows.index] = [rank[s] % self.folds for s in rows["seed"]]
        return folds

    def to_json(self) -> dict[str, Any]:
        return {"folds": self.folds, "repeats": self.repeats, "seed": self.seed,
                "split": f"per task, seeds dealt into {self.folds} folds (repeat 0: sorted seeds in turn; "
                         f"repeats 1 and up: a seeded shuffle); chosen on {self.folds - 1} folds, reported on the "
                         f"one left out, every fold in turn; {self.repeats} repeat{'s' * (self.repeats != 1)}"}

    def text(self) -> str:
        """``5 folds x 20 repeats``, or ``the 2-fold parity split``."""
        if self == PARITY:
            return "chosen on one half of each task's seeds, judged on the other, both ways"
        return (f"{self.folds}-fold by seed, mean of {self.repeats} repeat{'s' * (self.repeats != 1)}")


PARITY = FoldScheme(folds=2, repeats=1)  # each task's sorted seeds alternating between two folds


def seed_folds(episodes: pd.DataFrame) -> pd.Series:
    """Fold (0 or 1) of every episode row in the parity split: within each task, seeds sorted and alternated.

    >>> import pandas as pd
    >>> seed_folds(pd.DataFrame({"task": ["a", "a", "a", "b", "b"], "seed": [7, 3, 5, 3, 3]})).tolist()
    [0, 0, 1, 0, 0]
    """
    return PARITY.assign(episodes)


@dataclass(frozen=True)
class Estimate:
    """A pooled success figure: ``successes`` of ``n`` episodes and its 95% Wilson interval."""

    successes: int
    n: int

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else float("nan")

    @property
    def interval(self) -> tuple[float, float]:
        from eebench.stats import wilson_interval

        return wilson_interval(self.successes, self.n)

    def to_json(self) -> dict[str, Any]:
        low, high = self.interval
        return {"success": self.rate, "ci_low": low, "ci_high": high, "successes": self.successes, "n": self.n}

    def text(self) -> str:
        """``61.7% [49.0, 73.0] (37/60)``."""
        low, high = self.interval
        return f"{self.rate * 100:.1f}% [{low * 100:.1f}, {high * 100:.1f}] ({self.successes}/{self.n})"


@dataclass(frozen=True)
class HeldOut:
    """The held-out figure over repeats: each repeat's pooled report, their mean and spread."""

    estimates: tuple[Estimate, ...]  # one per repeat

    @property
    def repeats(self) -> int:
        return len(self.estimates)

    @property
    def rate(self) -> float:
        return sum(e.rate for e in self.estimates) / self.repeats

    @property
    def n(self) -> int:
        return self.estimates[0].n  # every repeat reports on every episode the choices run once

    @property
    def successes(self) -> float:
        """Successes of the one repeat, or their mean over repeats."""
        mean = sum(e.successes for e in self.estimates) / self.repeats
        return self.estimates[0].successes if self.repeats == 1 else mean

    @property
    def sd(self) -> float:
        import statistics

        return statistics.stdev(e.rate for e in self.estimates) if self.repeats > 1 else 0.0

    @property
    def interval(self) -> tuple[float, float]:
        from eebench.stats import wilson_interval

        return wilson_interval(self.rate * self.n, self.n) if self.repeats > 1 else self.estimates[0].interval

    def to_json(self) -> dict[str, Any]:
        low, high = self.interval
        rates = [e.rate for e in self.estimates]
        return {"success": self.rate, "ci_low": low, "ci_high": high, "successes": self.successes, "n": self.n,
                "repeats": self.repeats, "sd": self.sd, "min": min(rates), "max": max(rates),
                "interval": "Wilson at the mean rate and the episodes one repeat reports on" if self.repeats > 1
                            else "Wilson"}

    def text(self) -> str:
        """``61.7% [49.0, 73.0] (37/60)``; over repeats ``61.7% [49.0, 73.0], SD 2.1 pp, 58.3-65.0 over 20 repeats
        (60 episodes)``."""
        if self.repeats == 1:
            return self.estimates[0].text()
        low, high = self.interval
        rates = [e.rate * 100 for e in self.estimates]
        return (f"{self.rate * 100:.1f}% [{low * 100:.1f}, {high * 100:.1f}], SD {self.sd * 100:.1f} pp, "
                f"{min(rates):.1f}-{max(rates):.1f} over {self.repeats} repeats ({self.n} episodes)")


@dataclass(frozen=True)
class Part:
    """One fold of one repeat: the choice made without it, reported on it."""

    repeat: int
    fold: int  # the fold reported on
    choice: Any  # chosen on the other folds of this repeat
    report: Estimate
    scored: Any  # the index of the fold's episode rows (pd.Index)


@dataclass(frozen=True)
class CrossFit:
    """In-sample and held-out figures of one selection rule."""

    in_sample: Estimate  # chosen on all episodes, reported on the same
    choice: Any  # the in-sample choice
    scheme: FoldScheme
    parts: tuple[Part, ...]  # every (repeat, fold), in order

    @property
    def held_out(self) -> HeldOut:
        sums: dict[int, list[int]] = {}
        for p in self.parts:
            acc = sums.setdefault(p.repeat, [0, 0])
            acc[0] += p.report.successes
            acc[1] += p.report.n
        return HeldOut(tuple(Estimate(k, n) for k, n in sums.values()))

    @property
    def choices(self) -> list:
        """Every distinct held-out choice, in the order first made."""
        out: list = []
        for p in self.parts:
            if p.choice not in out:
                out.append(p.choice)
        return out

    def to_json(self, choice_json: Callable[[Any], Any] = lambda c: c) -> dict[str, Any]:
        """``{"in_sample": {...}, "held_out": {...}}`` with each figure, the fold scheme and the choices
        (every fold's with one repeat, each distinct choice and how often it was made with several)."""
        held: dict[str, Any] = {**self.held_out.to_json(), "scheme": self.scheme.to_json(),
                                "split": self.scheme.to_json()["split"]}
        if self.scheme.repeats == 1:
            held["folds"] = [
                {
                    "scored_on_fold": p.fold,
                    "chosen_on_folds": [k for k in range(self.scheme.folds) if k != p.fold],
                    "choice": choice_json(p.choice),
                    **p.report.to_json(),
                }
                for p in self.parts
            ]
        else:
            held["per_repeat"] = [e.rate for e in self.held_out.estimates]
            held["choices"] = [{"choice": choice_json(c), "folds": sum(1 for p in self.parts if p.choice == c)}
                               for c in self.choices]
        return {"in_sample": {**self.in_sample.to_json(), "choice": choice_json(self.choice)}, "held_out": held}


def training_sets(episodes: pd.DataFrame, scheme: FoldScheme):
    """``(repeat, fold, scored mask)`` of every part of ``scheme`` on ``episodes``; an EEBenchError
    if a task has fewer seeds than folds."""
    counts = episodes.groupby("task")["seed"].nunique()
    need = 2 if counts.min() < 2 else scheme.folds  # too few to split at all, or too few for K folds
    thin = sorted(f"{t} has {n}" for t, n in counts.items() if n < need)
    if thin:
        what = "--held-out needs at least 2 seeds per task" if need == 2 else \
            f"--held-out with {scheme.folds} folds needs at least {scheme.folds} seeds per task"
        fix = f"--folds {counts.min()}, or " if need > 2 else ""
        raise EEBenchError(f"{what}; {', '.join(thin[:3])}{' ...' if len(thin) > 3 else ''} "
                           f"({fix}evaluate more episodes: `eebench eval ... --episodes 10`)")
    for repeat in range(scheme.repeats):
        folds = scheme.assign(episodes, repeat)
        for k in range(scheme.folds):
            yield repeat, k, folds == k


def cross_fit(episodes: pd.DataFrame, select: Selector, score: Scorer, scheme: FoldScheme = PARITY) -> CrossFit:
    """In-sample and repeated K-fold held-out figures of ``select`` on ``episodes`` (see the module doc).

    ``episodes`` needs ``task`` and ``seed`` columns plus whatever ``select`` and ``score`` read.
    An EEBenchError if a task has fewer seeds than folds, or a fold's choice has no episodes in
    that fold to be reported on.
    """
    parts = []
    for repeat, k, scored in training_sets(episodes, scheme):
        chosen = select(episodes[~scored])
        report = Estimate(*score(episodes[scored], chosen))
        if report.n == 0:
            raise EEBenchError(
                f"the choice made without fold {k} ({chosen}) has no episodes in fold {k} to be judged on: "
                "evaluate more episodes of it, or give fewer --folds"
            )
        parts.append(Part(repeat, k, chosen, report, episodes.index[scored.to_numpy()]))
    choice = select(episodes)
    return CrossFit(Estimate(*score(episodes, choice)), choice, scheme, tuple(parts))
