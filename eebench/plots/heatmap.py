"""Per-task heatmap: budgets (rows, full first) by tasks (columns, grouped by difficulty or suite).

Cells show the success rate in percent; the best budget of each task (same choice and tie-break
as ``eebench best``) is boxed. Figure width grows with the number of tasks and labels are
rotated, so all 50 Meta-World tasks stay readable; groups are separated by vertical rules and
named above the columns.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from eebench.plots import DEFAULT_PLOT_DIR, policy_label, pyplot, save, slug

if TYPE_CHECKING:
    import pandas as pd

    from eebench.store import ResultsStore


def heatmap_matrix(scope, costs: pd.DataFrame):
    """(rows, columns, groups, rates, best) for a scope: the data the figure draws.

    ``rates`` is a budgets x tasks float array (NaN where not evaluated); ``best[task]`` the
    chosen budget; ``groups`` the (group, first column, last column) spans.
    """
    import numpy as np

    from eebench.select import choose_best
    from eebench.summary import group_order, order_budgets, rate_table

    ep = scope.episodes
    table = rate_table(ep, ["task", "V", "A", "D"])
    task_group = ep.groupby("task")["group"].first().to_dict()
    groups = group_order(scope.benchmark, sorted(set(task_group.values())))
    columns = [t for g in groups for t in sorted(t for t, tg in task_group.items() if tg == g)]
    rows = order_budgets(list(zip(table["V"], table["A"], table["D"])), scope.full)
    rates = np.full((len(rows), len(columns)), np.nan)
    row_of = {b: i for i, b in enumerate(rows)}
    col_of = {t: j for j, t in enumerate(columns)}
    for r in table.itertuples(index=False):
        rates[row_of[(r.V, r.A, r.D)], col_of[r.task]] = r.rate
    best = choose_best(table, costs, scope.full).budgets
    spans, start = [], 0
    for g in groups:
        n = sum(1 for t in columns if task_group[t] == g)
        spans.append((g, start, start + n - 1))
        start += n
    return rows, columns, spans, rates, best


def _row_label(budget, full) -> str:
    from eebench.summary import budget_label

    label = budget_label(budget, full)
    V, A, D = budget
    return label if label.startswith("(") else f"{label}  ({V},{A},{D})"


def draw_heatmap(rows, columns, spans, rates, best, full, title: str):
    """The heatmap figure from :func:`heatmap_matrix` output."""
    import numpy as np
    from matplotlib.patches import Rectangle

    plt = pyplot()
    n_rows, n_cols = rates.shape
    fig_w = max(6.0, 0.34 * n_cols + 3.0)
    fig_h = max(3.0, 0.36 * n_rows + 2.8)
    fig, ax = plt.subplots(figsize=(fig_w, fig_h))
    cmap = plt.get_cmap("RdYlGn")
    cmap = cmap.with_extremes(bad="#dddddd")
    ax.imshow(np.ma.masked_invalid(rates * 100), cmap=cmap, vmin=0, vmax=100, aspect="auto")
    for i in range(n_rows):
        for j in range(n_cols):
            if not np.isnan(rates[i, j]):
                value = rates[i, j] * 100
                ax.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=6,
                        color="white" if value < 20 or value > 85 else "black")
    row_index = {b: i for i, b in enumerate(rows)}
    for j, task in enumerate(columns):
        if task in best:
            ax.add_patch(Rectangle((j - 0.5, row_index[best[task]] - 0.5), 1, 1, fill=False, ec="black", lw=2.0))
    for name, first, last in spans:
        if first > 0:
            ax.axvline(first - 0.5, color="black", lw=1.5)
        ax.text((first + last) / 2, -0.8, name, ha="center", va="bottom", fontsize=9, fontweight="bold", clip_on=False)
    ax.set_xticks(range(n_cols), columns, rotation=60, ha="right", rotation_mode="anchor", fontsize=7)
    ax.set_yticks(range(n_rows), [_row_label(b, full) for b in rows], fontsize=7)
    ax.set_title(title, fontsize=10, pad=30)
    # no tight_layout: save() crops with bbox_inches="tight", and each layout pass re-measures
    # every one of the (budgets x tasks) cell labels
    return fig


def heatmap_plot(
    store: ResultsStore,
    benchmark: str,
    policy: str | None = None,
    exits_id: str | None = None,
    render: str | None = None,
    full=None,
    device: str | None = None,
    out_dir: str | Path = DEFAULT_PLOT_DIR,
    formats: tuple[str, ...] = ("png", "pdf"),
    mode: str = "exits",
) -> list[Path]:
    """Draw and save the per-task heatmap for one benchmark/policy from the store; returns the files."""
    from eebench.summary import cost_table, load_scope

    scope = load_scope(store, benchmark, policy, exits_id, render, full, mode=mode)
    rows, columns, spans, rates, best = heatmap_matrix(scope, cost_table(store, scope.policy, scope.exits_id, device, mode=mode))
    n_full_best = sum(1 for b in best.values() if b == scope.full)
    title = (
        f"{policy_label(scope.policy)} on {benchmark}" + ("" if mode == "exits" else f" ({mode})") + ": success rate (%) per budget and task; boxed = best per task "
        f"(full is best on {n_full_best}/{len(best)})"
    )
    fig = draw_heatmap(rows, columns, spans, rates, best, scope.full, title)
    try:
        suffix = "" if mode == "exits" else f"_{slug(mode)}"
        return save(fig, out_dir, f"heatmap_{slug(benchmark)}_{slug(policy_label(scope.policy))}{suffix}", formats)
    finally:
        pyplot().close(fig)
