"""``eebench profile``: FLOPs, latency, memory and parameters of budgets beside the full policy.

    $ eebench profile --vad 8,8,3                         # smolvla-tiny, CPU
    $ eebench profile --policy smolvla-metaworld --vad 8,8,3 --device meta --json
    $ eebench profile --policy smolvla-tiny --sweep d
    $ eebench profile --policy smolvla-tiny --vad 4,6,3 --by-module --depth 2   # fvcore per module

Imports only typer and the standard library at module level.
"""

from __future__ import annotations

import json
from enum import Enum
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app


class Sweep(str, Enum):
    v = "v"
    a = "a"
    d = "d"
    grid = "grid"


@app.command("profile")
def profile(
    policy: options.Policy = options.DEFAULT_POLICY,
    vad: options.Vad = None,
    sweep: Annotated[
        Sweep | None, typer.Option("--sweep", help="Also profile a sweep along V, A, D, or a grid.")
    ] = None,
    exits: options.Exits = None,
    device: options.DeviceOrMeta = "cpu",
    dtype: options.Dtype = options.DtypeName.float32,
    repeats: Annotated[int, typer.Option("--repeats", help="Timed calls per budget.", min=1)] = 10,
    warmup: Annotated[int, typer.Option("--warmup", help="Untimed calls before timing.", min=0)] = 2,
    lang_tokens: Annotated[
        int | None, typer.Option("--lang-tokens", help="Prompt length in tokens (default: the preset's).", min=1)
    ] = None,
    mode: options.Mode = options.DEFAULT_MODE_CHOICE,
    no_kv_synthesis: Annotated[
        bool, typer.Option("--no-kv-synthesis", help="Alias of --mode no-kv-synthesis.")
    ] = False,
    results: options.Results = None,
    as_json: options.Json = False,
    as_jsonl: Annotated[bool, typer.Option("--jsonl", help="One JSON line per budget as it is measured.")] = False,
    no_cache: Annotated[
        bool,
        typer.Option(
            "--no-cache",
            help="Count FLOPs again instead of answering from the cache under $EEBENCH_HOME (and refresh it).",
        ),
    ] = False,
    by_module: Annotated[
        bool, typer.Option("--by-module", help="Also fvcore's FLOPs and parameters per module of each budget.")
    ] = False,
    depth: Annotated[
        int, typer.Option("--depth", help="Module levels below the call shown by --by-module.", min=0)
    ] = 3,
) -> None:
    """Profile budgets (V, A, D): GFLOPs (the paper's profiler convention, complete, fvcore), latency, memory,
    parameters."""
    from eebench.errors import EEBenchError

    _quiet_native_logs()
    if as_json and as_jsonl:
        raise EEBenchError("give --json (one document) or --jsonl (one line per budget), not both")
    run_mode = mode.value
    if no_kv_synthesis:
        if run_mode not in ("exits", "no-kv-synthesis"):
            raise EEBenchError(
                f"--no-kv-synthesis is --mode no-kv-synthesis, which contradicts --mode {run_mode}: give one"
            )
        run_mode = "no-kv-synthesis"

    from contextlib import ExitStack

    from eebench.errors import on_interrupt
    from eebench.profiling.record import profile_budgets
    from eebench.store import OpenRun, ResultsStore, resolve_path

    resume = "run the same command again: profiling measures every budget anew"
    # The store is opened, and the run started, with the first measured record: a policy, exits or
    # budget refused after the model is built leaves no run and no new store file behind.
    store: ResultsStore | None = None
    run = OpenRun(None)

    def kept() -> str:
        if run.id is None:
            return "nothing measured yet"
        return f"{_count(store, run.id)} measured budgets of run {run.id} kept in {store.path}"

    with on_interrupt(lambda: ("nothing measured yet", resume)), ExitStack() as stack:

        def emit(rec):  # each budget is stored as soon as it is measured
            nonlocal store, run
            if run.id is None:
                store = stack.enter_context(ResultsStore.open(results))
                run = stack.enter_context(store.finishing(None, kept=kept, resume=resume))
                where = rec.machine.get("gpu") or rec.machine.get("processor")
                run.id = store.start_run("profile", policy=policy, policy_revision=_revision(rec.policy_id),
                                         device=f"{rec.device} ({where})",
                                         extra={"dtype": dtype.value, "repeats": repeats, "warmup": warmup,
                                                "mode": run_mode, "exits": rec.exits, "machine": rec.machine})
            store.add_profile(run.id, rec.store_record())
            if as_jsonl:
                print(rec.to_json(), flush=True)

        with _quiet_third_party():
            records = profile_budgets(
                policy, vads=vad, sweep=sweep.value if sweep else None, exits=exits, device=device, dtype=dtype.value,
                repeats=repeats, warmup=warmup, lang_tokens=lang_tokens, mode=run_mode, on_record=emit,
                cache=not no_cache, by_module=depth if by_module else None,
            )
    path = str(resolve_path(results))
    if as_json:
        print(json.dumps({"store": path, "run_id": run.id, "records": [r.to_dict() for r in records]}))
    elif not as_jsonl:
        print_table(records, path)
        if by_module:
            for rec in records:
                print_modules(rec)


