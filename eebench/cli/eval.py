"""``eebench eval``: per-task success in Meta-World and LIBERO at any (V, A, D).

    $ eebench eval --policy smolvla-tiny --tasks reach-v3,door-open-v3 --vad 8,8,10 --vad 4,6,3 \\
          --episodes 2 --max-steps 30 --render fast
    $ eebench eval --policy ./ckpt --exits ./exits --tasks hard --budget-map results/budget_map.json
    $ eebench eval --policy smolvla-libero-tiny -b metaworld --tasks reach-v3 \\
          --rename-map '{"observation.image": "observation.images.image"}'
    $ eebench eval --policy smolvla-tiny --tasks reach-v3 --controller adaptive-steps:threshold=0.05 --render fast
    $ eebench eval --policy smolvla-tiny --tasks reach-v3 --vad 8,8,10 --execution rtc --latency ms:80 --render fast
"""

from __future__ import annotations

import json
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app
from eebench.envs.look import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE


@app.command("eval")
def eval_command(
    policy: options.Policy = options.DEFAULT_POLICY,
    exits: options.Exits = None,
    benchmark: options.BenchOption = options.BenchmarkName.metaworld,
    tasks: Annotated[
        str, typer.Option("--tasks", help="Tasks, groups (easy, hard, ...) or suites, comma-separated.")
    ] = "easy",
    vad: options.Vad = None,
    budget_map: Annotated[
        str | None, typer.Option("--budget-map", help="Per-task budgets from `eebench best --out`.")
    ] = None,
    controller: options.Controller = None,
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes per task and budget.", min=1)] = 10,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of episode 0 (lerobot-eval's default 1000).", callback=options._seed)
    ] = 1000,
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", help="Cut episodes at K steps (default: lerobot's limits).", min=1)
    ] = None,
    render: options.Look = options.LookMode.faithful,
    image_size: Annotated[
        int | None,
        typer.Option("--image-size", help="Camera resolution in pixels (fast look allows small ones).",
                     min=MIN_IMAGE_SIZE, max=MAX_IMAGE_SIZE),
    ] = None,
    rename_map: Annotated[
        str | None,
        typer.Option(
            "--rename-map",
            help="JSON map of observation keys to the policy's (lerobot-eval's rename_map), "
            """e.g. '{"observation.image": "observation.images.image"}'.""",
        ),
    ] = None,
    workers: options.Workers = 1,
    batch_size: Annotated[
        int,
        typer.Option(
            "--batch-size",
            help="Episodes of a task and budget (or controller) stepped together, one policy call per chunk "
            "for all; under --controller each episode still chooses its own budgets.",
            min=1,
        ),
    ] = 1,
    videos: Annotated[
        int, typer.Option("--videos", help="Save the first K episodes per task and budget as mp4.", min=0)
    ] = 0,
    device: options.Device = "cpu",
    mode: options.Mode = options.DEFAULT_MODE_CHOICE,
    execution: options.Execution = options.ExecutionChoice.sync,
    latency: options.Latency = None,
    latency_scale: options.LatencyScale = 1.0,
    control_hz: options.ControlHz = None,
    results: options.Results = None,
    as_json: options.Json = False,
) -> None:
    """Evaluate budgets per task with lerobot-eval's protocol; every episode goes to the results store."""
    from rich.console import Console
    from rich.table import Table

    from eebench.envs.observations import parse_rename_map
    from eebench.request import EvalRequest

    req = EvalRequest(
        policy=policy,
        benchmark=benchmark.value,
        tasks=tasks,
        vads=list(vad or []),
        budget_map=budget_map,
        controller=controller,
        exits=exits,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        render=render.value,
        image_size=image_size,
        workers=workers,
        batch_size=batch_size,
        videos=videos,
        device=device,
        results=results,
        mode=mode.value,
        rename_map=parse_rename_map(rename_map),
        execution=execution.value,
        latency=latency,
        latency_scale=latency_scale,
        control_hz=control_hz,
    )
    if controller is None:
        from eebench.evaluate import evaluate as run
    else:
        from eebench.controllers.eval import evaluate_controller as run
    summary = run(req, show_progress=True)  # progress goes to stderr, so stdout stays one JSON document
    if as_json:
        print(json.dumps(summary))
        return
    table = Table(title=f"{policy} on {benchmark.value}", caption=(
        f"{summary['render']}; {summary['mode']}; {_execution_caption(summary)}exits {summary['exits_id']}; "
        f"{summary['written']} episodes written, "
        f"{summary['skipped']} already in {summary['store']}"))
    table.add_column("(V,A,D)", no_wrap=True)
    table.add_column("episodes", justify="right")
    table.add_column("success", justify="right")
    for budget, row in summary["success"].items():
        rate = row["success_rate"]
        table.add_row(budget, str(row["episodes"]), "-" if rate is None else f"{100 * rate:.1f}%")
    Console().print(table)
    for line in _announce_videos(summary.get("videos") or []):
        print(line)


def _execution_caption(summary: dict) -> str:
    """``async ms:80 x1 at 80 Hz, s=5; `` for a run with delays (nothing for sync)."""
    ex = summary.get("execution") or {}
    if ex.get("execution", "sync") == "sync":
        return ""
    return (f"{ex['execution']} {ex['latency_given']} x{ex['latency_scale']:g} at {ex['control_hz']:g} Hz, "
            f"s={ex['executed_horizon']}; ")


def _announce_videos(paths: list[str]) -> list[str]:
    """One line per written video, or one line for the folder when there are many."""
    if len(paths) <= 5:
        return [f"wrote {p}" for p in paths]
    from pathlib import Path

    folders = sorted({str(Path(p).parent) for p in paths})
    return [f"wrote {len(paths)} videos under {', '.join(folders)}"]
