"""``eebench pareto BENCHMARK``: success rate against latency and FLOPs, one curve per axis.

    $ eebench pareto metaworld --metric both --policy smolvla-metaworld
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import DEFAULT_MODE_CHOICE, ModeFilter, Results
from eebench.cli.results import DeviceFilter, ExitsFilter, Flops, FullBudget, PolicyFilter, RenderFilter

OutDir = Annotated[Path, typer.Option("--out-dir", help="Folder for the PNG and PDF.")]


@app.command("pareto")
def pareto_cmd(
    benchmark: Annotated[str, typer.Argument(help="Benchmark in the store, e.g. metaworld or libero.")],
    metric: Annotated[str, typer.Option("--metric", help="latency, flops or both.")] = "both",
    policy: PolicyFilter = None,
    exits: ExitsFilter = None,
    render: RenderFilter = None,
    device: DeviceFilter = None,
    flops: Flops = "profiler",
    full: FullBudget = None,
    out_dir: OutDir = Path("results") / "plots",
    mode: ModeFilter = DEFAULT_MODE_CHOICE,
    results: Results = None,
) -> None:
    """Pareto curves: success (95% Wilson bars) vs cost for V, A, D alone, joint budgets as stars."""
    from eebench.budget import Budget
    from eebench.plots.pareto import pareto_plot
    from eebench.store import ResultsStore

    with ResultsStore.open(results, create=False) as store:
        paths = pareto_plot(store, benchmark, metric, policy, exits, render,
                            Budget.parse(full) if full else None, device, flops, out_dir, mode=mode.value)
    for path in paths:
        print(path)
