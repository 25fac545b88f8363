"""The one look every eebench figure shares: fonts, colours, titles, axis names, label placement.

Every figure module draws inside :func:`figure` (which applies :data:`RC`) and saves with
:func:`save`, so a paper-size change is made here once. Text is never below
:data:`MIN_FONT_PT` at 100% size.

    >>> short_policy_name("smolvla-tiny")
    'smolvla-tiny'
    >>> short_policy_name("/x/results/testbed/full/train/checkpoints/003000/pretrained_model")
    'train step 3000'
    >>> short_policy_name("/data/ckpt/my_policy")
    'my_policy'
    >>> latency_axis_label(["cpu"])
    'CPU latency per action chunk (ms)'
    >>> latency_axis_label(["cuda:0"])
    'GPU (cuda:0) latency per action chunk (ms)'
    >>> fit_percent_range([0.42, 0.55], [0.61, 0.7])
    (37.0, 75.0)
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

MIN_FONT_PT = 9.0  # smallest text on any figure, at 100% size
RC = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 11,
    "savefig.dpi": 150,
    "axes.spines.top": False,
    "axes.spines.right": False,
}
# one colour/marker per axis of the budget, the same on every figure
AXIS_STYLE = {
    "V": ("tab:blue", "o", "V (VLM exit)"),
    "A": ("tab:orange", "s", "A (expert exit)"),
    "D": ("tab:green", "^", "D (denoising steps)"),
}
MODE_STYLE = {  # run mode -> (colour, marker, legend name)
    "exits": ("tab:blue", "o", "early exits"),
    "truncate": ("tab:red", "s", "layer truncation"),
    "no-kv-synthesis": ("tab:gray", "v", "exits without KV synthesis"),
}
FULL_COLOR = "black"
FRONTIER_COLOR = "tab:purple"


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (plots are files, never windows)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def figure(**subplots_kw) -> Iterator[tuple]:
    """``(fig, axes)`` from ``plt.subplots(**subplots_kw)`` drawn under :data:`RC`.

    The figure stays open after the block (callers save it and then :func:`close` it).
    """
    plt = pyplot()
    with plt.rc_context(RC):
        fig, axes = plt.subplots(**subplots_kw)
        yield fig, axes


def close(fig) -> None:
    pyplot().close(fig)


def save(fig, out_dir: str | Path, stem: str, formats: tuple[str, ...] = ("png", "pdf")) -> list[Path]:
    """Save ``fig`` as ``out_dir/stem.<fmt>`` for each format (cropped to its content); the paths."""
    from eebench.errors import EEBenchError

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise EEBenchError(f"cannot write figures to {out_dir}: {err.strerror} (choose another --out)") from None
    paths = []
    for fmt in formats:
        path = out_dir / f"{stem}.{fmt}"
        fig.savefig(path, dpi=RC["savefig.dpi"], bbox_inches="tight", pad_inches=0.05)
        paths.append(path)
    return paths


def short_policy_name(policy: str) -> str:
    """A policy as a title names it: a preset or hub id as is, a checkpoint directory by its name.

    lerobot checkpoints end in ``<run>/checkpoints/<step>/pretrained_model``; those read
    ``<run> step <step>``.
    """
    path = Path(policy)
    looks_like_path = path.is_absolute() or policy.startswith(".") or path.exists() or len(path.parts) > 2
    if not looks_like_path:
        return policy
    parts = path.parts
    if parts and parts[-1] == "pretrained_model" and len(parts) >= 4 and parts[-3] == "checkpoints":
        step = parts[-2]
        return f"{parts[-4]} step {int(step) if step.isdigit() else step}"
    return path.name or policy


def short_exits_name(exits_id: str) -> str:
    """An exits id without its ``exits:`` prefix (``none`` for the plain policy)."""
    return exits_id.split(":", 1)[1] if exits_id.startswith("exits:") else exits_id


def device_name(device: str) -> str:
    """``cpu`` -> ``CPU``, ``cuda:0`` -> ``GPU (cuda:0)``."""
    if device == "cpu":
        return "CPU"
    if device.startswith("cuda"):
        return f"GPU ({device})"
    return device


def latency_axis_label(devices: Iterable[str]) -> str:
    """The latency axis title naming the device(s) the latency was measured on."""
    names = sorted({device_name(str(d)) for d in devices if d is not None and str(d) != "nan"})
    prefix = " / ".join(names) + " latency" if names else "Latency"
    return f"{prefix} per action chunk (ms)"


def fit_percent_range(lows: Iterable[float], highs: Iterable[float], margin: float = 5.0) -> tuple[float, float]:
    """A y range in percent that holds every interval (fractions in [0, 1]) with a margin, within 0-100."""
    import math

    lo = [x for x in lows if not math.isnan(x)]
    hi = [x for x in highs if not math.isnan(x)]
    if not lo or not hi:
        return (0.0, 100.0)
    bottom = float(max(0, math.floor(min(lo) * 100 - margin)))
    top = float(min(100, math.ceil(max(hi) * 100 + margin)))
    if top - bottom < 10:  # a flat curve still gets a readable axis
        bottom, top = max(0.0, bottom - 5), min(100.0, top + 5)
    return (bottom, top)


# candidate offsets (points) around a marker, tried in order until a label collides with nothing
_OFFSETS = [(6, 6), (6, -12), (-6, 6), (-6, -12), (0, 12), (0, -16), (12, 0), (-12, 0), (14, 14), (-14, 14),
            (14, -20), (-14, -20), (0, 24), (0, -28), (24, 0), (-24, 0)]


def place_labels(ax, points: list[tuple[float, float, str, str]], fontsize: float = MIN_FONT_PT) -> list:
    """Annotate ``(x, y, text, colour)`` points so that no two labels' boxes overlap.

    Each label tries offsets around its point and keeps the first whose box overlaps neither an
    earlier label nor leaves the axes; if none fits, the candidate with the least overlap wins.
    Returns the annotation artists.
    """
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    placed, boxes = [], []
    ax_box = ax.get_window_extent(renderer)
    for x, y, text, color in points:
        best, best_cost = None, None
        for dx, dy in _OFFSETS:
            ha = "left" if dx > 0 else ("right" if dx < 0 else "center")
            ann = ax.annotate(text, (x, y), textcoords="offset points", xytext=(dx, dy), fontsize=fontsize,
                              color=color, ha=ha, va="bottom" if dy >= 0 else "top", zorder=7)
            box = ann.get_window_extent(renderer)
            overlap = sum(_overlap_area(box, b) for b in boxes)
            outside = box.width * box.height - _overlap_area(box, ax_box)
            cost = overlap + outside
            if best_cost is None or cost < best_cost:
                if best is not None:
                    best.remove()
                best, best_cost, best_box = ann, cost, box
            else:
                ann.remove()
            if cost == 0:
                break
        placed.append(best)
        boxes.append(best_box)
    return placed


def _overlap_area(a, b) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return w * h if w > 0 and h > 0 else 0.0


def text_artists(fig) -> list:
    """Every visible text artist of a figure (titles, labels, ticks, annotations, legend): for tests."""
    from matplotlib.text import Text

    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
