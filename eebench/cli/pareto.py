"""``eebench pareto BENCHMARK``: success rate against latency and FLOPs, one curve per axis.

    $ eebench pareto metaworld --metric both --policy smolvla-metaworld
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import BenchArgument, ScopeOptions, scope_options

OutDir = Annotated[Path, typer.Option("--out", "-o", help="Folder for the PNG and PDF (created if missing).")]


class Metric(str, Enum):
    latency = "latency"
    flops = "flops"
    both = "both"


@app.command("pareto")
@scope_options("policy", "exits", "render", "device", "flops", "full", "mode", "results")
def pareto_cmd(
    benchmark: BenchArgument,
    metric: Annotated[
        Metric, typer.Option("--metric", help="Cost axis: latency, FLOPs, or one figure of each.")
    ] = Metric.both,
    options: ScopeOptions = ScopeOptions(),
    out_dir: OutDir = Path("results") / "plots",
) -> None:
    """Pareto curves: success (95% Wilson bars) vs cost for V, A, D alone, joint budgets as stars."""
    from eebench.checks import check_output_dir
    from eebench.plots.pareto import pareto_plot
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out")
    with ResultsStore.open(options.results, create=False) as store:
        paths = pareto_plot(store, benchmark, metric.value, options, out_dir)
    for path in paths:
        print(f"wrote {path}")
