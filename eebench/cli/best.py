"""``eebench best BENCHMARK``: the best budget per task under a cost cap, and the oracle mean.

    $ eebench best metaworld --max-latency-ms 200 --out results/budget_map.json
    $ eebench eval ... --budget-map results/budget_map.json
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import BenchArgument, HeldOut, Json, ScopeOptions, scope_options


@app.command("best")
@scope_options("policy", "exits", "render", "device", "flops", "full", "mode", "results")
def best_cmd(
    benchmark: BenchArgument,
    max_latency_ms: Annotated[float | None, typer.Option("--max-latency-ms", help="Only budgets at most this latency.")] = None,
    max_gflops: Annotated[float | None, typer.Option("--max-gflops", help="Only budgets at most this many GFLOPs.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Write the task -> budget map JSON file here (for eval --budget-map).")] = None,
    options: ScopeOptions = ScopeOptions(),
    held_out: HeldOut = False,
    json_out: Json = False,
) -> None:
    """Best budget per task (ties: cheaper wins) and mean success if each task uses its own best.

    That mean is in-sample (chosen and reported on the same episodes); --held-out also reports it
    on episodes the choice did not see (two-fold split by seed).
    """
    import pandas as pd

    from eebench.budget import Budget
    from eebench.checks import check_output_file
    from eebench.cli.render import print_json, print_table
    from eebench.errors import EEBenchError

    if out is not None:
        check_output_file(out, "--out")
    from eebench.select import (
        IN_SAMPLE_NOTE,
        budget_text,
        choose_best,
        oracle_cross_fit,
        oracle_in_sample,
        selection_to_json,
        write_budget_map,
    )
    from eebench.store import ResultsStore
    from eebench.summary import cost_table, load_scope, rate_table

    mode = options.mode
    with ResultsStore.open(options.results, create=False) as store:
        scope = load_scope(store, benchmark, options.policy, options.exits, options.render, options.full_budget, mode=mode)
        costs = cost_table(store, scope, options.device, options.flops).drop(columns=["device"])
    rates = rate_table(scope.episodes, ["task", "V", "A", "D"])
    sel = choose_best(rates, costs, scope.full, max_latency_ms, max_gflops)
    if not sel.budgets:
        raise EEBenchError(
            "no budget fits the cost cap on any task (budgets without profiled cost cannot be shown to fit: "
            "run `eebench profile`)"
        )
    doc = selection_to_json(sel, scope.policy, benchmark, scope.exits_id, scope.render, mode=scope.mode)
    fit = oracle_cross_fit(scope.episodes, costs, scope.full, max_latency_ms, max_gflops) if held_out else None
    in_sample = fit.in_sample if fit else oracle_in_sample(scope.episodes, sel)
    doc["in_sample"] = {**in_sample.to_json(), "note": IN_SAMPLE_NOTE}
    if fit:
        doc["held_out"] = fit.to_json(lambda budgets: {t: list(b) for t, b in budgets.items()})["held_out"]
    if out is not None:
        write_budget_map(out, doc)
    if json_out:
        print_json(doc | ({"written": str(out)} if out else {}))
        return
    group = scope.episodes.groupby("task")["group"].first()
    cost = costs.set_index(["V", "A", "D"]) if not costs.empty else None
    rows = []
    for task, b in sel.budgets.items():
        c = cost.loc[b] if cost is not None and b in cost.index else None
        rows.append({
            "group": group[task], "task": task, "best": budget_text(b, scope.full),
            "rate": sel.rates[task], "full_success": sel.full_rates.get(task, float("nan")),
            "latency_ms": float(c["latency_ms"]) if c is not None else float("nan"),
            "gflops": float(c["gflops"]) if c is not None else float("nan"),
        })
    print_table(pd.DataFrame(rows), title=f"best budget per task: {scope.policy} on {benchmark} ({scope.mode})")
    caps = ", ".join(f"{k}={v:g}" for k, v in sel.caps.items()) or "no cost cap"
    print(
        f"mean success: full {Budget(*scope.full)} {sel.full_mean * 100:.1f}% -> per-task best {sel.oracle_mean * 100:.1f}% "
        f"({caps}; full is best on {sel.full_is_best}/{len(sel.budgets)} tasks"
        + (f"; no budget fits on {len(sel.skipped)} tasks" if sel.skipped else "") + ")"
    )
    print(f"per-task best, in-sample ({IN_SAMPLE_NOTE}): {in_sample.text()}")
    if fit:
        print(f"per-task best, held-out (chosen on one half of each task's seeds, judged on the other, both ways): "
              f"{fit.held_out.text()}")
    else:
        print("(judge it on episodes it did not choose on with --held-out)")
    if out is not None:
        print(f"wrote {out}")

