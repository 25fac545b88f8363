"""``eebench info``: a policy's depths, attached exits, parameter counts and profiling inputs.

    $ eebench info --policy smolvla-libero
    $ eebench presets
"""

from __future__ import annotations

import json

from eebench.cli import options
from eebench.cli.app import app


@app.command()
def info(
    policy: options.Policy = options.DEFAULT_POLICY,
    exits: options.Exits = None,
    as_json: options.Json = False,
) -> None:
    """Depths, exits and parameter counts (base, per exit, added) of a policy, built on the meta device."""
    from rich.console import Console
    from rich.table import Table

    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load(policy, exits=exits, meta=True)
    counts = ep.parameter_counts()
    record = {
        "policy": policy,
        "family": ep.loaded.family,
        "backbone_depth": ep.backbone_depth,
        "expert_depth": ep.expert_depth,
        "full_budget": ep.full_budget.as_list(),
        "vlm_exits": ep.vlm_exits,
        "expert_exits": ep.expert_exits,
        "params": {
            "base": counts["base"],
            "vlm_exits": {str(k): v for k, v in counts["vlm_exits"].items()},
            "expert_exits": {str(k): v for k, v in counts["expert_exits"].items()},
            "added": counts["added"],
            "added_percent": counts["added_percent"],
        },
    }
    if as_json:
        print(json.dumps(record))
        return
    table = Table(
        title=f"{policy} ({ep.loaded.family}): backbone {ep.backbone_depth} layers, expert {ep.expert_depth}, "
        f"full budget {ep.full_budget}"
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
