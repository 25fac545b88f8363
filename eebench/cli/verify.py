"""``eebench verify``: check an exit-enabled policy against stock lerobot.

    $ eebench verify --policy smolvla-tiny
    $ eebench verify --policy ./my_checkpoint --exits ./exits --json
"""

from __future__ import annotations

import json
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app


@app.command()
def verify(
    policy: options.Policy = options.DEFAULT_POLICY,
    exits: options.Exits = None,
    device: options.Device = "cpu",
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of the sample input and noise.", callback=options._seed)
    ] = 0,
    as_json: options.Json = False,
) -> None:
    """Full budget == stock lerobot bit for bit; synthesised K/V == each layer's own; every budget runs."""
    from rich.console import Console
    from rich.table import Table

    from eebench.policies.exited import ExitedPolicy
    from eebench.verify import KV_TOLERANCE
    from eebench.verify import verify as run_verify

    console = Console()  # the verdict on stdout; the spinner on stderr, so piped output stays clean
    with Console(stderr=True).status(f"loading {policy}") as status:
        ep = ExitedPolicy.load(policy, exits=exits, device=device)
        report = run_verify(ep, seed=seed, progress=lambda label: status.update(f"{policy}: {label}"))
    if as_json:
        print(json.dumps(report.to_dict()))
    else:
        mark = {True: "[green]PASS[/green]", False: "[red]FAIL[/red]"}
        table = Table(
            title=f"eebench verify {policy}  (backbone {report.backbone_depth}, expert {report.expert_depth}; "
            f"VLM exits {report.vlm_exits}, expert exits {report.expert_exits})"
        )
        table.add_column("check")
        table.add_column("result", justify="right")
        table.add_column("", justify="center")
        if report.tensors_loaded is None:
            table.add_row("weights: built from the preset (random, seeded)", "-", "")
        else:
            loaded, total = report.tensors_loaded
            table.add_row("weights: tensors loaded from the checkpoint", f"{loaded}/{total}", mark[loaded == total])
        table.add_row(f"(a) full budget {tuple(report.full_budget)} vs lerobot predict_action_chunk, max |diff|",
                      f"{report.full_budget_max_abs_diff:.3g}", mark[report.full_budget_ok])
        worst = max(report.kv_max_abs_diff, key=report.kv_max_abs_diff.get)
        table.add_row(f"(b) K/V synthesis vs layer's own projection, {len(report.kv_max_abs_diff)} layers, "
                      f"max |diff| (layer {worst}; tolerance {KV_TOLERANCE:g})",
                      f"{report.kv_max_abs_diff[worst]:.3g}", mark[report.kv_ok])
        bad = [c for c in report.budgets if not c.ok]
        table.add_row(f"(c) {len(report.budgets)} budgets over the exits: finite actions of shape "
                      f"{report.budgets[0].shape if report.budgets else '-'}",
                      f"{len(report.budgets) - len(bad)}/{len(report.budgets)}", mark[report.budgets_ok])
        fresh = report.shared_vs_fresh_max_abs_diff
        table.add_row(f"    grid run sharing one chunk's work; {', '.join(fresh)} vs fresh runs, max |diff|",
                      f"{max(fresh.values()):.3g}", mark[report.shared_ok])
        console.print(table)
        for c in bad:
            console.print(f"[red]budget {tuple(c.vad)}: shape {c.shape}, finite {c.finite}[/red]")
        loaded = "" if report.tensors_loaded is None else "; {}/{} tensors loaded".format(*report.tensors_loaded)
        console.print(f"{'passed' if report.passed else 'FAILED'} in {report.seconds:.1f} s{loaded}")
    raise typer.Exit(0 if report.passed else 1)
