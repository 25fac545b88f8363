"""Success in real time (``eebench realtime BENCH``): every budget under every execution condition.

An execution condition is ``sync`` or one ``async``/``rtc`` run's latency model, scale, control
rate and executed horizon (:mod:`eebench.execution`). Per condition and budget:

* success with its 95% Wilson interval, and the chunks' delay ``d`` (median over the chunks after
  the first, which the world waits for) and the share of stale chunks (``d`` >= chunk size);
* ``vs sync``: the paired difference against the same budget under ``sync`` on the same (task,
  seed) episodes (Newcombe's interval, McNemar's p, the detectable difference:
  :class:`eebench.stats.Paired`): what the latency costs that budget;
* ``vs full``: the paired difference against the full budget under the same condition: where it
  is above zero, a cheaper budget beats the full one once latency counts.

The figure: success against the delay ``d`` per budget, one panel per execution mode (``sync``
at ``d = 0``). The scope (policy, exits, look, step limit, full budget) is the ``sync`` episodes'
(:func:`eebench.summary.load_scope`); the store is only read.
"""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eebench.errors import EEBenchError
from eebench.stats import Paired, wilson_interval

if TYPE_CHECKING:
    import pandas as pd

    from eebench.analysis.scope import ScopeOptions
    from eebench.store import ResultsStore

KEY = ("execution", "latency_model", "latency_scale", "control_hz", "executed_horizon")


def condition_label(execution: str, latency_model: str, scale: float, hz: float, horizon: int) -> str:
    """``sync``, or e.g. ``async ms:80 x0.5 @80Hz s=5`` (a profile's or table's hash shortened).

        >>> condition_label("rtc", "table:0123456789abcdef", 2.0, 80.0, 5)
        'rtc table:012345 x2 @80Hz s=5'
    """
    if execution == "sync":
        return "sync"
    model = latency_model
    if model.startswith(("table:", "profile:")):
        head, _, digest = model.rpartition(":")
        model = f"{head}:{digest[:6]}"
    return f"{execution} {model} x{scale:g} @{hz:g}Hz s={horizon}"


def _delays(episodes: pd.DataFrame) -> tuple[float, float]:
    """(median d over the chunks after each episode's first, share of stale chunks among them)."""
    late, stale, chunks = [], 0, 0
    for text, n_stale in zip(episodes["chunk_delays"], episodes["stale_chunks"]):
        if not isinstance(text, str):
            continue
        delays = json.loads(text)[1:]
        late += delays
        chunks += len(delays)
        stale += int(n_stale or 0)
    return (statistics.median(late) if late else 0.0), (stale / chunks if chunks else 0.0)


def _outcomes(episodes: pd.DataFrame) -> pd.Series:
    return episodes.groupby(["task", "seed"])["success"].first().astype(bool)


def _paired(first: pd.Series, second: pd.Series) -> dict:
    pairs = first.to_frame("a").join(second.to_frame("b"), how="inner")
    return Paired.of(pairs["a"], pairs["b"]).to_json()


def realtime_episodes(store: ResultsStore, benchmark: str, options: ScopeOptions):
    """(scope, episodes of every execution condition in it): fixed budgets of the scope's policy,
    exits, look, step limit and mode."""
    from eebench.store import NO_EXITS
    from eebench.summary import counted_once

    scope = options.load(store, benchmark)
    df = store.episodes(benchmark=benchmark, policy_id=scope.policy_id, render=scope.render, mode=scope.mode,
                        step_limit=scope.step_limit, execution=None)
    df = counted_once(df[df["exits_id"].isin({scope.exits_id, NO_EXITS})], scope.exits_id, also=list(KEY))
    if (df["execution"] == "sync").all():
        raise EEBenchError(f"no async or rtc episodes of {scope.policy} on {benchmark} in {store.path}: run "
                           f"`eebench eval --policy {scope.policy} --execution async --latency ms:X` (and rtc) first")
    return scope, df


