"""Controllers among the static budgets: success against GFLOPs and latency per action chunk.

Follows :mod:`eebench.plots.pareto` and :mod:`eebench.plots.style`: static budgets coloured by
the axis they change (V, A, D; joint budgets purple stars), the full policy a black diamond with
a dotted line at its success, the static budgets' Pareto frontier a dashed step line. Selections
and controllers are larger markers, each with its own entry in the legend below the panels
(inline labels collide where the cheap budgets cluster): filled when judged on episodes they did
not choose on (held-out, leave-one-task-out, training-free), hollow when in-sample. Costs are on
log axes (a controller can cost several full budgets). Error bars are 95% Wilson intervals; the
latency axis names the device of the profile records.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from eebench.controllers.base import row_label
from eebench.plots import DEFAULT_PLOT_DIR, slug

METRICS = {"flops": ("gflops_per_chunk", "GFLOPs per action chunk"),
           "latency": ("latency_ms_per_chunk", "Latency per action chunk (ms)")}
MARKERS = {"best-static": "P", "oracle": "h", "router": "X", "controller": "*"}
COLORS = {"best-static": "tab:brown", "oracle": "tab:red", "router": "tab:cyan", "controller": "tab:pink"}
# controllers from `eval --controller` each get their own colour, in this order: none of them the
# static axes' (blue, orange, green, purple) or the selections' (brown, red, cyan)
CONTROLLER_COLORS = ("tab:pink", "tab:olive", "tab:gray", "gold", "darkviolet", "navy", "crimson", "darkgoldenrod",
                     "magenta", "slategray", "lime", "black")
SHORT_JUDGED = {"in-sample": " (in-sample)", "held-out": " (held-out)", "leave-one-task-out": "",
                "leave-one-instruction-out": ""}


def _points(rows: list[dict], col: str) -> list[dict]:
    return [r for r in rows if r[col] is not None and r["rate"] is not None]


def _bars(r: dict) -> list[list[float]]:
    # max(0, .): the Wilson bound and k/n can differ in the last bit at 0 and 1
    return [[max(0.0, 100 * (r["rate"] - r["ci_low"]))], [max(0.0, 100 * (r["ci_high"] - r["rate"]))]]


def _style(doc: dict) -> dict[str, tuple[str, str, str]]:
    """Row name -> (marker, colour, legend label) for every selection and controller row."""
    styles, controllers = {}, 0
    for r in doc["rows"]:
        if r["kind"] == "static":
            continue
        if r["kind"] == "controller":
            color = CONTROLLER_COLORS[controllers % len(CONTROLLER_COLORS)]
            controllers += 1
        elif r["judged"] in (
            "leave-one-task-out",
            "leave-one-instruction-out",
        ):  # beside the same selection held out: a darker shade
            color = "darkcyan" if r["kind"] == "router" else COLORS[r["kind"]]
        else:
            color = COLORS[r["kind"]]
        label = row_label(r) + SHORT_JUDGED.get(r["judged"], "")
        styles[r["name"], r["judged"]] = (MARKERS[r["kind"]], color, label)
    return styles


def _panel(ax, doc: dict, col: str, xlabel: str, styles: dict) -> None:
    import pandas as pd

    from eebench.plots.pareto import pareto_front
    from eebench.plots.style import AXIS_STYLE, FRONTIER_COLOR, FULL_COLOR, fit_percent_range
    from eebench.summary import axis_of

    full = tuple(doc["full"])
    static = _points([r for r in doc["rows"] if r["kind"] == "static"], col)
    for r in static:
        axis = axis_of(tuple(r["budget"]), full)
        color, marker = {"full": (FULL_COLOR, "D"), "joint": ("tab:purple", "*")}.get(
            axis, AXIS_STYLE.get(axis, ("gray", "o"))[:2]
        )
        ax.errorbar([r[col]], [100 * r["rate"]], yerr=_bars(r), fmt=marker, color=color, ms=6, capsize=2, zorder=2)
        if axis == "full":
            ax.axhline(100 * r["rate"], color=FULL_COLOR, lw=0.8, ls=":", zorder=1)
    if static:
        table = pd.DataFrame({"cost": [r[col] for r in static], "rate": [r["rate"] for r in static]})
        front = table.loc[pareto_front(table, "cost")]
        ax.step(
            front["cost"], front["rate"] * 100, where="post", color=FRONTIER_COLOR, ls="--", lw=2.0, alpha=0.9, zorder=4
        )
    chosen = _points([r for r in doc["rows"] if r["kind"] != "static"], col)
    for r in chosen:
        marker, color, _ = styles[r["name"], r["judged"]]
        ax.errorbar([r[col]], [100 * r["rate"]], yerr=_bars(r), fmt=marker, ms=10, capsize=3, color=color,
                    mfc=color if r["judged"] != "in-sample" else "none", zorder=5)
    shown = static + chosen
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(*fit_percent_range([r["ci_low"] for r in shown], [r["ci_high"] for r in shown]))
    xs = [r[col] for r in shown if r[col] > 0]
    if xs:
        from matplotlib.ticker import FuncFormatter

        ax.set_xscale("log")
        ax.set_xlim(min(xs) / 1.25, max(xs) * 1.25)
        plain = FuncFormatter(lambda x, _: f"{x:g}")  # 0.2, 0.3, 100: not 2x10^-1
        ax.xaxis.set_major_formatter(plain)
        ax.xaxis.set_minor_formatter(plain)
    ax.grid(alpha=0.3, which="both")


def draw_controllers(doc: dict[str, Any], metrics: list[str]):
    """One panel per metric from a :func:`eebench.controllers.compare.compare` document."""
    from matplotlib.lines import Line2D

    from eebench.plots.style import (
        AXIS_STYLE,
        FRONTIER_COLOR,
        FULL_COLOR,
        figure,
        latency_axis_label,
        short_policy_name,
    )

    xlabels = {"latency": latency_axis_label(doc.get("latency_devices") or [])}
    styles = _style(doc)
    handles = [Line2D([], [], color=FULL_COLOR, marker="D", ls="", label="full budget")]
    handles += [
        Line2D([], [], color=color, marker=marker, ls="", label=name) for color, marker, name in AXIS_STYLE.values()
    ]
    handles += [Line2D([], [], color="tab:purple", marker="*", ls="", label="joint budget"),
                Line2D([], [], color=FRONTIER_COLOR, ls="--", label="static Pareto frontier")]
    handles += [Line2D([], [], color=color, marker=marker, ls="", ms=9, label=label,
                       mfc=color if judged != "in-sample" else "none")
                for (_, judged), (marker, color, label) in styles.items()]
    ncol = 3
    rows = -(-len(handles) // ncol)
    width, legend_h = 5.6 * len(metrics), 0.25 * rows + 0.2
    height = 4.2 + legend_h
    with figure(nrows=1, ncols=len(metrics), figsize=(width, height), squeeze=False) as (fig, axes):
        fig.subplots_adjust(left=0.7 / width, right=1 - 0.2 / width, bottom=(legend_h + 0.45) / height,
                            top=1 - 0.45 / height, wspace=0.22)
        for ax, metric in zip(axes[0], metrics):
            col, default = METRICS[metric]
            _panel(ax, doc, col, xlabels.get(metric, default), styles)
        fig.legend(handles=handles, loc="lower center", ncol=ncol, frameon=False, bbox_to_anchor=(0.5, 0.0))
        tag = "" if doc.get("mode", "exits") == "exits" else f" ({doc['mode']})"
        fig.suptitle(f"Controllers: {short_policy_name(doc['policy'])} on {doc['benchmark']}{tag}")
    return fig


def controllers_plot(doc: dict[str, Any], out_dir: str | Path = DEFAULT_PLOT_DIR,
                     formats: tuple[str, ...] = ("png", "pdf")) -> list[Path]:
    """Save the figure for a comparison document; panels only for costs that are known."""
    from eebench.plots.style import close, save, short_policy_name

    metrics = [m for m, (col, _) in METRICS.items() if any(r[col] is not None for r in doc["rows"])]
    if not metrics:
        return []
    fig = draw_controllers(doc, metrics)
    try:
        return save(
            fig, out_dir, f"controllers_{slug(doc['benchmark'])}_{slug(short_policy_name(doc['policy']))}", formats
        )
    finally:
        close(fig)
