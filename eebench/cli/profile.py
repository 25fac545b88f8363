"""``eebench profile``: FLOPs, latency, memory and parameters of budgets beside the full policy.

    $ eebench profile --vad 16,24,3                       # smolvla-libero, CPU
    $ eebench profile --policy smolvla-metaworld --vad 8,8,3 --device meta --json
    $ eebench profile --policy smolvla-tiny --sweep d

Imports only typer and the standard library at module level.
"""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app

SWEEPS = ("v", "a", "d", "grid")


@app.command("profile")
def profile(
    policy: options.Policy = "smolvla-libero",
    vad: options.Vad = None,
    sweep: Annotated[str | None, typer.Option("--sweep", help="Also profile a sweep: v, a, d or grid.")] = None,
    exits: options.Exits = None,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda, cuda:N, or meta (FLOPs only, no compute).")] = "cpu",
    dtype: options.Dtype = "float32",
    repeats: Annotated[int, typer.Option("--repeats", help="Timed calls per budget.")] = 10,
    warmup: Annotated[int, typer.Option("--warmup", help="Untimed calls before timing.")] = 2,
    lang_tokens: Annotated[
        int | None, typer.Option("--lang-tokens", help="Prompt length in tokens (default: the preset's).")
    ] = None,
    mode: options.Mode = options.DEFAULT_MODE_CHOICE,
    no_kv_synthesis: Annotated[
        bool, typer.Option("--no-kv-synthesis", help="Alias of --mode no-kv-synthesis.")
    ] = False,
    results: options.Results = None,
    as_json: options.Json = False,
) -> None:
    """Profile budgets (V, A, D): GFLOPs (paper's profiler convention and complete), latency, memory, parameters."""
    from eebench.errors import EEBenchError

    if sweep is not None and sweep not in SWEEPS:
        raise EEBenchError(f"unknown sweep {sweep!r}: choose {', '.join(SWEEPS)}")
    run_mode = mode.value
    if no_kv_synthesis:
        if run_mode not in ("exits", "no-kv-synthesis"):
            raise EEBenchError(f"--no-kv-synthesis is --mode no-kv-synthesis, which contradicts --mode {run_mode}: give one")
        run_mode = "no-kv-synthesis"

    from eebench.profiling.record import profile_budgets
    from eebench.store import ResultsStore

    store = ResultsStore.open(results)
    run: list[int] = []  # the run starts with the first measured record: bad input leaves no run behind

    def emit(rec):  # each budget is stored as soon as it is measured
        if not run:
            where = rec.machine.get("gpu") or rec.machine.get("processor")
            run.append(store.start_run("profile", policy=policy, device=f"{rec.device} ({where})", extra={"dtype": dtype, "repeats": repeats, "warmup": warmup, "mode": run_mode,
                                                                 "exits": rec.exits, "machine": rec.machine}))
        store.add_profile(run[0], rec.store_record())
        if as_json:
            print(rec.to_json(), flush=True)

    try:
        records = profile_budgets(
            policy, vads=vad, sweep=sweep, exits=exits, device=device, dtype=dtype, repeats=repeats, warmup=warmup,
            lang_tokens=lang_tokens, mode=run_mode, on_record=emit,
        )
    except BaseException:
        if run:
            store.finish_run(run[0], "failed")
        raise
    store.finish_run(run[0], "ok")
    if not as_json:
        print_table(records, str(store.path))


def _fmt(x, spec=".1f", none="-"):
    return none if x is None else format(x, spec)


def print_table(records, out: str | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    first = records[0]
    inp = first.inputs
    title = (
        f"{first.policy} on {first.device} ({first.dtype}); batch 1, cameras {len(inp['cameras'])} at "
        f"{inp['image_size']} px, {inp['lang_tokens']} language tokens, chunk {inp['chunk_size']}; "
        f"exits: {first.exits}; mode {first.mode}"
    )
    table = Table(title=title, title_justify="left")
    for name, justify in [
        ("(V,A,D)", "left"), ("GFLOPs\nprofiler", "right"), ("GFLOPs\ncomplete", "right"), ("analytic", "right"),
        ("ratio", "right"), ("vision", "right"), ("backbone", "right"), ("VLM exit", "right"),
        ("KV synth", "right"), ("denoise\n/step", "right"), ("denoise\nall", "right"),
        ("latency ms\nmedian [p10-p90]", "right"), ("lat.\nratio", "right"), ("vision/prefix/\ndenoise ms", "right"),
        ("params\nadded", "right"),
    ]:
        table.add_column(name, justify=justify)
    for r in records:
        b = r.gflops_breakdown["profiler"]
        lat = r.latency_ms
        lat_s = "-" if lat is None else f"{lat['median']:.1f} [{lat['p10']:.1f}-{lat['p90']:.1f}]"
        ph = r.latency_phases_ms
        ph_s = "-" if not ph else "/".join(f"{ph[k]['median']:.0f}" for k in ("vision", "prefix", "denoising"))
        table.add_row(
            f"({r.vad[0]},{r.vad[1]},{r.vad[2]})" + (" full" if r.is_full else ""),
            f"{r.gflops_profiler:.2f}", f"{r.gflops_full:.2f}", _fmt(r.gflops_analytic, ".2f"),
            f"{r.ratios['flops_profiler']:.3f}", f"{b['vision']:.1f}", f"{b['backbone_layers']:.1f}",
            f"{b['vlm_exit']:.1f}", f"{b['kv_synthesis']:.2f}", f"{b['denoising']['per_step']:.2f}",
            f"{b['denoising']['total']:.1f}", lat_s, _fmt(r.ratios["latency"], ".3f"), ph_s,
            f"{r.params_added['budget_percent']:.2f}%",
        )
    console = Console(file=sys.stdout, width=max(200, Console().width))
    console.print(table)
    console.print(
        "GFLOPs per phase in the profiler convention (torch.profiler with_flops: no SDPA, no conv); "
        "'complete' = FlopCounterMode (matmuls, conv, attention incl. CPU SDPA; no element-wise). "
        + (f"Records stored in {out}." if out else "")
    )


def _dump(records) -> str:  # for tests
    return "\n".join(json.dumps(r.to_dict()) for r in records)
