"""Pareto plots: success rate against latency and/or FLOPs, one curve per axis (V, A, D).

Each curve varies one axis with the other two at full (see :mod:`eebench.summary` for the full
budget rule), joined to the full policy, which is drawn as the reference point; joint budgets
(two or more axes changed) are stars; the Pareto frontier (no other budget is both cheaper and
at least as successful) is the dashed step line drawn above the curves, its points ringed. Error bars are 95% Wilson
intervals of the pooled success rate.

    >>> import pandas as pd
    >>> t = pd.DataFrame({"cost": [1.0, 2.0, 3.0, 2.5], "rate": [0.2, 0.6, 0.7, 0.5]})
    >>> pareto_front(t, "cost")
    [0, 1, 2]
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from eebench.errors import EEBenchError
from eebench.plots import DEFAULT_PLOT_DIR, slug
from eebench.plots.style import AXIS_STYLE

if TYPE_CHECKING:
    import pandas as pd

    from eebench.store import ResultsStore

METRICS = {"latency": ("latency_ms", "Latency per action chunk (ms)"), "flops": ("gflops", "GFLOPs per action chunk")}


def pareto_front(table: pd.DataFrame, cost_col: str) -> list:
    """Index labels of the non-dominated rows (lower cost, higher ``rate``), in increasing cost."""
    rows = table[table[cost_col].notna()].sort_values([cost_col, "rate"], ascending=[True, False])
    front, best = [], -1.0
    for idx, row in rows.iterrows():
        if row["rate"] > best:
            front.append(idx)
            best = row["rate"]
    return front


def _yerr(pts: pd.DataFrame):
    """Asymmetric Wilson error bars in percent, as a (2, n) array."""
    import numpy as np

    return np.vstack([(pts["rate"] - pts["ci_low"]).to_numpy(), (pts["ci_high"] - pts["rate"]).to_numpy()]) * 100


# layers, bottom to top: curves < joint stars < frontier < full marker < labels
Z_CURVE, Z_JOINT, Z_FRONTIER, Z_FULL = 2, 3, 4, 5


def _panel(ax, table: pd.DataFrame, cost_col: str, xlabel: str) -> list[tuple[float, float, str, str]]:
    """Draw one panel; returns the (x, y, text, colour) point labels to place once the layout is fixed."""
    from eebench.plots.style import FRONTIER_COLOR, FULL_COLOR, fit_percent_range

    data = table[table[cost_col].notna()]
    full = data[data["axis"] == "full"]
    labels = []
    for axis, (color, marker, name) in AXIS_STYLE.items():
        pts = data[data["axis"].isin([axis, "full"])].sort_values(cost_col)
        if (pts["axis"] == axis).sum() == 0:
            continue
        ax.errorbar(
            pts[cost_col].to_numpy(), pts["rate"].to_numpy() * 100, yerr=_yerr(pts),
            color=color, marker=marker, ms=6, lw=1.5, capsize=3, label=name, zorder=Z_CURVE,
        )
        labels += [(r[cost_col], r["rate"] * 100, r["label"], color) for _, r in pts[pts["axis"] == axis].iterrows()]
    joint = data[data["axis"] == "joint"]
    if not joint.empty:
        ax.errorbar(
            joint[cost_col].to_numpy(), joint["rate"].to_numpy() * 100, yerr=_yerr(joint),
            fmt="*", color="tab:purple", ms=13, capsize=3, label="joint (V,A,D)", zorder=Z_JOINT,
        )
        labels += [(r[cost_col], r["rate"] * 100, r["label"], "tab:purple") for _, r in joint.iterrows()]
    front = data.loc[pareto_front(data, cost_col)]
    if len(front):
        ax.step(front[cost_col], front["rate"] * 100, where="post", color=FRONTIER_COLOR, ls="--", lw=2.0,
                alpha=0.9, label="Pareto frontier", zorder=Z_FRONTIER)
        ax.scatter(front[cost_col], front["rate"] * 100, s=170, facecolors="none", edgecolors=FRONTIER_COLOR,
                   lw=1.6, zorder=Z_FRONTIER)
    if not full.empty:
        ax.errorbar(
            full[cost_col].to_numpy(), full["rate"].to_numpy() * 100, yerr=_yerr(full),
            fmt="D", color=FULL_COLOR, ms=9, capsize=3, label="full policy", zorder=Z_FULL,
        )
        ax.axhline(float(full["rate"].iloc[0]) * 100, color=FULL_COLOR, lw=0.8, ls=":", zorder=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(*fit_percent_range(data["ci_low"], data["ci_high"]))
    xs = data[cost_col].to_numpy(dtype=float)
    span = (xs.max() - xs.min()) or max(xs.max(), 1.0)
    ax.set_xlim(xs.min() - 0.08 * span, xs.max() + 0.12 * span)  # room for the outermost labels
    ax.grid(alpha=0.3)
    return labels


def draw_pareto(table: pd.DataFrame, metrics: list[str], title: str, xlabels: dict[str, str] | None = None):
    """A figure with one panel per metric ("latency", "flops") from a :func:`budget_table` frame.

    ``xlabels`` overrides a metric's axis title (the latency axis names its device). The legend
    sits below the panels, off the data; point labels are placed so that none overlap.
    """
    from eebench.plots.style import figure, place_labels

    xlabels = xlabels or {}
    width = 5.6 * len(metrics)
    with figure(nrows=1, ncols=len(metrics), figsize=(width, 4.6), squeeze=False) as (fig, axes):
        # the layout is fixed before labels are placed: their boxes are measured in this layout
        fig.subplots_adjust(left=0.7 / width, right=1 - 0.2 / width, bottom=0.2, top=0.9, wspace=0.22)
        for ax, metric in zip(axes[0], metrics):
            col, default_label = METRICS[metric]
            labels = _panel(ax, table, col, xlabels.get(metric, default_label))
            place_labels(ax, labels)
        handles, names = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, names, loc="lower center", ncol=min(len(names), 6), frameon=False,
                   bbox_to_anchor=(0.5, 0.0))
        fig.suptitle(title)
    return fig


def pareto_title(policy: str, benchmark: str, exits_id: str, full, mode: str = "exits") -> str:
    """The Pareto figure's short title (the run mode named unless it is the default, exits).

    >>> pareto_title("smolvla-tiny", "metaworld", "exits:ab12cd", (16, 16, 10))
    'smolvla-tiny on metaworld, exits ab12cd, full (16,16,10)'
    >>> pareto_title("smolvla-tiny", "metaworld", "none", (16, 16, 10))
    'smolvla-tiny on metaworld, full (16,16,10)'
    >>> pareto_title("smolvla-tiny", "metaworld", "none", (16, 16, 10), "truncate")
    'smolvla-tiny on metaworld (truncate), full (16,16,10)'
    """
    from eebench.plots.style import short_exits_name, short_policy_name

    exits = f", exits {short_exits_name(exits_id)}" if exits_id != "none" else ""
    V, A, D = full
    tag = "" if mode == "exits" else f" ({mode})"
    return f"{short_policy_name(policy)} on {benchmark}{tag}{exits}, full ({V},{A},{D})"


def pareto_figure(store: ResultsStore, benchmark: str, metric: str = "both", options=None):
    """``(figure, budget table, metrics drawn, scope)`` for one benchmark and the store scope ``options``
    (an :class:`eebench.analysis.scope.ScopeOptions`)."""
    from eebench.analysis.scope import ScopeOptions
    from eebench.summary import budget_table, cost_table

    if metric not in ("latency", "flops", "both"):
        raise EEBenchError(f"--metric must be latency, flops or both, not {metric!r}")
    options = options or ScopeOptions()
    mode = options.mode
    scope = options.load(store, benchmark)
    costs = cost_table(store, scope, options.device, options.flops)
    table = budget_table(scope, costs)
    wanted = ["latency", "flops"] if metric == "both" else [metric]
    have = [m for m in wanted if table[METRICS[m][0]].notna().any()]
    missing = [m for m in wanted if m not in have]
    if not have or (metric != "both" and missing):
        what = " or ".join(missing)
        raise EEBenchError(
            f"no {what} for policy {scope.policy!r} on {benchmark}: run `eebench profile` for its budgets"
            + (" (latency can also come from episodes that record latency_ms)" if "latency" in missing else "")
        )
    xlabels = {"latency": _latency_label(table, costs, scope, store)}
    fig = draw_pareto(table, have, pareto_title(scope.policy, benchmark, scope.exits_id, scope.full, mode), xlabels)
    return fig, table, have, scope


def pareto_plot(
    store: ResultsStore,
    benchmark: str,
    metric: str = "both",
    options=None,
    out_dir: str | Path = DEFAULT_PLOT_DIR,
    formats: tuple[str, ...] = ("png", "pdf"),
) -> list[Path]:
    """Draw and save the Pareto figure for one benchmark and store scope ``options``; returns the files."""
    from eebench.plots.style import close, save, short_policy_name

    fig, _table, have, scope = pareto_figure(store, benchmark, metric, options)
    mode = scope.mode
    stem = f"pareto_{slug(benchmark)}_{slug(short_policy_name(scope.policy))}_{'_'.join(have)}" + (
        "" if mode == "exits" else f"_{slug(mode)}")
    try:
        return save(fig, out_dir, stem, formats)
    finally:
        close(fig)


def _latency_label(table: pd.DataFrame, costs: pd.DataFrame, scope, store: ResultsStore) -> str:
    """The latency axis title, naming the device of the profiles (or of the eval runs) it comes from."""
    from eebench.plots.style import latency_axis_label

    devices = set(costs["device"].dropna()) if "profile" in set(table["latency_source"]) else set()
    if "episodes" in set(table["latency_source"]):
        runs = store.runs("eval")
        devices |= set(runs[runs["id"].isin(set(scope.episodes["run_id"]))]["device"].dropna())
    return latency_axis_label(devices)