def realtime_rows(scope, df: pd.DataFrame) -> list[dict]:
    """One row per (execution condition, budget) (see the module docstring)."""
    full = tuple(scope.full)
    budgets = sorted({(int(v), int(a), int(d)) for v, a, d in zip(df["V"], df["A"], df["D"])}, reverse=True)
    groups = {k: g for k, g in df.groupby(list(KEY), sort=False)}
    order = sorted(groups, key=lambda k: (k[0] != "sync", k[0], k[1], k[2], k[3], k[4]))
    sync = groups.get(("sync", "none", 1.0, 0.0, 0))
    rows = []
    for key in order:
        at_condition = groups[key]
        at_full = at_condition[(at_condition["V"] == full[0]) & (at_condition["A"] == full[1])
                               & (at_condition["D"] == full[2])]
        for budget in budgets:
            mine = at_condition[(at_condition["V"] == budget[0]) & (at_condition["A"] == budget[1])
                                & (at_condition["D"] == budget[2])]
            if mine.empty:
                continue
            n, ok = len(mine), int(mine["success"].sum())
            low, high = wilson_interval(ok, n)
            delay, stale = _delays(mine)
            row: dict[str, Any] = {
                "condition": condition_label(*key), "execution": key[0], "latency_model": key[1],
                "latency_scale": key[2], "control_hz": key[3], "executed_horizon": key[4], "budget": list(budget),
                "episodes": n, "successes": ok, "rate": ok / n, "ci_low": low, "ci_high": high,
                "median_delay": delay, "stale_share": stale, "vs_sync": None, "vs_full": None}
            if key[0] != "sync" and sync is not None:
                same = sync[(sync["V"] == budget[0]) & (sync["A"] == budget[1]) & (sync["D"] == budget[2])]
                if len(same):
                    row["vs_sync"] = _paired(_outcomes(mine), _outcomes(same))
            if budget != full and len(at_full):
                row["vs_full"] = _paired(_outcomes(mine), _outcomes(at_full))
            rows.append(row)
    return rows


def realtime_figure(rows: list[dict], title: str, out_dir: str | Path, stem: str) -> list[Path]:
    """Success (Wilson bars) against the median delay d per budget, a panel per execution mode."""
    from eebench.plots import style

    modes = [m for m in ("async", "rtc") if any(r["execution"] == m for r in rows)]
    budgets = sorted({tuple(r["budget"]) for r in rows}, reverse=True)
    with style.figure(ncols=len(modes), figsize=(4.2 * len(modes), 3.4), squeeze=False, sharey=True) as (fig, axes):
        for ax, mode in zip(axes[0], modes, strict=True):
            for budget in budgets:
                points = [r for r in rows if tuple(r["budget"]) == budget and r["execution"] in ("sync", mode)]
                points.sort(key=lambda r: (r["execution"] != "sync", r["median_delay"]))
                if len(points) < 1:
                    continue
                x = [0.0 if r["execution"] == "sync" else r["median_delay"] for r in points]
                y = [100 * r["rate"] for r in points]
                err = [[100 * (r["rate"] - r["ci_low"]) for r in points], [100 * (r["ci_high"] - r["rate"])
                                                                           for r in points]]
                ax.errorbar(x, y, yerr=err, marker="o", capsize=2, label="({},{},{})".format(*budget))
            ax.set_title(f"{mode} (sync at d = 0)")
            ax.set_xlabel("delay d per chunk (control steps)")
        axes[0][0].set_ylabel("success (%)")
        axes[0][-1].legend(title="(V,A,D)", loc="best")
        fig.suptitle(title, y=1.03)
    try:
        return style.save(fig, out_dir, stem)
    finally:
        style.close(fig)


def realtime_document(store: ResultsStore, benchmark: str, options: ScopeOptions,
                      out_dir: str | Path | None = None) -> dict:
    """Everything ``eebench realtime`` prints, as JSON; with ``out_dir`` the figure is written too."""
    from eebench.plots.style import short_policy_name

    scope, df = realtime_episodes(store, benchmark, options)
    rows = realtime_rows(scope, df)
    files: list[Path] = []
    if out_dir is not None:
        stem = f"realtime_{benchmark}"
        title = f"{short_policy_name(scope.policy)} on {benchmark}: success with latency"
        files = realtime_figure(rows, title, out_dir, stem)
    clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in rows]
    return {"benchmark": benchmark, "policy": scope.policy, "policy_id": scope.policy_id, "exits_id": scope.exits_id,
            "render": scope.render, "mode": scope.mode, "step_limit": scope.step_limit, "full": list(scope.full),
            "rows": clean, "files": [str(f) for f in files]}
