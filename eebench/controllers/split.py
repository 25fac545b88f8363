"""The calibration / scoring split of stored episodes: two folds by seed, per task.

Fitted controllers (``router``) fit on one fold and are scored on the other, both ways
(two-fold cross-fitting), so no episode they are scored on was read when fitting them. A fitted
controller also records the seeds it read, and ``eval`` never runs it on one of them.

    >>> import pandas as pd
    >>> folds(pd.DataFrame({"task": ["a"] * 4, "seed": [1000, 1001, 1002, 1003]})).tolist()
    [0, 1, 0, 1]
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

FOLDS = (0, 1)


def folds(episodes: pd.DataFrame) -> pd.Series:
    """The fold (0 or 1) of every episode row: its seed's parity (episode i of a task has seed start + i)."""
    return episodes["seed"].astype(int) % 2


def in_fold(episodes: pd.DataFrame, fold: int) -> pd.DataFrame:
    """The rows of ``episodes`` in ``fold``."""
    return episodes[folds(episodes) == fold]
