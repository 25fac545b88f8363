"""The calibration / scoring split of stored episodes: two folds by seed parity, per task.

Fitted controllers (``router``) fit on one fold and are scored on the other, both ways
(two-fold cross-fitting), so no episode they are scored on was read when fitting them.

    >>> fold_of(1000), fold_of(1001)
    (0, 1)
    >>> other(0)
    1
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

FOLDS = (0, 1)


def fold_of(seed: int) -> int:
    """The fold of an episode: its seed's parity (episode i of a task has seed start + i)."""
    return int(seed) % 2


def other(fold: int) -> int:
    return 1 - fold


def in_fold(episodes: pd.DataFrame, fold: int) -> pd.DataFrame:
    """The rows of ``episodes`` whose seed is in ``fold``."""
    return episodes[episodes["seed"].astype(int) % 2 == fold]
