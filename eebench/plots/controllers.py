"""Controllers among the static budgets: success against GFLOPs and latency per action chunk.

Static budgets follow :mod:`eebench.plots.pareto`: coloured by the axis they change (V, A, D;
joint budgets purple), the full policy a black diamond with a dotted line at its success, the
static Pareto frontier dashed gray. Selections and controllers are labelled markers: filled when
judged on episodes they did not choose on (held-out, leave-one-task-out, training-free), hollow
when in-sample. Error bars are 95% Wilson intervals.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eebench.plots import DEFAULT_PLOT_DIR, policy_label, pyplot, save, slug

METRICS = {"flops": ("gflops_per_chunk", "GFLOPs per action chunk"),
           "latency": ("latency_ms_per_chunk", "latency per action chunk (ms)")}
MARKERS = {"best-static": "P", "oracle": "h", "router": "X", "controller": "*"}
COLORS = {"best-static": "tab:brown", "oracle": "tab:red", "router": "tab:cyan", "controller": "tab:pink"}


def _points(rows: list[dict], col: str) -> list[dict]:
    return [r for r in rows if r[col] is not None and r["rate"] is not None]


def _bars(r: dict) -> list[list[float]]:
    # max(0, .): the Wilson bound and k/n can differ in the last bit at 0 and 1
    return [[max(0.0, 100 * (r["rate"] - r["ci_low"]))], [max(0.0, 100 * (r["ci_high"] - r["rate"]))]]


def _panel(ax, doc: dict, col: str, xlabel: str) -> None:
    import pandas as pd

    from eebench.plots.pareto import AXIS_STYLE, pareto_front
    from eebench.summary import axis_of

    full = tuple(doc["full"])
    static = _points([r for r in doc["rows"] if r["kind"] == "static"], col)
    for r in static:
        axis = axis_of(tuple(r["budget"]), full)
        color = {"full": "black", "joint": "tab:purple"}.get(axis, AXIS_STYLE.get(axis, ("gray",))[0])
        marker = {"full": "D", "joint": "*"}.get(axis, AXIS_STYLE.get(axis, (None, "o"))[1])
        ax.errorbar([r[col]], [100 * r["rate"]], yerr=_bars(r), fmt=marker, color=color, ms=6, capsize=2, alpha=0.8)
        if axis == "full":
            ax.axhline(100 * r["rate"], color="black", lw=0.8, ls=":", zorder=1)
    if static:
        table = pd.DataFrame({"cost": [r[col] for r in static], "rate": [r["rate"] for r in static]})
        front = table.loc[pareto_front(table, "cost")]
        ax.step(front["cost"], front["rate"] * 100, where="post", color="gray", ls="--", lw=1.2, zorder=2)
    for r in _points([r for r in doc["rows"] if r["kind"] != "static"], col):
        filled = r["judged"] != "in-sample"
        color = COLORS[r["kind"]]
        ax.errorbar([r[col]], [100 * r["rate"]], yerr=_bars(r), fmt=MARKERS[r["kind"]], ms=11, capsize=3, color=color,
                    mfc=color if filled else "none", zorder=5)
        label = r["name"].split(":")[0] + {"in-sample": " (in-sample)", "held-out": " (held-out)"}.get(r["judged"], "")
        ax.annotate(label, (r[col], 100 * r["rate"]), textcoords="offset points", xytext=(6, 4), fontsize=8, color=color)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)


def draw_controllers(doc: dict[str, Any], metrics: list[str]):
    """One panel per metric from a :func:`eebench.controllers.compare.compare` document."""
    from matplotlib.lines import Line2D

    plt = pyplot()
    fig, axes = plt.subplots(1, len(metrics), figsize=(6.2 * len(metrics), 4.6), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        _panel(ax, doc, *METRICS[metric])
    handles = [Line2D([], [], color="black", marker="D", ls="", label="full budget"),
               Line2D([], [], color="gray", marker="o", ls="", label="static budgets"),
               Line2D([], [], color="gray", ls="--", label="static Pareto frontier")]
    handles += [Line2D([], [], color=COLORS[k], marker=m, ls="", ms=9, label=k) for k, m in MARKERS.items()]
    handles.append(Line2D([], [], color="gray", marker="o", mfc="none", ls="", label="hollow: in-sample"))
    axes[0][-1].legend(handles=handles, fontsize=7, loc="lower right")
    fig.suptitle(f"Controllers: {policy_label(doc['policy'])} on {doc['benchmark']} ({doc['render']})", fontsize=11)
    fig.tight_layout()
    return fig


def controllers_plot(doc: dict[str, Any], out_dir: str | Path = DEFAULT_PLOT_DIR,
                     formats: tuple[str, ...] = ("png", "pdf")) -> list[Path]:
    """Save the figure for a comparison document; panels only for costs that are known."""
    metrics = [m for m, (col, _) in METRICS.items() if any(r[col] is not None for r in doc["rows"])]
    if not metrics:
        return []
    fig = draw_controllers(doc, metrics)
    try:
        return save(fig, out_dir, f"controllers_{slug(doc['benchmark'])}_{slug(policy_label(doc['policy']))}", formats)
    finally:
        pyplot().close(fig)
