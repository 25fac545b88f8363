"""Early exits against layer truncation (the paper's figure "Early exits vs. layer truncation").

For each exit depth on the VLM axis (V, with A and D at full) and on the expert axis (A, with V
and D at full): mean success over tasks of the ``exits`` episodes and of the ``truncate``
episodes, each with its 95% Wilson interval (pooled successes over the tasks, which is the mean
over tasks when every task ran the same episodes), and the gap exits - truncation, also paired on
the (task, seed) episodes both modes ran (Newcombe's interval, McNemar's p and the difference the
pairs detect at 80% power: :mod:`eebench.stats`). The full policy (both modes coincide
there) is the reference.

    >>> import pandas as pd
    >>> rows = []
    >>> for mode, wins in (("exits", [1, 1, 1, 0]), ("truncate", [1, 0, 0, 0])):
    ...     for seed, w in enumerate(wins):
    ...         rows.append(dict(task="t", V=8, A=16, D=10, mode=mode, seed=seed, success=bool(w)))
    >>> rows += [dict(task="t", V=16, A=16, D=10, mode="exits", seed=s, success=True) for s in range(4)]
    >>> table = truncation_table(pd.DataFrame(rows), full=(16, 16, 10))
    >>> table[["axis", "depth", "exits_rate", "truncate_rate", "gap"]].to_dict("records")
    [{'axis': 'V', 'depth': 8, 'exits_rate': 0.75, 'truncate_rate': 0.25, 'gap': 0.5}]
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from eebench.analysis.commands import Gap

if TYPE_CHECKING:
    import pandas as pd

AXES = ("V", "A")
MODES = ("exits", "truncate")
_AXIS_INDEX = {"V": 0, "A": 1}
DODGE = {"exits": -0.12, "truncate": 0.12}  # layers: the two modes' bars side by side, not on top of each other
AXIS_TITLE = {"V": "VLM exit depth V", "A": "action-expert exit depth A"}


def _on_axis(episodes: pd.DataFrame, axis: str, full) -> pd.DataFrame:
    """Episodes whose budget differs from full only in ``axis``, below full depth."""
    fixed = [c for c in ("V", "A", "D") if c != axis]
    mask = episodes[axis] < full[_AXIS_INDEX[axis]]
    for c in fixed:
        mask &= episodes[c] == full["VAD".index(c)]
    return episodes[mask]


def depths(episodes: pd.DataFrame, axis: str, full) -> list[int]:
    """Exit depths below full on ``axis`` that either mode evaluated, ascending."""
    rows = _on_axis(episodes[episodes["mode"].isin(MODES)], axis, full)
    return sorted(int(d) for d in rows[axis].unique())


def budget_at(axis: str, depth: int, full) -> tuple[int, int, int]:
    b = list(full)
    b[_AXIS_INDEX[axis]] = int(depth)
    return tuple(b)


def _pooled(rows: pd.DataFrame) -> dict:
    from eebench.summary import wilson_interval

    k, n = int(rows["success"].sum()), len(rows)
    low, high = wilson_interval(k, n)
    return {"n": n, "successes": k, "rate": k / n if n else float("nan"), "ci_low": low, "ci_high": high}


def _at_full(episodes: pd.DataFrame, full) -> pd.DataFrame:
    """The full budget's ``exits`` episodes (at full depth no exit runs: the modes coincide)."""
    return episodes[(episodes["mode"] == "exits") & (episodes["V"] == full[0]) & (episodes["A"] == full[1])
                    & (episodes["D"] == full[2])]


def full_reference(episodes: pd.DataFrame, full) -> dict:
    """Pooled success of the full budget."""
    return _pooled(_at_full(episodes, full))


def truncation_table(episodes: pd.DataFrame, full) -> pd.DataFrame:
    """One row per (axis, depth): both modes' pooled success with Wilson bounds, and the gap.

    Columns: axis, depth, V, A, D, then ``exits_*`` and ``truncate_*`` for n, successes, rate,
    ci_low, ci_high, and ``gap`` = exits_rate - truncate_rate (NaN where a mode is missing).
    """
    import pandas as pd

    rows = []
    for axis in AXES:
        on_axis = _on_axis(episodes, axis, full)
        for depth in depths(episodes, axis, full):
            V, A, D = budget_at(axis, depth, full)
            row = {"axis": axis, "depth": depth, "V": V, "A": A, "D": D}
            for mode in MODES:
                stats = _pooled(on_axis[(on_axis[axis] == depth) & (on_axis["mode"] == mode)])
                row |= {f"{mode}_{k}": v for k, v in stats.items()}
            row["gap"] = row["exits_rate"] - row["truncate_rate"]
            row |= _paired_gap(on_axis[on_axis[axis] == depth])
            rows.append(row)
    columns = [
        "axis",
        "depth",
        "V",
        "A",
        "D",
        *(f"{m}_{k}" for m in MODES for k in ("n", "successes", "rate", "ci_low", "ci_high")),
        "gap",
        *PAIRED_COLUMNS,
    ]
    return pd.DataFrame(rows, columns=columns)


PAIRED_COLUMNS = ("pairs", "gap_paired", "gap_ci_low", "gap_ci_high", "gap_p", "gap_detectable")


def _paired_gap(at: pd.DataFrame) -> dict:
    """Exits minus truncation at one budget, paired on the (task, seed) episodes both modes ran."""
    from eebench.stats import Paired

    ex = at[at["mode"] == "exits"].groupby(["task", "seed"])["success"].first()
    tr = at[at["mode"] == "truncate"].groupby(["task", "seed"])["success"].first()
    keys = ex.index.intersection(tr.index)
    pair = Paired.of(ex.loc[keys].astype(bool), tr.loc[keys].astype(bool))
    low, high = pair.interval
    return dict(zip(PAIRED_COLUMNS, (pair.n, pair.difference, low, high, pair.p_value, pair.detectable)))


