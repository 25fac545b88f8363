"""``eebench distil``: train the Exit Transformers of a frozen policy by distillation (paper, "Training").

    $ eebench distil --policy smolvla-metaworld --dataset lerobot/metaworld_mt50 --out runs/mw
    $ eebench distil --out runs/mw --resume            # continue exactly where it stopped
    $ eebench distil --report runs/mw                  # held-out MSE per exit: ET vs layer truncation
"""

from __future__ import annotations

from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app
from eebench.cli.options import Device, Dtype, Json, Results


def _depths(text: str | None, flag: str) -> list[int] | None:
    from eebench.errors import EEBenchError

    if text is None:
        return None
    if text.strip() in ("", "none"):
        return []
    try:
        return sorted({int(p) for p in text.split(",") if p.strip()})
    except ValueError:
        raise EEBenchError(f"{flag} {text!r}: give comma-separated depths, e.g. {flag} 4,8,12") from None


@app.command("distil")
def distil(
    ctx: typer.Context,
    policy: Annotated[
        str | None,
        typer.Option("--policy", "-p", help="Preset, hub id, or lerobot checkpoint directory.",
                     callback=options.check_policy),
    ] = None,
    dataset: Annotated[
        str | None, typer.Option("--dataset", help="LeRobotDataset repo id or local dataset root.")
    ] = None,
    vlm_exits: Annotated[
        str | None,
        typer.Option(
            "--vlm-exits", help="VLM exit depths, e.g. 4,8,12 (default: the preset's; 'none' for no VLM exits)."
        ),
    ] = None,
    expert_exits: Annotated[
        str | None, typer.Option("--expert-exits", help="Expert exit depths, e.g. 4,8,12 (default: the preset's).")
    ] = None,
    steps: Annotated[
        int | None,
        typer.Option("--steps", help="Optimizer steps (default: the paper's Table for the preset, else 25600).", min=1),
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per step (paper: 8).", min=1)] = 8,
    lr: Annotated[float, typer.Option("--lr", help="Peak learning rate (paper: 1e-4).")] = 1e-4,
    warmup: Annotated[
        int | None,
        typer.Option(
            "--warmup", help="Linear warm-up steps, then cosine decay (paper: 1000; 500 for pi0.5 LIBERO).", min=0
        ),
    ] = None,
    out: Annotated[
        str | None, typer.Option("--out", "-o", help="Run directory: checkpoints, log.jsonl, report.json.")
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from checkpoints/last.")] = False,
    device: Device = "cpu",
    dtype: Dtype = options.DtypeName.float32,
    val_frames: Annotated[
        int,
        typer.Option("--val-frames", help="Held-out frames (from held-out episodes) for validation; 0: none.", min=0),
    ] = 256,
    log_every: Annotated[int, typer.Option("--log-every", help="Log losses every N steps.", min=1)] = 10,
    save_every: Annotated[
        int, typer.Option("--save-every", help="Checkpoint every N steps (and at the end).", min=1)
    ] = 1000,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the data order, noise and flow time.", callback=options._seed)
    ] = 0,
    workers: Annotated[
        int,
        typer.Option(
            "--workers", "-w", help="DataLoader worker processes (the data order does not depend on it).", min=0
        ),
    ] = 0,
    report: Annotated[
        str | None, typer.Option("--report", help="Print the report of a finished run directory and exit.")
    ] = None,
    json_out: Json = False,
    results: Results = None,
) -> None:
    """Distil Exit Transformers on a LeRobotDataset; the frozen policy is never updated."""
    import json

    from rich.console import Console

    from eebench.errors import EEBenchError

    console = Console(stderr=True)
    if report is not None:
        from eebench.distil.trainer import read_report, report_table

        rep = read_report(report)
        if json_out:
            print(json.dumps(rep["val"], indent=2))
        else:
            Console().print(report_table(rep))
        return
    if out is None:
        raise EEBenchError("--out is required: give --out DIR, the run directory for checkpoints, log.jsonl and "
                           "report.json")
    if not resume and (policy is None or dataset is None):
        raise EEBenchError("--policy and --dataset are required: give both (or --resume with --out of an earlier run)")

    from eebench.distil.trainer import DistilConfig, record_to_store, report_table, train

    cfg = DistilConfig(
        policy=policy, dataset=dataset, out=out, vlm_exits=_depths(vlm_exits, "--vlm-exits"),
        expert_exits=_depths(expert_exits, "--expert-exits"), steps=steps, batch_size=batch_size, lr=lr,
        warmup=warmup, seed=seed, val_frames=val_frames, log_every=log_every, save_every=save_every,
        device=device, dtype=dtype.value, num_workers=workers,
    )
    if resume:
        # Only what was given explicitly is checked against the saved run; the rest comes from it.
        cfg = _explicit_only(cfg, ctx)
    from eebench.checks import check_output_dir
    from eebench.errors import on_interrupt

    check_output_dir(out, "--out", create=False)
    from contextlib import ExitStack

    from eebench.store import ResultsStore

    opened: dict = {}

    def start(stack: ExitStack, cfg) -> None:  # once the policy and data are loaded: the run goes in the store
        store = stack.enter_context(ResultsStore.open(results))
        run = store.start_run("distil", policy=cfg.policy, device=cfg.device,
                              extra={"dataset": cfg.dataset, "out": out, "steps": cfg.steps})
        stack.enter_context(store.finishing(run))  # ok, failed, or interrupted (Ctrl-C, SIGTERM)
        opened.update(store=store, run=run)

    try:
        with on_interrupt(lambda: _kept(out)), ExitStack() as stack:
            rep = train(cfg, resume=resume, console=console, on_start=lambda c: start(stack, c))
            record_to_store(rep, store=opened["store"], run=opened["run"])
    except Exception as err:  # a checkpoint or log the disk had no room for: say what is kept
        from eebench.outputs import disk_full_error, is_disk_full

        if isinstance(err, EEBenchError) or not is_disk_full(err):
            raise
        kept, resume_how = _kept(out)
        raise disk_full_error("the distillation run", out, fix=f"{kept}; free some space there, then {resume_how}"
                              ) from None
    if json_out:
        print(json.dumps(rep, indent=2))
    else:
        Console().print(report_table(rep))
        print(f"wrote {out}/report.json, {out}/log.jsonl and exits in {out}/checkpoints/last")


def _kept(out: str) -> tuple[str, str]:
    """What an interrupted distillation left in its run directory, and how to go on."""
    from pathlib import Path

    from eebench.distil.trainer import checkpoints_dir

    last = checkpoints_dir(Path(out)) / "last"
    if not last.exists():
        return f"no checkpoint yet in {out}", "run the same command again: it starts over"
    return (f"checkpoint {last.resolve().name} kept in {last}",
            f"run the same command again, or `eebench distil --out {out} --resume`: it continues from there")


def _explicit_only(cfg, ctx):
    """For --resume: keep only the options the user set on the command line (None elsewhere), so
    the rest come from the saved run."""
    params = {"policy": "policy", "dataset": "dataset", "vlm_exits": "vlm_exits", "expert_exits": "expert_exits",
              "steps": "steps", "batch_size": "batch_size", "lr": "lr", "warmup": "warmup", "seed": "seed",
              "val_frames": "val_frames", "dtype": "dtype", "log_every": "log_every", "save_every": "save_every",
              "device": "device", "num_workers": "workers"}
    for name, param in params.items():
        source = ctx.get_parameter_source(param)
        if source is None or getattr(source, "name", str(source)) != "COMMANDLINE":
            setattr(cfg, name, None)
    return cfg
