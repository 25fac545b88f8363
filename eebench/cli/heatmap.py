"""``eebench heatmap BENCHMARK``: success per budget (rows) and task (columns, grouped).

    $ eebench heatmap metaworld --policy smolvla-metaworld
"""

from __future__ import annotations

from pathlib import Path

from eebench.cli.app import app
from eebench.cli.options import DEFAULT_MODE_CHOICE, BenchArgument, ModeFilter, Results
from eebench.cli.pareto import OutDir
from eebench.cli.results import DeviceFilter, ExitsFilter, FullBudget, PolicyFilter, RenderFilter


@app.command("heatmap")
def heatmap_cmd(
    benchmark: BenchArgument,
    policy: PolicyFilter = None,
    exits: ExitsFilter = None,
    render: RenderFilter = None,
    device: DeviceFilter = None,
    full: FullBudget = None,
    out_dir: OutDir = Path("results") / "plots",
    mode: ModeFilter = DEFAULT_MODE_CHOICE,
    results: Results = None,
) -> None:
    """Per-task heatmap: full budget first, tasks grouped by difficulty/suite, best budget boxed."""
    from eebench.budget import Budget
    from eebench.checks import check_output_dir
    from eebench.plots.heatmap import heatmap_plot
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out")
    with ResultsStore.open(results, create=False) as store:
        paths = heatmap_plot(store, benchmark, policy, exits, render, Budget.parse(full) if full else None, device, out_dir,
                             mode=mode.value)
    for path in paths:
        print(f"wrote {path}")
