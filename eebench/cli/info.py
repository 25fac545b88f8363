"""``eebench info``: a policy's depths, attached exits, parameter counts and profiling inputs.

    $ eebench info --policy smolvla-libero
    $ eebench info --policy smolvla-tiny --by-module --depth 2   # fvcore's parameter_count_table
    $ eebench presets
"""

from __future__ import annotations

import json
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app


@app.command()
def info(
    policy: options.Policy = options.DEFAULT_POLICY,
    exits: options.Exits = None,
    as_json: options.Json = False,
    by_module: Annotated[bool, typer.Option(
        "--by-module", help="Also fvcore's parameter_count_table of the policy with its exits (builds it on meta).")
    ] = False,
    depth: Annotated[int, typer.Option("--depth", help="Module levels shown by --by-module.", min=0)] = 3,
) -> None:
    """Depths, exits and parameter counts (base, per exit, added) of a policy, built on the meta device
    once and then answered from the cache under $EEBENCH_HOME (eebench.profiling.cache)."""
    from rich.console import Console
    from rich.table import Table

    from eebench.profiling.cache import describe

    shape = describe(policy, exits)
    counts = shape.parameter_counts()
    full = shape.full_budget
    record = {
        "policy": policy,
        "family": shape.family,
        "backbone_depth": shape.backbone_depth,
        "expert_depth": shape.expert_depth,
        "full_budget": full.as_list(),
        "vlm_exits": shape.vlm_exits,
        "expert_exits": shape.expert_exits,
        "params": shape.params,
    }
    table_text = None
    if by_module:
        from eebench.policies.exited import ExitedPolicy
        from eebench.profiling.modules import parameter_table

        table_text = parameter_table(ExitedPolicy.load(policy, exits=exits, meta=True), depth)
    if as_json:
        print(json.dumps(record if table_text is None else {**record, "parameter_table": table_text}))
        return
    table = Table(
        title=f"{policy} ({shape.family}): backbone {shape.backbone_depth} layers, expert {shape.expert_depth}, "
        f"full budget {full}"
    )
    table.add_column("parameters")
    table.add_column("count", justify="right")
    table.add_row("base policy (frozen)", f"{counts['base'] / 1e6:.1f} M")
    for depth, n in counts["vlm_exits"].items():
        table.add_row(f"VLM exit at V={depth}", f"{n / 1e6:.2f} M")
    for depth, n in counts["expert_exits"].items():
        table.add_row(f"expert exit at A={depth}", f"{n / 1e6:.2f} M")
    table.add_row("all exits", f"{counts['added'] / 1e6:.1f} M (+{counts['added_percent']:.1f}%)")
    Console().print(table)
    if table_text is not None:
        print(table_text)


@app.command()
def presets() -> None:
    """The policies eebench builds locally, with no download."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from eebench.policies.presets import PRESETS

    table = Table(title="presets (real architectures, random weights)", box=box.SIMPLE_HEAD)
    for col in ("name", "family", "description", "VLM exits", "expert exits"):
        # the name is what users copy into --policy: never cut or wrapped; the description wraps
        table.add_column(col, no_wrap=col != "description", overflow="fold")
    for name, p in sorted(PRESETS.items()):
        table.add_row(name, p.family, p.description, ",".join(map(str, p.vlm_exits)) or "-",
                      ",".join(map(str, p.expert_exits)) or "-")
    Console().print(table)
