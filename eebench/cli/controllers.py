"""``eebench controllers BENCHMARK``: compute controllers side by side, judged on held-out episodes;
``eebench controllers calibrate SPEC``: a controller's threshold from a dataset's frames.

    $ eebench controllers metaworld
    $ eebench controllers metaworld --json > results/controllers.json
    $ eebench controllers calibrate adaptive-steps --policy CKPT --exits EXITS --dataset DEMOS --target-cost 0.5

Rows: every static budget, the best single static budget and the per-task oracle (in-sample and
held-out), the router (held-out and leave-one-task-out), and every controller evaluated with
``eebench eval --controller``. See docs/controllers.md for how each is judged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from eebench.cli.app import app
from eebench.cli.options import (
    FOLDS_DEFAULT,
    REPEATS_DEFAULT,
    BenchArgument,
    Folds,
    Json,
    Repeats,
    ScopeOptions,
    check_policy,
    scope_options,
)
from eebench.cli.pareto import OutDir


class _BenchmarkOrCommand(TyperGroup):
    """``controllers BENCH ...`` is the comparison; ``controllers calibrate ...`` a subcommand."""

    def parse_args(self, ctx, args):
        if args and not args[0].startswith("-") and args[0] not in self.commands:
            args = ["compare", *args]
        return super().parse_args(ctx, args)


controllers_app = typer.Typer(cls=_BenchmarkOrCommand, no_args_is_help=True,
                              help="Controllers against the static budgets (BENCH), or calibrate one's threshold.")
app.add_typer(controllers_app, name="controllers")


@controllers_app.command("compare", hidden=True)
@scope_options("policy", "exits", "render", "device", "flops", "mode", "step_limit", "results")
def controllers_cmd(
    benchmark: BenchArgument,
    options: ScopeOptions = ScopeOptions(),
    k: Annotated[int, typer.Option("--k", help="Router: neighbours whose success is averaged.", min=1)] = 1,
    folds: Folds = FOLDS_DEFAULT,
    repeats: Repeats = REPEATS_DEFAULT,
    plot: Annotated[bool, typer.Option("--plot/--no-plot", help="Also draw the Pareto figure (PNG, PDF).")] = True,
    out_dir: OutDir = Path("results") / "plots",
    json_out: Json = False,
) -> None:
    """Success (95% Wilson) and cost per chunk of controllers against the static budgets."""
    import textwrap

    import pandas as pd

    from eebench.checks import check_output_dir
    from eebench.cli.render import gflops_text, print_json, print_table
    from eebench.controllers.base import row_label
    from eebench.controllers.compare import compare
    from eebench.heldout import FoldScheme
    from eebench.plots.controllers import controllers_plot
    from eebench.plots.style import short_policy_name
    from eebench.store import ResultsStore

    scheme = FoldScheme(folds, repeats)
    if plot:
        check_output_dir(out_dir, "--out", create=False)  # before the store is read; created when the figure is saved
    with ResultsStore.open(options.results, create=False) as store:
        doc = compare(store, benchmark, options, k, scheme)
    paths = controllers_plot(doc, out_dir) if plot else []
    if json_out:
        print_json(doc | {"figures": [str(p) for p in paths]})
        return
    short = {"no selection": "-", "leave-one-task-out": "LOTO", "leave-one-instruction-out": "LOIO",
             "training-free": "free"}
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}"  # noqa: E731
    paired = lambda r: r.get("vs_best_static") or {}  # noqa: E731

    def delta(r) -> str:
        d = paired(r)
        if d.get("difference") is None:
            return "-"
        return f"{100 * d['difference']:+.0f} [{100 * d['ci_low']:+.0f},{100 * d['ci_high']:+.0f}]"

    labels = [row_label(r) for r in doc["rows"]]
    success = pd.DataFrame([
        {"name": label, "judged": short.get(r["judged"], r["judged"]), "n": r["episodes"],
         "SR % [95%]": "-" if r["rate"] is None else f"{100 * r['rate']:.1f} [{pct(r['ci_low'])},{pct(r['ci_high'])}]",
         "Δ pp [95%]": delta(r), "det": pct(paired(r).get("detectable"))}
        for label, r in zip(labels, doc["rows"])])
    cost = pd.DataFrame([
        {"name": label, "judged": short.get(r["judged"], r["judged"]), "GFLOPs": r["gflops_per_chunk"],
         "naive": gflops_text(r.get("gflops_naive_per_chunk")),
         "ms": r["latency_ms_per_chunk"],
         # no space inside a pair: a long list wraps between budgets, never inside one
         "executed at": " ".join(f"{b}:{100 * x:.0f}%" for b, x in sorted(r.get("executed", {}).items(),
                                                                          key=lambda kv: -kv[1])) or "-"}
        for label, r in zip(labels, doc["rows"])])
    title = f"controllers: {short_policy_name(doc['policy'])} on {benchmark} ({doc['render']})"
    sizes = set(success["n"])
    if len(sizes) == 1:  # one n for every row: said once below, its column's width goes to the names
        success = success.drop(columns="n")
    print_table(success, title=title)
    print(textwrap.fill((f"n: {sizes.pop()} episodes every row; " if len(sizes) == 1 else "")
          + f"held-out: {scheme.text()}; LOTO/LOIO: router fitted without the task scored "
          "(LOIO: nor the tasks sharing its instruction); in-sample: chosen on the episodes shown; "
          "free: training-free controller; "
          f"Δ: success minus {doc['reference'] or 'the held-out best static budget'}, paired per (task, seed); "
          "det: the smallest Δ these pairs detect at 80% power (two-sided 5%)", 80))
    if doc["instruction_groups"]:
        print("tasks sharing an instruction, left out together: "
              + "; ".join(", ".join(g) for g in doc["instruction_groups"]))
    print()
    print_table(cost, title="cost per action chunk")
    print(textwrap.fill("GFLOPs, ms: mean per action chunk, every row (episodes weighed by their chunks); "
          "a controller pays what its runs computed, sharing one chunk's work, plus its own time; "
          "naive: had every run been computed from scratch; executed at: where its chunks stopped", 80))
    for label, r in zip(labels, doc["rows"]):
        if r["kind"] == "controller":  # the canonical spec, to copy into `eval --controller`
            print(f"{label} = {r['name']}")
    for p in paths:
        print(f"wrote {p}")


@controllers_app.command("calibrate")
def calibrate_cmd(
    spec: Annotated[
        str, typer.Argument(help="Controller spec: adaptive-steps or consistency-exit (its threshold is chosen).")
    ],
    dataset: Annotated[
        Path, typer.Option("--dataset", help="A local LeRobotDataset directory; its held-out frames are used.")
    ],
    target_cost: Annotated[
        float, typer.Option("--target-cost", help="Mean cost per chunk, as a fraction of the full budget's.")
    ],
    policy: Annotated[
        str, typer.Option("--policy", help="Preset, hub id or checkpoint directory.", callback=check_policy)
    ] = "smolvla-tiny",
    exits: Annotated[str | None, typer.Option("--exits", help="Exits checkpoint directory.")] = None,
    frames: Annotated[int, typer.Option("--frames", help="Held-out frames to calibrate on (evenly spaced).")] = 64,
    mode: Annotated[str, typer.Option("--mode", help="Run mode: exits, truncate or no-kv-synthesis.")] = "exits",
    device: Annotated[str, typer.Option("--device", help="cpu or cuda.")] = "cpu",
    json_out: Json = False,
) -> None:
    """Choose a controller's threshold so its mean cost per chunk on a dataset's frames is F of the full budget's."""
    from eebench.cli.profile import _quiet_native_logs, _quiet_third_party
    from eebench.cli.render import print_json
    from eebench.controllers.calibrate import calibrate

    _quiet_native_logs()  # calibrate prices budgets as `eebench profile` does: the same known noise, silenced
    with _quiet_third_party():
        doc = calibrate(
            spec,
            str(dataset),
            target_cost,
            frames=frames,
            policy=policy,
            exits=exits,
            device=device,
            mode=mode,
            show_progress=not json_out,
        )
    if json_out:
        print_json(doc)
        return
    print(
        f"threshold {doc['threshold']:.6g}: mean cost {100 * doc['achieved_cost']:.1f}% of the full budget "
        f"(target {100 * target_cost:.0f}%; reachable {100 * doc['cost_floor']:.1f}%-{100 * doc['cost_ceiling']:.1f}%) "
        f"on {doc['frames']} held-out frames of {doc['dataset']}"
    )
    print(doc["spec"])
