"""The typer application every subcommand module registers on.

Subcommand modules import only typer and the standard library at module level; anything heavy
(torch, lerobot, simulators) is imported inside the command function, so ``eebench --help``
never imports torch.
"""

from __future__ import annotations

import typer

app = typer.Typer(
    name="eebench",
    help="Benchmark and profile (V, A, D) compute budgets of flow-matching VLA policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
