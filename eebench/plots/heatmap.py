"""Per-task heatmap: budgets (rows, full first) by tasks (columns, grouped by difficulty or suite).

Cells show the success rate in percent; the best budget of each task (same choice and tie-break
as ``eebench best``) is boxed. Figure width grows with the number of tasks and labels are
rotated, so all 50 Meta-World tasks stay readable; groups are separated by vertical rules and
named on an axis above the columns; a colorbar gives the scale.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from eebench.plots import DEFAULT_PLOT_DIR, slug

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


CELL_W_IN, CELL_H_IN = 0.42, 0.34  # room for a 9 pt "100" in every cell


def draw_heatmap(rows, columns, spans, rates, best, full, title: str):
    """The heatmap figure from :func:`heatmap_matrix` output.

    Success in percent per cell (9 pt), a colorbar, the best budget per task boxed, groups named
    on a top axis (so they never run into the title), axes labelled. The figure is sized to its
    cells, so there is no empty canvas.
    """
    import matplotlib
    import numpy as np
    from matplotlib.patches import Rectangle

    from eebench.plots.style import MIN_FONT_PT, figure
    from eebench.select import budget_text

    n_rows, n_cols = rates.shape
    label_w = 1.9  # budget labels on the left
    fig_w = CELL_W_IN * n_cols + label_w + 1.1  # + colorbar
    fig_h = CELL_H_IN * n_rows + 2.2  # + rotated task names, group axis and title
    with figure(figsize=(fig_w, fig_h)) as (fig, ax):
        fig.subplots_adjust(left=label_w / fig_w, right=1 - 1.0 / fig_w, bottom=1.5 / fig_h, top=1 - 0.75 / fig_h)
        cmap = matplotlib.colormaps["RdYlGn"].with_extremes(bad="#dddddd")
        image = ax.imshow(np.ma.masked_invalid(rates * 100), cmap=cmap, vmin=0, vmax=100, aspect="auto")
        for i in range(n_rows):
            for j in range(n_cols):
                if not np.isnan(rates[i, j]):
                    value = rates[i, j] * 100
                    ax.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=MIN_FONT_PT,
                            color="white" if value < 20 or value > 85 else "black")
        row_index = {b: i for i, b in enumerate(rows)}
        for j, task in enumerate(columns):
            if task in best:
                ax.add_patch(Rectangle((j - 0.5, row_index[best[task]] - 0.5), 1, 1, fill=False, ec="black", lw=2.0))
        for _name, first, _last in spans:
            if first > 0:
                ax.axvline(first - 0.5, color="black", lw=1.5)
        ax.set_xticks(range(n_cols), columns, rotation=60, ha="right", rotation_mode="anchor")
        ax.set_yticks(range(n_rows), [budget_text(b, full) for b in rows])
        ax.set_xlabel("task")
        ax.set_ylabel("budget (V, A, D)")
        group_rows = _group_labels(ax, spans)
        for side in ("top", "right"):
            ax.spines[side].set_visible(True)
        colorbar = fig.colorbar(image, ax=ax, fraction=0.6 / fig_w, pad=0.15 / fig_w)
        colorbar.set_label("success rate (%)")
        ax.set_title(title, pad=GROUP_ROW_PT * group_rows + 6)  # above the group names
    # no tight_layout: save() crops with bbox_inches="tight", and each layout pass re-measures
    # every one of the (budgets x tasks) cell labels
    return fig


GROUP_ROW_PT = 13  # height of one row of group names above the cells


def _group_labels(ax, spans) -> int:
    """Name each group above its columns; a name that would run into its neighbour goes one row up.

    Returns the number of rows used (the title sits above them).
    """
    renderer = ax.figure.canvas.get_renderer()
    placed: list[tuple[int, object]] = []  # (row, box)
    for name, first, last in spans:
        row = 0
        while True:
            text = ax.annotate(name, ((first + last) / 2, 1.0), xycoords=("data", "axes fraction"),
                               textcoords="offset points", xytext=(0, 3 + GROUP_ROW_PT * row), ha="center",
                               va="bottom", fontweight="bold", annotation_clip=False)
            box = text.get_window_extent(renderer).expanded(1.05, 1.0)
            if not any(r == row and box.overlaps(b) for r, b in placed):
                placed.append((row, box))
                break
            text.remove()
            row += 1
    return 1 + max((r for r, _ in placed), default=0)


def heatmap_title(policy: str, benchmark: str, mode: str = "exits") -> str:
    """The heatmap's short title (the run mode named unless it is the default, exits).

    >>> heatmap_title("smolvla-tiny", "metaworld")
    'smolvla-tiny on metaworld: success per budget and task (best boxed)'
    >>> heatmap_title("smolvla-tiny", "metaworld", "truncate")
    'smolvla-tiny on metaworld (truncate): success per budget and task (best boxed)'
    """
    from eebench.plots.style import short_policy_name

    tag = "" if mode == "exits" else f" ({mode})"
    return f"{short_policy_name(policy)} on {benchmark}{tag}: success per budget and task (best boxed)"


def heatmap_figure(store: ResultsStore, benchmark: str, options=None):
    """``(figure, (rows, columns, spans, rates, best), scope)`` for one benchmark and the store scope
    ``options`` (an :class:`eebench.analysis.scope.ScopeOptions`)."""
    from eebench.analysis.scope import ScopeOptions
    from eebench.summary import cost_table

    options = options or ScopeOptions()
    scope = options.load(store, benchmark)
    matrix = heatmap_matrix(scope, cost_table(store, scope, options.device))
    fig = draw_heatmap(*matrix, scope.full, heatmap_title(scope.policy, benchmark, scope.mode))
    return fig, matrix, scope


def heatmap_plot(
    store: ResultsStore,
    benchmark: str,
    options=None,
    out_dir: str | Path = DEFAULT_PLOT_DIR,
    formats: tuple[str, ...] = ("png", "pdf"),
) -> list[Path]:
    """Draw and save the per-task heatmap for one benchmark and store scope ``options``; returns the files."""
    from eebench.plots.style import close, save, short_policy_name

    fig, _matrix, scope = heatmap_figure(store, benchmark, options)
    mode = scope.mode
    try:
        suffix = "" if mode == "exits" else f"_{slug(mode)}"
        return save(fig, out_dir, f"heatmap_{slug(benchmark)}_{slug(short_policy_name(scope.policy))}{suffix}", formats)
    finally:
        close(fig)
