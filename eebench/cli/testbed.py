"""``eebench testbed``: a small trainable testbed: demos, training, and the whole build.

    $ eebench testbed demos --tasks reach,push --episodes-per-task 50
    $ eebench testbed demos --tasks medium --episodes-per-task 20 --image-size 96 --workers 4
"""

from __future__ import annotations

from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app

testbed_app = typer.Typer(
    name="testbed",
    help="Build a small trainable testbed: scripted-expert demos, training, exits.",
    no_args_is_help=True,
)
app.add_typer(testbed_app, name="testbed")


@testbed_app.command("demos")
def demos(
    tasks: Annotated[
        str,
        typer.Option(
            "--tasks", help="Meta-World tasks and/or groups (easy, medium, hard, very_hard, all), comma-separated."
        ),
    ],
    episodes_per_task: Annotated[
        int, typer.Option("--episodes-per-task", "-n", help="Successful expert episodes to keep per task.")
    ] = 50,
    out: Annotated[
        str, typer.Option("--out", "-o", help="Dataset directory (a LeRobotDataset).")
    ] = "results/testbed/demos",
    image_size: Annotated[
        int | None,
        typer.Option("--image-size", help="Square camera image size in pixels (default: 64 fast, 480 faithful)."),
    ] = None,
    render: options.Look = options.LookMode.fast,
    workers: Annotated[
        int | None,
        typer.Option("--workers", "-w", help="Processes, one task at a time each (default: CPU cores).", min=1),
    ] = None,
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", help="Step limit per expert episode (default lerobot's 500).")
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing dataset at --out.")] = False,
) -> None:
    """Record Meta-World scripted-expert demos (successes only, seeds 0..999) as a local LeRobotDataset."""
    from eebench.checks import check_output_dir
    from eebench.envs.metaworld import Look, resolve_tasks
    from eebench.errors import on_interrupt
    from eebench.testbed.demos import collect_demos

    refs = resolve_tasks(tasks)  # bad names fail here, before any process starts
    check_output_dir(out, "--out", create=False)
    look = Look.parse(render.value, image_size)
    with on_interrupt(lambda: (f"finished tasks' demos kept under {out}",
                               "run the same command again: finished tasks are not recorded twice")):
        info = collect_demos(refs, episodes_per_task, out=out, look=look, workers=workers, max_steps=max_steps,
                             overwrite=overwrite)
    if not info.get("skipped"):
        rate = info["episodes"] / max(info["collect_s"], 1e-9) * 60
        print(
            f"wrote {out}: {info['episodes']} episodes, {info['frames']} frames, {len(info['tasks'])} tasks, "
            f"look {info['look']}; collected in {info['collect_s']:.1f} s ({rate:.1f} episodes/min) while writing "
            f"finished tasks, the rest written in {info['write_s']:.1f} s"
        )


@testbed_app.command("train")
def train(
    dataset: Annotated[
        str, typer.Option("--dataset", help="Demos dataset from `eebench testbed demos`.")
    ] = "results/testbed/demos",
    out: Annotated[str, typer.Option("--out", "-o", help="lerobot-train output directory.")] = "results/testbed/train",
    steps: Annotated[int, typer.Option("--steps", help="Training steps.")] = 2000,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Batch size.")] = 64,
    lr: Annotated[float, typer.Option("--lr", help="Peak learning rate (cosine decay after warm-up).")] = 5e-4,
    warmup: Annotated[int, typer.Option("--warmup", help="Warm-up steps.")] = 200,
    processes: Annotated[int, typer.Option(
        "--processes", help="lerobot-train processes on this machine (torch.distributed.run), each computing "
                            "batch-size / processes samples of every step; the build uses 2 on 2 cores.", min=1)] = 1,
    n_action_steps: Annotated[int, typer.Option(
        "--n-action-steps", help="Actions the policy executes per predicted chunk of 10 (its config's "
                                 "n_action_steps; the build uses 10, the whole chunk).")] = 10,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the last checkpoint in --out.")] = False,
) -> None:
    """Train the smolvla-testbed policy from scratch with lerobot-train; prints the checkpoint directory."""
    from eebench.checks import check_output_dir
    from eebench.errors import on_interrupt
    from eebench.testbed.train import train_policy

    check_output_dir(out, "--out", create=False)

    with on_interrupt(lambda: (f"lerobot-train's last checkpoint kept in {out}",
                               f"continue with `eebench testbed train --out {out} --resume`")):
        checkpoint = train_policy(dataset, out, steps=steps, batch_size=batch_size, lr=lr, warmup=warmup, resume=resume,
                                  processes=processes, n_action_steps=n_action_steps,
                                  threads=1 if processes > 1 else None)
    print(f"checkpoint: {checkpoint}  (use it as --policy {checkpoint})")


@testbed_app.command("build")
def build(
    config: Annotated[
        str,
        typer.Option(
            "--config",
            help="Named configuration: full (the three research questions; 35-50 minutes on 2 CPU cores, "
                 "see docs/testbed.md) or ci.",
        ),
    ] = "full",
    root: Annotated[str, typer.Option("--root", help="Where every stage caches its output.")] = "results/testbed",
    results: options.Results = None,
    out: Annotated[
        str, typer.Option("--out", "-o", help="Folder for the heatmap and Pareto plots (created if missing).")
    ] = "results/plots",
    workers: Annotated[
        int | None, typer.Option("--workers", "-w", help="Processes for demos and evaluation.", min=1)
    ] = None,
) -> None:
    """Demos, training, distillation, profiling, evaluation and plots; each stage cached and resumable."""
    from eebench.checks import check_output_dir
    from eebench.cli.profile import _quiet_native_logs
    from eebench.errors import on_interrupt
    from eebench.testbed.build import build as run_build
    from eebench.testbed.build import get_config, with_overrides

    cfg = with_overrides(get_config(config), workers=workers)
    check_output_dir(out, "--out", create=False)
    check_output_dir(root, "--root", create=False)
    _quiet_native_logs()
    with on_interrupt(lambda: (f"finished stages kept under {root}/{cfg.name}",
                               "run the same command again: every finished stage is skipped")):
        manifest = run_build(cfg, root=root, results=results, plots_dir=out)
    print(f"checkpoint: {manifest['checkpoint']}\nexits: {manifest['exits']}")
    for budget, row in (manifest.get("success") or {}).items():
        print(f"  {budget}: {100 * row['success_rate']:.1f}% over {row['episodes']} episodes")
    for path in manifest["plots"]:
        print(f"wrote {path}")
