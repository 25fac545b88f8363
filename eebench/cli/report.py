"""``eebench report BENCH``: one page with every table and figure the store supports for a policy.

    $ eebench report metaworld --policy smolvla-metaworld -o results/report
    $ chromium results/report/report.html      # self-contained; report.md is its markdown twin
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
    Repeats,
    ScopeOptions,
    scope_options,
)


@app.command("report")
@scope_options("policy", "exits", "render", "device", "flops", "full", "step_limit", "results")
def report_cmd(
    benchmark: BenchArgument,
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for report.html, report.md, each part's JSON and "
                                      "table, and the figures (created if missing).")] = Path("results") / "report",
    options: ScopeOptions = ScopeOptions(),
    folds: Folds = FOLDS_DEFAULT,
    repeats: Repeats = REPEATS_DEFAULT,
) -> None:
    """Summary with paired differences, heatmap, Pareto, truncation, KV ablation, compose, held-out best and
    controllers: each with its command, the runs behind it and its power statement; a part the store
    cannot fill names the command that would fill it."""
    from eebench.analysis.report import build_report, write_report
    from eebench.checks import check_output_dir
    from eebench.errors import on_interrupt
    from eebench.heldout import FoldScheme
    from eebench.outputs import staged_dir
    from eebench.store import ResultsStore

    FoldScheme(folds, repeats)  # bad counts fail before the store is read
    check_output_dir(out, "--out", create=False)
    # written whole into a folder beside --out, moved in at the end: a folder nothing can be written
    # under fails here, before the work, and an error, a full disk or Ctrl-C leaves nothing behind
    with on_interrupt(lambda: ("nothing written", "run the same command again")), \
            staged_dir(out, "the report", "--out") as stage:
        with ResultsStore.open(options.results, create=False) as store:
            report = build_report(store, benchmark, options, stage / "figures", folds, repeats)
        for part in report.parts:  # the parts name their figures where they will be, under --out
            part.doc = _relocated(part.doc, str(stage), str(out))
        files = [out / f.relative_to(stage) for f in write_report(report, stage)]
    filled = [p.spec.key for p in report.parts if not p.missing]
    print(f"wrote {files[0]} and {files[1]}: {len(filled)} of {len(report.parts)} parts filled")
    for part in report.parts:
        if part.missing:
            print(f"  {part.spec.key}: {part.missing}")


def _relocated(doc, old: str, new: str):
    """``doc`` with every string under the folder ``old`` moved under ``new``.

    >>> _relocated({"files": ["/t/.r.x/figures/a.png", "other"]}, "/t/.r.x", "out/report")
    {'files': ['out/report/figures/a.png', 'other']}
    """
    if isinstance(doc, str):
        return new + doc[len(old):] if doc == old or doc.startswith(old + "/") else doc
    if isinstance(doc, dict):
        return {k: _relocated(v, old, new) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_relocated(v, old, new) for v in doc]
    return doc
