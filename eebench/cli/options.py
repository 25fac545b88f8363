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


def _mode_choices():
    import enum

    from eebench.mode import MODES

    return enum.Enum("ModeChoice", {m.replace("-", "_"): m for m in MODES}, type=str)


# The run mode (eebench.mode) as an enum, so --help lists the choices; commands read `.value`.
ModeChoice = _mode_choices()
DEFAULT_MODE_CHOICE = ModeChoice("exits")
Mode = Annotated[
    ModeChoice,
    typer.Option(
        "--mode",
        help="Run mode: exits (the paper's method), truncate (layer truncation, no exits), "
        "no-kv-synthesis (exits, backbone layers V<i<=A run instead of synthesised).",
    ),
]
ModeFilter = Annotated[
    ModeChoice,
    typer.Option("--mode", help="Only rows of this run mode: exits, truncate or no-kv-synthesis."),
]
HeldOut = Annotated[
    bool,
    typer.Option(
        "--held-out",
        help="Also judge the selection on episodes it did not choose on: each task's seeds split in two, "
        "chosen on one half, reported on the other, both ways.",
    ),
]
Controller = Annotated[
    str | None,
    typer.Option("--controller", help="Choose budgets online: static:V,A,D, task-map:FILE, router, adaptive-steps[:threshold=T], "
                 "consistency-exit[:threshold=T] (see docs/controllers.md)."),
]