def _revision(policy_id: str) -> str | None:
    """The run's ``policy_revision``: the identity, unless it is only the name (no weights were seen)."""
    return None if not policy_id or policy_id.startswith("name:") else policy_id  # name: see store.name_policy_id


def _count(store, run_id: int) -> int:
    df = store.runs("profile")
    row = df[df["id"] == run_id]
    return int(row["n_profiles"].iloc[0]) if len(row) else 0


def _quiet_native_logs() -> None:
    """Before torch loads: no c10 warnings (``Failed to compute flops for op aten::conv2d``) and no
    kineto ``gpuGetDeviceCount failed`` on CPU-only machines; both are known and harmless here."""
    import os

    os.environ.setdefault("TORCH_CPP_LOG_LEVEL", "ERROR")
    os.environ.setdefault("KINETO_LOG_LEVEL", "5")


def _quiet_third_party():
    """Known harmless noise of a profile, silenced: torch's flop counter warns on every conv2d it
    cannot count, and CPU-only machines log ``gpuGetDeviceCount failed`` through NVML."""
    import contextlib
    import warnings

    from eebench.logs import quiet

    @contextlib.contextmanager
    def quieted():
        with warnings.catch_warnings(), quiet(("torch", "lerobot", "transformers")):
            warnings.filterwarnings("ignore", message=".*conv2d.*")
            warnings.filterwarnings("ignore", message=".*gpuGetDeviceCount.*")
            yield

    return quieted()


def _fmt(x, spec=".1f", none="-"):
    return none if x is None else format(x, spec)


