"""``eebench realtime BENCH``: success per budget under every execution condition, from the results store.

    $ eebench realtime metaworld                      # table, and results/plots/realtime_metaworld.png/.pdf
    $ eebench realtime metaworld --policy smolvla-tiny --json

Reads the store only; the ``async``/``rtc`` episodes come from ``eebench eval --execution ...``
(docs/realtime.md).
"""

from __future__ import annotations

from pathlib import Path

from eebench.cli.app import app
from eebench.cli.options import BenchArgument, Json, ScopeOptions, scope_options
from eebench.cli.pareto import OutDir


@app.command("realtime")
@scope_options("policy", "exits", "render", "full", "mode", "step_limit", "results")
def realtime_cmd(
    benchmark: BenchArgument,
    options: ScopeOptions = ScopeOptions(),
    out_dir: OutDir = Path("results") / "plots",
    json_out: Json = False,
) -> None:
    """Success per budget and execution condition (sync, async, rtc), paired against sync and the full budget."""
    import pandas as pd

    from eebench.analysis.realtime import realtime_document
    from eebench.checks import check_output_dir
    from eebench.cli.render import print_json, print_table, print_wrapped
    from eebench.plots.style import short_policy_name
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out", create=False)  # before the store is read; created when the figure is saved
    with ResultsStore.open(options.results, create=False) as store:
        doc = realtime_document(store, benchmark, options, out_dir)
    if json_out:
        print_json(doc)
        return
    table = pd.DataFrame(doc["rows"])
    shown = pd.DataFrame({
        "condition": table["condition"],
        "(V,A,D)": ["({},{},{})".format(*b) for b in table["budget"]],
        "success": [f"{100 * r.rate:.1f} [{100 * r.ci_low:.1f}, {100 * r.ci_high:.1f}] ({r.successes}/{r.episodes})"
                    for r in table.itertuples()],
        "d": [f"{d:g}" for d in table["median_delay"]],
        "stale": [f"{100 * s:.0f}%" for s in table["stale_share"]],
        "vs sync (pp)": [_paired(p) for p in table["vs_sync"]],
        "vs full (pp)": [_paired(p) for p in table["vs_full"]],
    })
    print_table(shown, title=f"success in real time: {short_policy_name(doc['policy'])} on {benchmark}",
                columns=["(V,A,D)", "success", "d", "stale", "vs sync (pp)", "vs full (pp)"], heading="condition")
    print_wrapped("success: percent [95% Wilson] (successes/episodes); d: median delay of the chunks after the "
                  "first (control steps); stale: chunks whose d reached the chunk size; vs sync / vs full: paired "
                  "difference on the same (task, seed) against the same budget under sync / the full budget "
                  f"{tuple(doc['full'])} under the same condition, 95% Newcombe interval, McNemar p")
    for path in doc["files"]:
        print(f"wrote {path}")


def _paired(doc: dict | None) -> str:
    if not doc or not doc["pairs"]:
        return "-"
    low, high = doc["ci_low"], doc["ci_high"]
    return f"{100 * doc['difference']:+.0f} [{100 * low:+.0f},{100 * high:+.0f}] p{doc['mcnemar_p']:.2g}"
