"""``eebench pareto BENCHMARK``: success rate against latency and FLOPs, one curve per axis.

    $ eebench pareto metaworld --metric both --policy smolvla-metaworld
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import DEFAULT_MODE_CHOICE, BenchArgument, ModeFilter, Results
from eebench.cli.results import DeviceFilter, ExitsFilter, FlopCount, Flops, FullBudget, PolicyFilter, RenderFilter

OutDir = Annotated[Path, typer.Option("--out", "-o", help="Folder for the PNG and PDF (created if missing).")]


class Metric(str, Enum):
    latency = "latency"
    flops = "flops"
    both = "both"


@app.command("pareto")
def pareto_cmd(
    benchmark: BenchArgument,
    metric: Annotated[Metric, typer.Option("--metric", help="Cost axis: latency, FLOPs, or one figure of each.")] = Metric.both,
    policy: PolicyFilter = None,
    exits: ExitsFilter = None,
    render: RenderFilter = None,
    device: DeviceFilter = None,
    flops: Flops = FlopCount.profiler,
    full: FullBudget = None,
    out_dir: OutDir = Path("results") / "plots",
    mode: ModeFilter = DEFAULT_MODE_CHOICE,
    results: Results = None,
) -> None:
    """Pareto curves: success (95% Wilson bars) vs cost for V, A, D alone, joint budgets as stars."""
    from eebench.budget import Budget
    from eebench.checks import check_output_dir
    from eebench.plots.pareto import pareto_plot
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out")
    with ResultsStore.open(results, create=False) as store:
        paths = pareto_plot(store, benchmark, metric.value, policy, exits, render,
                            Budget.parse(full) if full else None, device, flops.value, out_dir, mode=mode.value)
    for path in paths:
        print(f"wrote {path}")
