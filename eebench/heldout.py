"""Selection judged on episodes it did not choose on: a two-fold split by seed and cross-fitting.

Choosing the best of many noisy success rates and reporting that same rate flatters the choice
(the winner's curse). :func:`cross_fit` reports both numbers:

* **in-sample** (the paper's convention): select on all episodes, report on the same episodes;
* **held-out**: split each task's episodes into two halves by seed, select on one half and
  report on the other, then swap the halves (two-fold cross-fitting). Every episode is reported
  on exactly once, by a choice made without it, and the two reports are pooled.

The split: within each task the distinct seeds are sorted and alternate between fold 0 and fold
1 (even rank -> 0, odd rank -> 1). Every budget of a task ran the same seeds (``eval --seed S
--episodes N`` runs seeds S..S+N-1), so an episode and its counterparts at the other budgets
land in the same fold, and alternating (rather than first/second half) keeps the folds balanced
when some budgets ran fewer episodes than others.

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
    >>> fit.fold_choices            # chosen on seeds {0, 2}, then on seeds {1, 3}
    ['b', 'a']
    >>> fit.held_out.successes, fit.held_out.n   # b on seeds {1, 3}: 0/2; a on seeds {0, 2}: 1/2
    (1, 4)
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
FOLDS = (0, 1)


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
        from eebench.summary import wilson_interval

        return wilson_interval(self.successes, self.n)

    def to_json(self) -> dict[str, Any]:
        low, high = self.interval
        return {"success": self.rate, "ci_low": low, "ci_high": high, "successes": self.successes, "n": self.n}

    def text(self) -> str:
        """``61.7% [49.0, 73.0] (37/60)``."""
        low, high = self.interval
        return f"{self.rate * 100:.1f}% [{low * 100:.1f}, {high * 100:.1f}] ({self.successes}/{self.n})"


@dataclass(frozen=True)
class CrossFit:
    """In-sample and held-out figures of one selection rule."""

    in_sample: Estimate  # chosen on all episodes, reported on the same
    held_out: Estimate  # the two folds' reports pooled
    choice: Any  # the in-sample choice
    fold_choices: list  # the choice made on fold 0, then on fold 1
    fold_reports: list[Estimate]  # fold k's choice reported on the other fold

    def to_json(self, choice_json: Callable[[Any], Any] = lambda c: c) -> dict[str, Any]:
        """``{"in_sample": {...}, "held_out": {...}}`` with each figure and its choice(s)."""
        return {
            "in_sample": {**self.in_sample.to_json(), "choice": choice_json(self.choice)},
            "held_out": {
                **self.held_out.to_json(),
                "split": "per task, seeds sorted and alternating between two folds; chosen on one, reported on the other, both ways",
                "folds": [
                    {"chosen_on_fold": k, "reported_on_fold": 1 - k, "choice": choice_json(c), **r.to_json()}
                    for k, (c, r) in enumerate(zip(self.fold_choices, self.fold_reports))
                ],
            },
        }


def seed_folds(episodes: pd.DataFrame) -> pd.Series:
    """Fold (0 or 1) of every episode row: within each task, seeds sorted and alternated.

    >>> import pandas as pd
    >>> seed_folds(pd.DataFrame({"task": ["a", "a", "a", "b", "b"], "seed": [7, 3, 5, 3, 3]})).tolist()
    [0, 0, 1, 0, 0]
    """
    import pandas as pd

    folds = pd.Series(0, index=episodes.index, dtype=int)
    for _task, rows in episodes.groupby("task", sort=False):
        rank = {s: i for i, s in enumerate(sorted(rows["seed"].unique()))}
        folds.loc[rows.index] = [rank[s] % 2 for s in rows["seed"]]
    return folds


def cross_fit(episodes: pd.DataFrame, select: Selector, score: Scorer) -> CrossFit:
    """In-sample and two-fold held-out figures of ``select`` on ``episodes`` (see the module doc).

    ``episodes`` needs ``task`` and ``seed`` columns plus whatever ``select`` and ``score`` read.
    An EEBenchError if a task has fewer than two seeds (it cannot be split) or a fold's choice
    has no episodes to be reported on in the other fold.
    """
    thin = sorted(t for t, n in episodes.groupby("task")["seed"].nunique().items() if n < 2)
    if thin:
        raise EEBenchError(
            f"--held-out needs at least 2 seeds per task; {', '.join(map(str, thin))} has 1 "
            "(evaluate more episodes: `eebench eval ... --episodes 10`)"
        )
    choice = select(episodes)
    in_sample = Estimate(*score(episodes, choice))
    folds = seed_folds(episodes)
    fold_choices, reports = [], []
    for k in FOLDS:
        chosen = select(episodes[folds == k])
        report = Estimate(*score(episodes[folds != k], chosen))
        if report.n == 0:
            raise EEBenchError(f"the choice made on fold {k} ({chosen}) has no episodes in fold {1 - k} to be judged on")
        fold_choices.append(chosen)
        reports.append(report)
    held_out = Estimate(sum(r.successes for r in reports), sum(r.n for r in reports))
    return CrossFit(in_sample, held_out, choice, fold_choices, reports)