def gaps(episodes: pd.DataFrame, full) -> list[Gap]:
    """What the figure lacks: per mode, the budgets where some task with full-budget episodes has none.

    An axis with no depth below full in either mode asks for half depth in both modes.
    """
    tasks = sorted(full_tasks(episodes, full))
    missing: dict[str, dict[tuple, set]] = {m: {} for m in MODES}
    for axis in AXES:
        found = depths(episodes, axis, full) or [max(1, full[_AXIS_INDEX[axis]] // 2)]
        on_axis = _on_axis(episodes, axis, full)
        for depth in found:
            for mode in MODES:
                have = set(on_axis[(on_axis[axis] == depth) & (on_axis["mode"] == mode)]["task"])
                lacking = set(tasks) - have
                if lacking:
                    missing[mode][budget_at(axis, depth, full)] = lacking
    out = []
    for mode, by_budget in missing.items():
        if by_budget:
            lacking = sorted(set().union(*by_budget.values()))
            out.append(Gap(mode, tuple(sorted(by_budget, reverse=True)), tuple(lacking)))
    return out


def full_tasks(episodes: pd.DataFrame, full) -> set[str]:
    """Tasks with episodes at the full budget (the ones every depth and mode must cover)."""
    return set(_at_full(episodes, full)["task"])


def draw_truncation(table: pd.DataFrame, full_ref: dict, full, title: str):
    """Two panels (V, A): success (%) against exit depth, exits and truncation lines with Wilson
    bars, the full-depth policy dashed, the gap (percentage points) written at each depth."""
    import numpy as np

    from eebench.plots.style import FULL_COLOR, MODE_STYLE, figure, fit_percent_range, place_labels

    with figure(nrows=1, ncols=2, figsize=(10.0, 4.2), squeeze=False) as (fig, axes):
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.25, top=0.88, wspace=0.2)
        lows = [full_ref["ci_low"], *table["exits_ci_low"], *table["truncate_ci_low"]]
        highs = [full_ref["ci_high"], *table["exits_ci_high"], *table["truncate_ci_high"]]
        ylim = fit_percent_range(lows, highs)
        for ax, axis in zip(axes[0], AXES):
            part = table[table["axis"] == axis].sort_values("depth")
            full_depth = full[_AXIS_INDEX[axis]]
            ax.axhline(full_ref["rate"] * 100, color=FULL_COLOR, ls="--", lw=1.4, zorder=1,
                       label=f"full depth ({full[0]},{full[1]},{full[2]})")
            for mode in MODES:
                color, marker, name = MODE_STYLE[mode]
                rate = part[f"{mode}_rate"].to_numpy() * 100
                yerr = np.vstack([rate - part[f"{mode}_ci_low"].to_numpy() * 100,
                                  part[f"{mode}_ci_high"].to_numpy() * 100 - rate])
                ax.errorbar(
                    part["depth"].to_numpy() + DODGE[mode],
                    rate,
                    yerr=yerr,
                    color=color,
                    marker=marker,
                    ms=6,
                    lw=1.6,
                    capsize=3,
                    label=name,
                    zorder=3,
                )
            ax.set_ylim(*ylim)
            ax.set_xlim(0, full_depth + 1)
            ax.set_xticks(sorted({*part["depth"].tolist(), full_depth}))
            ax.set_xlabel(f"{AXIS_TITLE[axis]} (layers; full = {full_depth})")
            ax.set_ylabel("mean success over tasks (%)")
            ax.set_title(f"{axis} axis")
            ax.grid(alpha=0.3)
            labels = []
            for r in part.itertuples(index=False):
                if np.isnan(r.gap):
                    continue
                top = np.nanmax([r.exits_rate, r.truncate_rate]) * 100
                labels.append((r.depth, top, f"{r.gap * 100:+.0f} pp", "dimgray"))
            place_labels(ax, labels)
        handles, names = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, names, loc="lower center", ncol=len(names), frameon=False, bbox_to_anchor=(0.5, 0.0))
        fig.suptitle(title)
    return fig


def truncation_document(store, benchmark: str, options, out_dir, formats: tuple[str, ...] = ("png", "pdf")) -> dict:
    """What ``eebench ablation truncation --json`` prints: the table, the full reference and the figure
    written under ``out_dir``; an EEBenchError naming the eval commands when the store lacks episodes."""
    from eebench.analysis.commands import missing_error
    from eebench.analysis.document import plain, records
    from eebench.analysis.scope import load_mode_scope
    from eebench.plots import slug
    from eebench.plots.style import close, save, short_policy_name
    from eebench.stats import POWER_NOTE

    ms = load_mode_scope(store, benchmark, options)
    ep, full = ms.episodes, ms.full
    missing = gaps(ep, full)
    if missing:
        raise missing_error(missing, ms.context)
    table = truncation_table(ep, full)
    ref = full_reference(ep, full)
    name = short_policy_name(ms.scope.policy)
    fig = draw_truncation(table, ref, full, f"{name} on {benchmark}: early exits vs layer truncation")
    try:
        files = save(fig, out_dir, f"truncation_{slug(benchmark)}_{slug(name)}", formats)
    finally:
        close(fig)
    return plain({"policy": ms.scope.policy, "benchmark": benchmark, "exits_id": ms.scope.exits_id,
                  "render": ms.scope.render, "full": {"budget": list(full), **ref}, "rows": records(table),
                  "paired": "gap_paired: exits minus truncation on the same (task, seed), Newcombe 95% interval "
                            "(gap_ci_low, gap_ci_high), McNemar p (gap_p); " + POWER_NOTE + " (gap_detectable)",
                  "files": [str(f) for f in files]})
