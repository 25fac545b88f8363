"""Pareto plots: success rate against latency and/or FLOPs, one curve per axis (V, A, D).

Each curve varies one axis with the other two at full (see :mod:`eebench.summary` for the full
budget rule), joined to the full policy, which is drawn as the reference point; joint budgets
(two or more axes changed) are stars; the Pareto frontier (no other budget is both cheaper and
at least as successful) is the dashed step line, its points ringed. Error bars are 95% Wilson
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
from eebench.plots import DEFAULT_PLOT_DIR, policy_label, pyplot, save, slug

if TYPE_CHECKING:
    import pandas as pd

    from eebench.store import ResultsStore

METRICS = {"latency": ("latency_ms", "latency per action chunk (ms)"), "flops": ("gflops", "GFLOPs per action chunk")}
AXIS_STYLE = {
    "V": ("tab:blue", "o", "V (VLM exit)"),
    "A": ("tab:orange", "s", "A (expert exit)"),
    "D": ("tab:green", "^", "D (denoising steps)"),
}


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


def _panel(ax, table: pd.DataFrame, cost_col: str, xlabel: str) -> None:
    data = table[table[cost_col].notna()]
    full = data[data["axis"] == "full"]
    for axis, (color, marker, name) in AXIS_STYLE.items():
        pts = data[data["axis"].isin([axis, "full"])].sort_values(cost_col)
        if (pts["axis"] == axis).sum() == 0:
            continue
        ax.errorbar(
            pts[cost_col].to_numpy(), pts["rate"].to_numpy() * 100,
            yerr=_yerr(pts),
            color=color, marker=marker, ms=6, lw=1.5, capsize=3, label=name,
        )
        for _, r in pts[pts["axis"] == axis].iterrows():
            ax.annotate(r["label"], (r[cost_col], r["rate"] * 100), textcoords="offset points", xytext=(4, 4), fontsize=7, color=color)
    joint = data[data["axis"] == "joint"]
    if not joint.empty:
        ax.errorbar(
            joint[cost_col].to_numpy(), joint["rate"].to_numpy() * 100,
            yerr=_yerr(joint),
            fmt="*", color="tab:purple", ms=13, capsize=3, label="joint (V,A,D)",
        )
        for _, r in joint.iterrows():
            ax.annotate(r["label"], (r[cost_col], r["rate"] * 100), textcoords="offset points", xytext=(5, -10), fontsize=7, color="tab:purple")
    if not full.empty:
        ax.errorbar(
            full[cost_col].to_numpy(), full["rate"].to_numpy() * 100,
            yerr=_yerr(full),
            fmt="D", color="black", ms=9, capsize=3, label="full policy", zorder=5,
        )
        ax.axhline(float(full["rate"].iloc[0]) * 100, color="black", lw=0.8, ls=":", zorder=1)
    front = data.loc[pareto_front(data, cost_col)]
    if len(front):
        ax.step(front[cost_col], front["rate"] * 100, where="post", color="gray", ls="--", lw=1.2, label="Pareto frontier", zorder=2)
        ax.scatter(front[cost_col], front["rate"] * 100, s=160, facecolors="none", edgecolors="gray", lw=1.2, zorder=6)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)


def draw_pareto(table: pd.DataFrame, metrics: list[str], title: str):
    """A figure with one panel per metric ("latency", "flops") from a :func:`budget_table` frame."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(metrics), figsize=(6.2 * len(metrics), 4.6), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        col, xlabel = METRICS[metric]
        _panel(ax, table, col, xlabel)
    axes[0][-1].legend(fontsize=8, loc="lower right")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


def pareto_plot(
    store: ResultsStore,
    benchmark: str,
    metric: str = "both",
    policy: str | None = None,
    exits_id: str | None = None,
    render: str | None = None,
    full=None,
    device: str | None = None,
    flops: str = "profiler",
    out_dir: str | Path = DEFAULT_PLOT_DIR,
    formats: tuple[str, ...] = ("png", "pdf"),
    mode: str = "exits",
) -> list[Path]:
    """Draw and save the Pareto figure for one benchmark/policy from the store; returns the files."""
    from eebench.summary import budget_table, cost_table, load_scope

    if metric not in ("latency", "flops", "both"):
        raise EEBenchError(f"--metric must be latency, flops or both, not {metric!r}")
    scope = load_scope(store, benchmark, policy, exits_id, render, full, mode=mode)
    table = budget_table(scope, cost_table(store, scope.policy, scope.exits_id, device, flops, mode=mode))
    wanted = ["latency", "flops"] if metric == "both" else [metric]
    have = [m for m in wanted if table[METRICS[m][0]].notna().any()]
    missing = [m for m in wanted if m not in have]
    if not have or (metric != "both" and missing):
        what = " or ".join(missing)
        raise EEBenchError(
            f"no {what} for policy {scope.policy!r} on {benchmark}: run `eebench profile` for its budgets"
            + (" (latency can also come from episodes that record latency_ms)" if "latency" in missing else "")
        )
    title = f"{policy_label(scope.policy)} on {benchmark} ({mode}, exits {scope.exits_id}, full {scope.full_budget}, {scope.render} render)"
    fig = draw_pareto(table, have, title)
    stem = f"pareto_{slug(benchmark)}_{slug(policy_label(scope.policy))}_{'_'.join(have)}" + ("" if mode == "exits" else f"_{slug(mode)}")
    try:
        return save(fig, out_dir, stem, formats)
    finally:
        pyplot().close(fig)
