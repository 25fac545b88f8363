"""Markdown tables of the analyses' JSON documents (``results summary --vs full``, ``ablation truncation|kv``,
``compose``, ``best --held-out``, ``controllers``), each comparison with its paired difference and the
smallest difference its pairs detect.

``eebench report`` (:mod:`eebench.analysis.report`) writes each document and its table; the testbed
build's report stage writes them under ``results/testbed/<config>/report/``;
``benchmarks/testbed_report.py`` quotes the tables.

    >>> ci = lambda r: {"success": r, "ci_low": r - 0.1, "ci_high": r + 0.1, "successes": 9, "n": 20}
    >>> print(best_markdown({"full": [8, 8, 10], "full_mean_success": 0.4,
    ...                      "in_sample": ci(0.45), "held_out": ci(0.35)}))
    | oracle (each task at its own best budget) | success (%) [95% CI] | episodes |
    |---|---|---|
    | full budget (8,8,10), no selection | 40.0 | - |
    | in-sample (chosen and reported on the same episodes) | 45.0 [35.0, 55.0] | 9/20 |
    | held-out (chosen on one half of each task's seeds, judged on the other, both ways) | 35.0 [25.0, 45.0] | 9/20 |
"""

from __future__ import annotations

from collections.abc import Callable


def _num(value, fmt: str = ".1f", scale: float = 1.0) -> str:
    """A number (None / NaN: ``-``)."""
    if value is None or value != value:
        return "-"
    return format(value * scale, fmt)


def _sr(doc: dict, prefix: str = "") -> str:
    """Success in % with its 95% interval: ``75.0 [53.1, 88.8]``."""
    rate = doc.get(f"{prefix}rate", doc.get(f"{prefix}success"))
    low, high = _num(doc[f"{prefix}ci_low"], scale=100), _num(doc[f"{prefix}ci_high"], scale=100)
    return f"{_num(rate, scale=100)} [{low}, {high}]"


def _budget(b) -> str:
    return "({},{},{})".format(*b)


