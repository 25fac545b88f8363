"""``eebench sweep SPEC``: a declared experiment (a TOML file or a built-in name), resumable.

    $ eebench sweep --list
    $ eebench sweep paper-metaworld-heatmap --policy smolvla-tiny --dry-run
    $ eebench sweep smoke --policy smolvla-tiny --batch-size 2 --workers 2
    $ eebench sweep my.toml --backend ray --address auto --workers 8 --gpus-per-worker 0.25
    $ eebench sweep my.toml --shard 3/16 --results shard3.sqlite     # one job of an array, no Ray
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app
from eebench.envs.look import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE


class Backend(str, Enum):
    """Where the units run: processes on this machine, or actors of a Ray cluster."""

    local = "local"
    ray = "ray"


def _fmt_seconds(s: float | None) -> str:
    if s is None:
        return "no estimate (the store has no finished eval run to measure seconds per step from)"
    h, rem = divmod(int(round(s)), 3600)
    return f"{h}h{rem // 60:02d}m" if h else f"{rem // 60}m{rem % 60:02d}s"


@app.command("sweep")
def sweep_command(
    spec: Annotated[str | None, typer.Argument(help="A TOML spec file or a built-in name (see --list).")] = None,
    list_specs: Annotated[bool, typer.Option("--list", help="List the built-in specs and exit.")] = False,
    policy: Annotated[
        str | None, typer.Option("--policy", "-p", help="Policy (overrides the spec's).", callback=options.check_policy)
    ] = None,
    exits: options.Exits = None,
    tasks: Annotated[str | None, typer.Option("--tasks", help="Tasks (overrides the spec's).")] = None,
    episodes: Annotated[
        int | None, typer.Option("--episodes", "-n", help="Episodes per task, budget, mode.", min=1)
    ] = None,
    max_steps: Annotated[int | None, typer.Option("--max-steps", help="Cut episodes at K steps.", min=1)] = None,
    render: Annotated[
        options.LookMode | None,
        typer.Option(
            "--render", help="faithful (lerobot's look) or fast (no shadows/MSAA/reflections); overrides the spec's."
        ),
    ] = None,
    image_size: Annotated[int | None, typer.Option("--image-size", help="Camera resolution in pixels.",
                                                   min=MIN_IMAGE_SIZE, max=MAX_IMAGE_SIZE)] = None,
    rename_map: Annotated[
        str | None,
        typer.Option(
            "--rename-map", help="JSON map of observation keys to the policy's, as eval's (overrides the spec's)."
        ),
    ] = None,
    batch_size: Annotated[
        int, typer.Option("--batch-size", help="Episodes stepped together per vector env.", min=1)
    ] = 1,
    workers: Annotated[int, typer.Option("--workers", "-w", help="Local processes or Ray actors.", min=1)] = 1,
    backend: Annotated[
        Backend, typer.Option("--backend", help="This machine's processes, or a Ray cluster.")
    ] = Backend.local,
    address: Annotated[
        str | None, typer.Option("--address", help="Ray cluster: auto or HOST:PORT (default: a local instance).")
    ] = None,
    gpus_per_worker: Annotated[
        float, typer.Option("--gpus-per-worker", help="GPUs per Ray actor (fractions allowed).", min=0)
    ] = 0.0,
    cpus_per_worker: Annotated[float, typer.Option("--cpus-per-worker", help="CPUs per Ray actor.", min=0)] = 1.0,
    block: Annotated[int, typer.Option("--block", help="Episodes per unit of work.", min=1)] = 10,
    shard: Annotated[str | None, typer.Option("--shard", help="K/N: run the K-th of N shares of the units.")] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the units, what the store holds and a time estimate; run nothing.")
    ] = False,
    detect: Annotated[
        float | None,
        typer.Option(
            "--detect",
            help="With --dry-run: the episodes per cell needed to detect "
            "this many percentage points between two budgets (paired, 80% power).",
            min=0.1,
            max=100,
        ),
    ] = None,
    execution: Annotated[
        options.ExecutionChoice | None,
        typer.Option("--execution", help="sync, async or rtc, as eval's (overrides the spec's)."),
    ] = None,
    latency: options.Latency = None,
    latency_scale: Annotated[
        float | None, typer.Option("--latency-scale", help="async/rtc: the latencies times K (overrides the spec's).")
    ] = None,
    control_hz: options.ControlHz = None,
    device: options.Device = "cpu",
    results: options.Results = None,
    as_json: options.Json = False,
) -> None:
    """Run a declared sweep (budgets x modes x tasks x episodes) on this machine or a Ray cluster."""
    from eebench.errors import EEBenchError, Interrupted, signum_of
    from eebench.sweep import spec as specs

    if list_specs:
        _print_list(specs, as_json)
        return
    if spec is None:
        raise EEBenchError("give a sweep spec: a TOML file or a built-in name (`eebench sweep --list`)")
    backend = backend.value
    if address is not None and backend != "ray":
        raise EEBenchError("--address needs --backend ray (add --backend ray, or drop --address for this machine)")
    from eebench.envs.observations import parse_rename_map
    from eebench.sweep.run import SweepRequest, plan_sweep, run_sweep
    from eebench.sweep.units import parse_shard

    if shard is not None:
        parse_shard(shard)
    chosen = specs.resolve(spec).replace(
        policy=policy,
        exits=exits,
        tasks=tasks,
        episodes=episodes,
        max_steps=max_steps,
        look=render.value if render else None,
        image_size=image_size,
        rename_map=parse_rename_map(rename_map) if rename_map else None,
        execution=execution.value if execution else None,
        latency=latency,
        latency_scale=latency_scale,
        control_hz=control_hz,
    )
    req = SweepRequest(
        chosen,
        backend=backend,
        workers=workers,
        batch_size=batch_size,
        block=block,
        shard=shard,
        address=address,
        gpus_per_worker=gpus_per_worker,
        cpus_per_worker=cpus_per_worker,
        device=device,
        results=results,
    )
    if detect is not None and not dry_run:
        raise EEBenchError("--detect sizes a grid before it runs: add --dry-run")
    if dry_run:
        summary = plan_sweep(req).summary()
        if detect is not None:
            from eebench.stats import design_power

            per_cell = max(row["episodes"] for row in summary["by_budget"]) // max(1, summary["tasks"])
            summary["detect"] = design_power(detect / 100, summary["tasks"], per_cell)
        if as_json:
            print(json.dumps(summary))
        else:
            _print_plan(summary)
        return
    try:
        summary = run_sweep(req, show_progress=True)  # progress on stderr: stdout stays one JSON document
    except KeyboardInterrupt as err:
        from eebench.store import resolve_path

        raise Interrupted(
            f"every finished episode is kept in {resolve_path(results)}",
            "run the same command again: it runs only the units not yet stored",
            signum_of(err),
        ) from None
    if as_json:
        print(json.dumps({k: v for k, v in summary.items() if k != "unit_labels"}))
        return
    _print_done(summary)


def _print_list(specs, as_json: bool) -> None:
    rows = [specs.builtin(n) for n in specs.builtin_names()]
    if as_json:
        print(json.dumps([r.as_dict() for r in rows]))
        return
    print("built-in sweep specs (eebench sweep NAME --policy P [--dry-run]):")
    for r in rows:
        budgets = "+".join(r.axes) + (" grid" if r.grid else "") or "full"
        print(f"  {r.name:<26} {r.benchmark:<10} axes {budgets:<6} modes {','.join(r.modes)}")
        print(f"      {r.description}")


def _print_plan(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(stderr=False)
    table = Table(
        title=f"sweep {s['spec']}: {s['policy']} on {s['benchmark']} ({s['render']}), "
        f"{s['tasks']} tasks, exits V {s['vlm_exits']} A {s['expert_exits']}"
    )
    for col, just in (
        ("(V,A,D)", "left"),
        ("mode", "left"),
        ("episodes", "right"),
        ("stored", "right"),
        ("to run", "right"),
    ):
        table.add_column(col, justify=just)
    for row in s["by_budget"]:
        table.add_row(
            "({},{},{})".format(*row["budget"]),
            row["mode"],
            str(row["episodes"]),
            str(row["episodes"] - row["to_run"]),
            str(row["to_run"]),
        )
    console.print(table)
    shard = f" (shard {s['shard']})" if s["shard"] else ""
    print(
        f"{s['units']} units{shard}, {s['episodes']} episodes: {s['stored']} already in the store, "
        f"{s['to_run']} to run in {s['pending_units']} units"
    )
    sps = s["seconds_per_step"]
    est = _fmt_seconds(s["estimate_s"])
    print(f"estimate: {est}" + (f" ({sps * 1000:.1f} ms per env step, measured in the store)" if sps else ""))
    if "detect" in s:
        d = s["detect"]
        print(
            f"power: to detect {100 * d['detect']:g} pp between two budgets needs {d['pairs_needed']} pairs, "
            f"{d['episodes_per_cell_needed']} episodes per task and budget over {d['tasks']} tasks; "
            f"this grid ({d['episodes_per_cell']} per cell) detects {100 * d['detectable_now']:.1f} pp\n"
            f"({d['assumption']})"
        )
    sys.stdout.flush()


def _print_done(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"sweep {s['spec']}: {s['written']} episodes written, {s['stored']} already in {s['store']}")
    for col, just in (("(V,A,D)", "left"), ("mode", "left"), ("episodes", "right"), ("success", "right")):
        table.add_column(col, justify=just)
    for row in s["success"]:
        table.add_row(
            "({},{},{})".format(*row["budget"]), row["mode"], str(row["episodes"]), f"{100 * row['success_rate']:.1f}%"
        )
    Console().print(table)
