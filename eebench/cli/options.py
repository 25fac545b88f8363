"""Options shared by several subcommands, defined once so they read the same everywhere."""

from __future__ import annotations

from typing import Annotated

import typer

Policy = Annotated[
    str,
    typer.Option(
        "--policy",
        "-p",
        help="Preset name (e.g. smolvla-tiny, smolvla-metaworld, smolvla-libero), hub id, or checkpoint directory.",
    ),
]
Exits = Annotated[
    str | None,
    typer.Option("--exits", help="Exits checkpoint directory (from `eebench distil`); default: the policy's untrained exits."),
]
Device = Annotated[str, typer.Option("--device", help="cpu, cuda, or cuda:N.")]
Dtype = Annotated[str, typer.Option("--dtype", help="float32 or bfloat16.")]
Json = Annotated[bool, typer.Option("--json", help="Machine-readable JSON instead of a table.")]
Vad = Annotated[
    list[str] | None,
    typer.Option("--vad", help="Budget V,A,D (repeatable), e.g. --vad 16,24,3."),
]
Results = Annotated[
    str | None,
    typer.Option("--results", envvar="EEBENCH_RESULTS", help="Results store (SQLite); default results/eebench.sqlite."),
]
Controller = Annotated[
    str | None,
    typer.Option("--controller", help="Choose budgets online: static:V,A,D, task-map:FILE, router, adaptive-steps[:threshold=T], "
                 "consistency-exit[:threshold=T] (see docs/controllers.md)."),
]
