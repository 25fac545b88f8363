"""Figures drawn from the results store (matplotlib, Agg backend: no display needed).

The shared look (fonts, colours, titles, saving) lives in :mod:`eebench.plots.style`.
"""

from __future__ import annotations

from pathlib import Path

from eebench.plots.style import pyplot, save, short_policy_name

DEFAULT_PLOT_DIR = Path("results") / "plots"

__all__ = ["DEFAULT_PLOT_DIR", "pyplot", "save", "short_policy_name", "slug"]


def slug(text: str) -> str:
    """A file-name-safe version of a policy id or benchmark name.

    >>> slug("train step 3000")
    'train_step_3000'
    """
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text).strip("_") or "x"
