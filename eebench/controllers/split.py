"""The calibration fold of a fitted controller: :func:`eebench.heldout.seed_folds`'s split.

Within each task the distinct seeds are sorted and alternate between fold 0 and fold 1. A router
fitted on fold ``f`` reads those episodes only and records their seeds; ``eval`` never runs it
on one of them, and ``eebench controllers`` scores it on the other fold (both ways).

    >>> import pandas as pd
    >>> in_fold(pd.DataFrame({"task": ["a"] * 4, "seed": [1000, 1001, 1002, 1003]}), 1)["seed"].tolist()
    [1001, 1003]
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd


def in_fold(episodes: pd.DataFrame, fold: int) -> pd.DataFrame:
    """The rows of ``episodes`` in ``fold`` (0 or 1)."""
    from eebench.heldout import seed_folds

    return episodes[seed_folds(episodes) == fold]