def print_table(records, out: str | None = None) -> None:
    """Two tables that fit 80 columns (cost and ratios; GFLOPs and time per phase), cells never cut."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from eebench.cli.render import gflops_text as g

    first = records[0]
    inp = first.inputs
    console = Console()
    console.print(
        f"{first.policy} on {first.device} ({first.dtype}); batch 1, cameras {len(inp['cameras'])} at "
        f"{inp['image_size']} px, {inp['lang_tokens']} language tokens, chunk {inp['chunk_size']}; "
        f"exits: {first.exits}; mode {first.mode}"
    )

    def table(title: str, columns: list[str]) -> Table:
        # the budget never wraps; other cells fold (wrap) rather than end in an ellipsis
        t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD)
        for i, name in enumerate(columns):
            t.add_column(name, justify="left" if i == 0 else "right", overflow="fold", no_wrap=i == 0)
        return t

    cost = table("cost per action chunk (* full budget)",
                 ["(V,A,D)", "GFLOPs\nprofiler", "GFLOPs\ncomplete", "GFLOPs\nfvcore", "GFLOPs\nformula",
                  "FLOP\nratio", "latency\nms", "params\nadded"])
    phases = table("GFLOPs per phase (profiler convention)",
                   ["(V,A,D)", "vision", "backbone", "VLM exit", "KV synth", "denoise\n/step", "denoise\nall"])
    times = table("latency (ms)", ["(V,A,D)", "median", "p10", "p90", "vision", "prefix", "denoise", "ratio"])
    for r in records:
        b = r.gflops_breakdown["profiler"]
        lat = r.latency_ms or {}
        ph = r.latency_phases_ms or {}
        label = f"({r.vad[0]},{r.vad[1]},{r.vad[2]})" + ("*" if r.is_full else "")
        cost.add_row(label, g(r.gflops_profiler), g(r.gflops_full), g(r.gflops_fvcore), g(r.gflops_analytic),
                     f"{r.ratios['flops_profiler']:.3f}", _fmt(lat.get("median")),
                     f"{r.params_added['budget_percent']:.2f}%")
        phases.add_row(label, g(b["vision"]), g(b["backbone_layers"]), g(b["vlm_exit"]), g(b["kv_synthesis"]),
                       g(b["denoising"]["per_step"]), g(b["denoising"]["total"]))
        times.add_row(label, _fmt(lat.get("median")), _fmt(lat.get("p10")), _fmt(lat.get("p90")),
                      *(_fmt((ph.get(k) or {}).get("median")) for k in ("vision", "prefix", "denoising")),
                      _fmt(r.ratios["latency"], ".3f"))
    console.print(cost)
    console.print(phases)
    if any(r.latency_ms for r in records):
        console.print(times)
    console.print(
        "profiler GFLOPs: torch.profiler with_flops (no SDPA, no conv), the paper's convention; "
        "complete: FlopCounterMode (matmuls, conv, attention incl. CPU SDPA; no element-wise); "
        "fvcore: one FLOP per multiply-add (matmuls, norms; no SDPA). FLOP ratio: profiler convention."
        + (f" Records stored in {out}." if out else "")
    )
    console.print(unsupported_note(first.fvcore_unsupported))
    console.print(count_note(records))


def unsupported_note(unsupported: dict) -> str:
    """The operators fvcore counts as 0: by name where another convention counts them, else as a number."""
    from eebench.profiling.modules import COMPUTE_OPS

    compute = sorted(op for op in unsupported if any(word in op for word in COMPUTE_OPS))
    named = ", ".join(f"{op} x{unsupported[op]}" for op in compute)
    rest = len(unsupported) - len(compute)
    return (f"fvcore counts as 0: {named or 'no matmul, attention or convolution'}"
            f"{f' and {rest} element-wise or data operators' if rest else ''} (--json lists each)."
            if unsupported else "fvcore counted every operator of the call.")


def print_modules(rec) -> None:
    """fvcore's module tree of one budget (``--by-module``): FLOPs, share and parameters per module."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    mods = rec.modules
    total = rec.flops_fvcore or 1
    label = f"({rec.vad[0]},{rec.vad[1]},{rec.vad[2]})"
    t = Table(title=f"fvcore FLOPs per module at {label}, {mods['depth']} levels", title_justify="left",
              box=box.SIMPLE_HEAD)
    for i, name in enumerate(("module", "role", "GFLOPs", "share", "params")):
        t.add_column(name, justify="left" if i < 2 else "right", overflow="fold", no_wrap=i != 1)
    skipped: str | None = None  # inside a module that did not run, its parts are not listed
    roles: list[str] = []  # the roles of the row's ancestors: a role is shown where it starts
    for row in mods["rows"]:
        if skipped is not None and row["module"].startswith(skipped + "."):
            continue
        skipped = None if row["run"] else row["module"]
        del roles[row["depth"]:]
        role = "" if row["role"] in roles else row["role"]
        roles.append(row["role"])
        name = row["module"].rsplit(".", 1)[-1]
        t.add_row("  " * row["depth"] + name, role, _small(row["flops"] * 1e-9) if row["run"] else "-",
                  f"{100 * row['flops'] / total:.1f}%", _params(row["params"]))
    Console().print(t)


def _small(gflops: float) -> str:
    return f"{gflops:.3g}" if gflops >= 0.01 or not gflops else f"{gflops:.1e}"


def _params(n: int) -> str:
    return f"{n / 1e6:.2f} M" if n >= 1e5 else f"{n / 1e3:.1f} K" if n else "0"


def count_note(records) -> str:
    """Where the FLOP counts came from, with the cold time of counting them."""
    cached = [r for r in records if r.flops_from == "cache"]
    cold = sum(r.count_s for r in records)
    if not cached:
        return (f"FLOPs of {len(records)} budget(s) counted in {cold:.1f} s (a repeat for a preset or checkpoint "
                "directory answers from the cache under $EEBENCH_HOME).")
    return (
        f"FLOPs of {len(cached)} of {len(records)} budget(s) from the cache under $EEBENCH_HOME (counting them took "
        f"{sum(r.count_s for r in cached):.1f} s when first counted); --no-cache counts again."
    )

