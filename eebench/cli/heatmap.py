"""``eebench heatmap BENCHMARK``: success per budget (rows) and task (columns, grouped).

    $ eebench heatmap metaworld --policy smolvla-metaworld
"""

from __future__ import annotations

from pathlib import Path

from eebench.cli.app import app
from eebench.cli.options import BenchArgument, ScopeOptions, scope_options
from eebench.cli.pareto import OutDir


@app.command("heatmap")
@scope_options("policy", "exits", "render", "device", "full", "mode", "results")
def heatmap_cmd(
    benchmark: BenchArgument,
    options: ScopeOptions = ScopeOptions(),
    out_dir: OutDir = Path("results") / "plots",
) -> None:
    """Per-task heatmap: full budget first, tasks grouped by difficulty/suite, best budget boxed."""
    from eebench.checks import check_output_dir
    from eebench.plots.heatmap import heatmap_plot
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out")
    with ResultsStore.open(options.results, create=False) as store:
        paths = heatmap_plot(store, benchmark, options, out_dir)
    for path in paths:
        print(f"wrote {path}")