def _table(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def _delta(d: dict | None, diff: str = "difference", low: str = "ci_low", high: str = "ci_high") -> str:
    """A paired difference in pp with its interval: ``+5.0 [-2.1, +12.0]`` (``-`` without pairs)."""
    if not d or d.get(diff) is None:
        return "-"
    return f"{_num(d[diff], '+.1f', 100)} [{_num(d[low], '+.1f', 100)}, {_num(d[high], '+.1f', 100)}]"


def _p(value) -> str:
    return "-" if value is None or value != value else f"{value:.2g}"


def summary_markdown(rows: list[dict]) -> str:
    """Success per budget with its paired difference to the full budget (``eebench results summary --vs full``)."""
    out = [[r["budget"], f"{_sr(r)}", f"{r['successes']}/{r['n']}",
            _delta(r, "vs_diff", "vs_low", "vs_high"), _p(r.get("vs_p")), _num(r.get("vs_detectable"), ".1f", 100),
            _num(r.get("latency_ms"), ".2f"), _num(r.get("gflops"), ".3g")] for r in rows]
    return _table(["budget", "SR (%) [95% CI]", "episodes", "Δ vs full (pp) [95%]", "McNemar p", "detects (pp)",
                   "latency (ms)", "GFLOPs"], out)


def truncation_markdown(doc: dict) -> str:
    """Exits against truncation at every exit depth, with the gap (``eebench ablation truncation``)."""
    full = doc["full"]
    rows = [[r["axis"], str(r["depth"]), _budget((r["V"], r["A"], r["D"])), _sr(r, "exits_"), _sr(r, "truncate_"),
             _num(r["gap"], "+.1f", 100), _delta(r, "gap_paired", "gap_ci_low", "gap_ci_high"), _p(r.get("gap_p")),
             _num(r.get("gap_detectable"), ".1f", 100)] for r in doc["rows"]]
    rows.append(["full", "-", _budget(full["budget"]), _sr(full), _sr(full), "0.0", "-", "-", "-"])
    return _table(["axis", "depth", "(V,A,D)", "exits SR (%)", "truncation SR (%)", "gap (pp)", "paired gap (pp) [95%]",
                   "McNemar p", "detects (pp)"], rows)


def kv_markdown(doc: dict) -> str:
    """The KV-cache synthesis ablation per VLM exit (``eebench ablation kv``)."""
    rows = [[str(r["V"]), f"{_num(r['vlm_gflops_without'], '.2f')} -> {_num(r['vlm_gflops_with'], '.2f')}",
             _num(r["vlm_speedup_x"], ".1f") + "x",
             f"{_num(r['vla_gflops_without'], '.2f')} -> {_num(r['vla_gflops_with'], '.2f')}",
             _num(r["vla_saving_pct"], ".1f") + "%",
             f"{_num(r['latency_ms_without'])} -> {_num(r['latency_ms_with'])}",
             f"{_num(r['delta_sr'], '+.1f', 100)} [{_num(r['delta_ci_low'], '+.1f', 100)}, "
             f"{_num(r['delta_ci_high'], '+.1f', 100)}]", str(r["pairs"]), _num(r.get("detectable"), ".1f", 100)]
            for r in doc["rows"]]
    return _table(["V", "VLM GFLOPs w/o -> w/", "speedup", "VLA GFLOPs w/o -> w/", "saving", "latency ms w/o -> w/",
                   "ΔSR pp [95%]", "pairs", "detects (pp)"], rows)


def realtime_markdown(doc: dict) -> str:
    """Success per execution condition and budget (``eebench realtime``)."""
    def paired(p):
        if not p or not p["pairs"]:
            return "-"
        return (f"{_num(p['difference'], '+.1f', 100)} [{_num(p['ci_low'], '+.1f', 100)}, "
                f"{_num(p['ci_high'], '+.1f', 100)}]")

    rows = [[r["condition"], "({},{},{})".format(*r["budget"]),
             f"{_num(r['rate'], '.1f', 100)} [{_num(r['ci_low'], '.1f', 100)}, {_num(r['ci_high'], '.1f', 100)}]",
             f"{r['successes']}/{r['episodes']}", _num(r["median_delay"], "g"),
             _num(r["stale_share"], ".0f", 100) + "%",
             paired(r["vs_sync"]), paired(r["vs_full"])] for r in doc["rows"]]
    return _table(["condition", "budget", "success (%) [95% CI]", "episodes", "median d", "stale chunks",
                   "vs sync pp [95%]", "vs full pp [95%]"], rows)


def compose_markdown(doc: dict) -> str:
    """The base and the joint budget (``eebench compose``), the joint's success in-sample."""
    rows = []
    for version in ("base", "joint"):
        r = doc[version]
        rows.append([version, _budget(r["budget"]), _sr(r), f"{r['successes']}/{r['n']}", _num(r["latency_ms"], ".2f"),
                     _num(r["gflops"], ".2f")])
    def cut(pct) -> str:  # a reduction as the joint's change against base: 11.7 -> "-11.7%", -7.3 -> "+7.3%"
        return "-" if pct is None or pct != pct else f"{-pct:+.1f}%"

    rows.append(["joint vs base", "-", _num(doc["delta_success_pp"], "+.1f") + " pp", "-",
                 cut(doc["latency_reduction_pct"]), cut(doc["gflops_reduction_pct"])])
    paired = doc.get("paired")
    if paired:
        rows.append(["joint - base, paired", "-", _delta(paired) + " pp", f"{paired['pairs']} pairs",
                     f"McNemar p {_p(paired['mcnemar_p'])}", f"detects {_num(paired['detectable'], '.1f', 100)} pp"])
    points = ", ".join(f"{axis} -> {_budget(b)}" for axis, b in doc["points"].items())
    held = doc.get("held_out")
    held_text = (f" Held out ({held['how']}): {held['text']}; joint - base paired {_delta(held['vs_full'])} pp, "
                 f"detects {_num(held['vs_full']['detectable'], '.1f', 100)} pp." if held and "how" in held else "")
    return (_table(["version", "(V,A,D)", "SR (%) [95% CI]", "episodes", "latency (ms)", "GFLOPs"], rows)
            + f"\n\nRule `{doc['rule']}`: {doc['rule_text']}; points: {points}. The joint success is in-sample "
            "(chosen and reported on the same episodes)." + held_text)


def best_markdown(doc: dict) -> str:
    """The per-task oracle in-sample beside held-out (``eebench best --held-out``)."""
    def row(name: str, r: dict) -> list[str]:
        vs = r.get("vs_full")
        n = f"{r['successes']}/{r['n']}" if isinstance(r["successes"], int) else f"{r['successes']:.1f}/{r['n']} (mean)"
        extra = [_delta(vs), _num(vs["detectable"], ".1f", 100)] if vs else []
        return [name, _sr(r), n, *extra]

    paired = "vs_full" in doc["in_sample"]
    rows = [[f"full budget {_budget(doc['full'])}, no selection", _num(doc["full_mean_success"], scale=100), "-",
             *(["-", "-"] if paired else [])],
            row("in-sample (chosen and reported on the same episodes)", doc["in_sample"])]
    if "held_out" in doc:
        how = doc["held_out"].get("how", "chosen on one half of each task's seeds, judged on the other, both ways")
        rows.append(row(f"held-out ({how})", doc["held_out"]))
    extra = ["vs full, paired (pp) [95%]", "detects (pp)"] if paired else []
    return _table(["oracle (each task at its own best budget)", "success (%) [95% CI]", "episodes", *extra], rows)


def controllers_markdown(doc: dict) -> str:
    """Controllers beside the static budgets and the selections (``eebench controllers``), costs per chunk."""
    from eebench.controllers.base import row_label

    rows = [[row_label(r), r["judged"], _sr(r),
             f"{r['successes']}/{r['episodes']}", _delta(r.get("vs_best_static")),
             _num((r.get("vs_best_static") or {}).get("detectable"), ".1f", 100),
             _num(r["gflops_per_chunk"], ".3g"), _num(r.get("gflops_naive_per_chunk"), ".3g"),
             _num(r["latency_ms_per_chunk"])]
            for r in doc["rows"]]
    specs = [f"`{row_label(r)}` = `{r['name']}`" for r in doc["rows"] if r["kind"] == "controller"]
    reference = doc.get("reference") or "the held-out best static budget"
    return (_table(["controller", "judged", "SR (%) [95% CI]", "episodes", f"Δ vs {reference} (pp) [95%]",
                    "detects (pp)", "GFLOPs per chunk (mean over chunks)", "naive GFLOPs (every run from scratch)",
                    "ms per chunk (mean over chunks)"], rows)
            + ("\n\n" + "; ".join(specs) + "." if specs else ""))


MARKDOWN: dict[str, Callable[[dict], str]] = {
    "summary": lambda doc: summary_markdown(doc["rows"]),
    "truncation": truncation_markdown,
    "ablation_kv": kv_markdown,
    "compose": compose_markdown,
    "best_held_out": best_markdown,
    "controllers": controllers_markdown,
}
