"""``eebench best BENCHMARK``: the best budget per task under a cost cap, and the oracle mean.

    $ eebench best metaworld --max-latency-ms 200 --out results/budget_map.json
    $ eebench best metaworld --held-out                       # 5 folds x 20 repeats
    $ eebench best metaworld --held-out --folds 2 --repeats 1 # the two-fold parity split
    $ eebench eval ... --budget-map results/budget_map.json
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import (
    FOLDS_DEFAULT,
    REPEATS_DEFAULT,
    BenchArgument,
    Folds,
    HeldOut,
    Json,
    Repeats,
    ScopeOptions,
    scope_options,
)


@app.command("best")
@scope_options("policy", "exits", "render", "device", "flops", "full", "mode", "results")
def best_cmd(
    benchmark: BenchArgument,
    max_latency_ms: Annotated[
        float | None, typer.Option("--max-latency-ms", help="Only budgets at most this latency.")
    ] = None,
    max_gflops: Annotated[
        float | None, typer.Option("--max-gflops", help="Only budgets at most this many GFLOPs.")
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Write the task -> budget map JSON file here (for eval --budget-map)."),
    ] = None,
    options: ScopeOptions = ScopeOptions(),
    held_out: HeldOut = False,
    folds: Folds = FOLDS_DEFAULT,
    repeats: Repeats = REPEATS_DEFAULT,
    json_out: Json = False,
) -> None:
    """Best budget per task (ties: cheaper wins) and mean success if each task uses its own best.

    That mean is in-sample (chosen and reported on the same episodes); --held-out also reports it
    on episodes the choice did not see (K folds by seed within each task, over seeded repeats).
    """
    import pandas as pd

    from eebench.budget import Budget
    from eebench.checks import check_output_file
    from eebench.cli.render import plain, print_json, print_table, print_wrapped
    from eebench.heldout import FoldScheme
    from eebench.select import IN_SAMPLE_NOTE, best_document, write_budget_map
    from eebench.stats import POWER_NOTE
    from eebench.store import ResultsStore

    if out is not None:
        check_output_file(out, "--out")
    scheme = FoldScheme(folds, repeats) if held_out else None
    with ResultsStore.open(options.results, create=False) as store:
        doc = plain(best_document(store, benchmark, options, max_latency_ms, max_gflops, scheme))
    if out is not None:
        write_budget_map(out, doc)
    if json_out:
        print_json(doc | ({"written": str(out)} if out else {}))
        return
    print_table(
        pd.DataFrame(doc["rows"]), title=f"best budget per task: {doc['policy']} on {benchmark} ({doc['mode']})"
    )
    caps = ", ".join(f"{k}={v:g}" for k, v in doc["caps"].items()) or "no cost cap"
    skipped = doc["tasks_without_budget"]
    print_wrapped(
        f"mean success: full {Budget(*doc['full'])} {doc['full_mean_success'] * 100:.1f}% -> per-task best "
        f"{doc['oracle_mean_success'] * 100:.1f}% ({caps}; full is best on "
        f"{doc['full_is_best']}/{len(doc['budgets'])} tasks"
        + (f"; no budget fits on {len(skipped)} tasks" if skipped else "")
        + ")"
    )
    print_wrapped(f"per-task best, in-sample ({IN_SAMPLE_NOTE}): {doc['in_sample']['text']}; "
          f"vs full, paired: {_paired_text(doc['in_sample']['vs_full'])}")
    if held_out:
        ho = doc["held_out"]
        print_wrapped(f"per-task best, held-out ({ho['how']}): {ho['text']}; "
                      f"vs full, paired: {_paired_text(ho['vs_full'])}")
        print_wrapped(f"({POWER_NOTE})")
    else:
        print_wrapped("(judge it on episodes it did not choose on with --held-out)")
    if out is not None:
        print(f"wrote {out}")


def _paired_text(doc: dict) -> str:
    """A paired comparison document (``Paired.to_json``) as one phrase."""
    from eebench.stats import Paired

    return Paired(doc["both"], doc["only_first"], doc["only_second"], doc["neither"]).text()
