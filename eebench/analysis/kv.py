"""The KV-cache synthesis ablation (the paper's table "KV cache synthesis ablation").

For each VLM exit V below full with the expert at full depth (budget (V, A_full, D_full)),
mode ``no-kv-synthesis`` (w/o: backbone layers V < i <= A run) against mode ``exits`` (w/: their
K/V synthesised from the VLM exit):

* prefix (VLM) GFLOPs w/o and w/, and the speedup w/o / w/ (x). As in the paper, the VLM
  figure is the backbone decoder layers that run (the profile breakdown's ``backbone_layers``);
  the exit's and the synthesis's own GFLOPs are reported beside it;
* whole-call (VLA) GFLOPs w/o and w/, and the saving (w/o - w/) / w/o (%);
* latency (profiled median) w/o and w/;
* ΔSR = SR(w/) - SR(w/o), paired on the same (task, seed), with Newcombe's 95% interval for a
  difference of paired proportions (:func:`eebench.stats.paired_difference_interval`).
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING

from eebench.analysis.commands import Gap
from eebench.stats import Paired, paired_difference_interval

if TYPE_CHECKING:
    import pandas as pd

WITH, WITHOUT = "exits", "no-kv-synthesis"


def paired_delta(episodes: pd.DataFrame, budget) -> dict:
    """ΔSR = SR(exits) - SR(no-kv-synthesis) at ``budget`` over the (task, seed) pairs both modes ran."""
    V, A, D = budget
    at = episodes[(episodes["V"] == V) & (episodes["A"] == A) & (episodes["D"] == D)]
    w = at[at["mode"] == WITH].groupby(["task", "seed"])["success"].first()
    wo = at[at["mode"] == WITHOUT].groupby(["task", "seed"])["success"].first()
    pairs = w.to_frame("w").join(wo.to_frame("wo"), how="inner")
    s_w, s_wo = pairs["w"].astype(bool), pairs["wo"].astype(bool)
    counts = dict(both=int((s_w & s_wo).sum()), only_first=int((s_w & ~s_wo).sum()),
                  only_second=int((~s_w & s_wo).sum()), neither=int((~s_w & ~s_wo).sum()))
    n = len(pairs)
    low, high = paired_difference_interval(**counts)
    pair = Paired(**counts)
    return {"pairs": n, "sr_with": s_w.mean() if n else math.nan, "sr_without": s_wo.mean() if n else math.nan,
            "delta_sr": (counts["only_first"] - counts["only_second"]) / n if n else math.nan,
            "delta_ci_low": low, "delta_ci_high": high, "mcnemar_p": pair.p_value, "detectable": pair.detectable,
            **counts}


def _newest_profile(profiles: pd.DataFrame, budget, mode: str):
    V, A, D = budget
    rows = profiles[(profiles["V"] == V) & (profiles["A"] == A) & (profiles["D"] == D) & (profiles["mode"] == mode)]
    return None if rows.empty else rows.sort_values("id").iloc[-1]


def _phase(record, convention: str, name: str) -> float:
    doc = json.loads(record["breakdown"]) if isinstance(record["breakdown"], str) else record["breakdown"]
    return float((doc.get(convention) or {}).get(name, math.nan))


def vlm_depths(episodes: pd.DataFrame, profiles: pd.DataFrame, full) -> list[int]:
    """VLM exits V below full with the expert and steps at full, in either mode, episodes or profiles."""
    found = set()
    for frame in (episodes, profiles):
        rows = frame[(frame["A"] == full[1]) & (frame["D"] == full[2]) & (frame["V"] < full[0])
                     & frame["mode"].isin((WITH, WITHOUT))]
        found |= {int(v) for v in rows["V"]}
    return sorted(found)


def kv_table(episodes: pd.DataFrame, profiles: pd.DataFrame, full, flops: str = "profiler") -> pd.DataFrame:
    """One row per VLM exit V: the GFLOPs, latency and paired ΔSR columns (NaN where missing)."""
    import pandas as pd

    from eebench.store import GFLOPS_COLUMNS

    convention = flops if flops in GFLOPS_COLUMNS else "full"
    total_col = GFLOPS_COLUMNS[convention]
    rows = []
    for V in vlm_depths(episodes, profiles, full):
        budget = (V, full[1], full[2])
        row: dict = {"V": V, "A": full[1], "D": full[2]}
        for mode, tag in ((WITHOUT, "without"), (WITH, "with")):
            rec = _newest_profile(profiles, budget, mode)
            row[f"vlm_gflops_{tag}"] = math.nan if rec is None else _phase(rec, convention, "backbone_layers")
            row[f"vla_gflops_{tag}"] = math.nan if rec is None else float(rec[total_col])
            row[f"latency_ms_{tag}"] = (
                math.nan if rec is None or rec["latency_median_ms"] is None else float(rec["latency_median_ms"])
            )
            if mode == WITH:
                row["vlm_exit_gflops"] = math.nan if rec is None else _phase(rec, convention, "vlm_exit")
                row["kv_synthesis_gflops"] = math.nan if rec is None else _phase(rec, convention, "kv_synthesis")
        row["vlm_speedup_x"] = row["vlm_gflops_without"] / row["vlm_gflops_with"]
        row["vla_saving_pct"] = (row["vla_gflops_without"] - row["vla_gflops_with"]) / row["vla_gflops_without"] * 100
        row |= paired_delta(episodes, budget)
        rows.append(row)
    return pd.DataFrame(rows)


def gaps(episodes: pd.DataFrame, profiles: pd.DataFrame, full) -> list[Gap]:
    """What the table lacks: profiles of either mode, and episodes of either mode on the tasks and
    seeds the other mode (or the full budget) ran. No V at all asks for half depth."""
    depths = vlm_depths(episodes, profiles, full) or [max(1, full[0] // 2)]
    tasks = set(episodes[(episodes["V"] == full[0]) & (episodes["A"] == full[1]) & (episodes["D"] == full[2])]["task"])
    out: list[Gap] = []
    for kind in ("profile", "eval"):
        for mode in (WITHOUT, WITH):
            budgets, lacking = [], set()
            for V in depths:
                budget = (V, full[1], full[2])
                if kind == "profile":
                    if _newest_profile(profiles, budget, mode) is None:
                        budgets.append(budget)
                    continue
                at = episodes[(episodes["V"] == V) & (episodes["A"] == full[1]) & (episodes["D"] == full[2])]
                need = set(zip(at["task"], at["seed"])) | {(t, None) for t in tasks}
                have = set(zip(at[at["mode"] == mode]["task"], at[at["mode"] == mode]["seed"]))
                have_tasks = {t for t, _ in have}
                short = {t for t, s in need if (t, s) not in have and not (s is None and t in have_tasks)}
                if short:
                    budgets.append(budget)
                    lacking |= short
            if budgets:
                out.append(Gap(mode, tuple(budgets), tuple(sorted(lacking)), kind))
    return out


def kv_document(store, benchmark: str, options) -> dict:
    """What ``eebench ablation kv --json`` prints; an EEBenchError naming the eval and profile commands
    when the store lacks episodes or profiles."""
    from eebench.analysis.commands import missing_error
    from eebench.analysis.document import plain, records
    from eebench.analysis.scope import load_mode_scope
    from eebench.stats import POWER_NOTE

    ms = load_mode_scope(store, benchmark, options)
    missing = gaps(ms.episodes, ms.profiles, ms.full)
    if missing:
        raise missing_error(missing, ms.context, options.device or "cpu")
    table = kv_table(ms.episodes, ms.profiles, ms.full, options.flops)
    return plain({"policy": ms.scope.policy, "benchmark": benchmark, "exits_id": ms.scope.exits_id,
                  "render": ms.scope.render, "full": list(ms.full), "flops": options.flops,
                  "vlm_gflops": "backbone decoder layers that run (profile breakdown: backbone_layers)",
                  "delta_sr": "SR(exits) - SR(no-kv-synthesis) on the same (task, seed); Newcombe 95% interval; "
                              "McNemar p (mcnemar_p); " + POWER_NOTE + " (detectable)",
                  "rows": records(table)})
