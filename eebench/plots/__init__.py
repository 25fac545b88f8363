"""Figures drawn from the results store (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

DEFAULT_PLOT_DIR = Path("results") / "plots"


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (plots are files, never windows)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save(fig, out_dir: str | Path, stem: str, formats: tuple[str, ...] = ("png", "pdf")) -> list[Path]:
    """Save ``fig`` as ``out_dir/stem.<fmt>`` for each format; returns the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = out_dir / f"{stem}.{fmt}"
        fig.savefig(path, dpi=150, bbox_inches="tight")
        paths.append(path)
    return paths


def policy_label(policy: str) -> str:
    """How a policy is named on a figure: a checkpoint directory relative to the working directory.

    >>> policy_label("smolvla-tiny")
    'smolvla-tiny'
    """
    from pathlib import Path

    path = Path(policy)
    if path.is_absolute():
        try:
            return str(path.relative_to(Path.cwd()))
        except ValueError:
            return policy
    return policy


def slug(text: str) -> str:
    """A file-name-safe version of a policy id or benchmark name."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text).strip("_") or "x"
