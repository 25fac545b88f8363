"""Options shared by several subcommands, defined once so they read the same everywhere.

One name per concept: the benchmark is ``--benchmark/-b`` where a command runs or filters one
(eval, results export/import) and the positional ``BENCH`` where a report reads one (summary,
best, pareto, heatmap); every output location is ``--out``; looks are eval's ``faithful``/``fast``
everywhere (reports also take a stored label such as ``fast@64``); process counts are
``--workers/-w``; the default policy is ``smolvla-tiny``. Choices are enums, so ``--help`` lists them.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated

import typer

DEFAULT_POLICY = "smolvla-tiny"


class BenchmarkName(str, Enum):
    metaworld = "metaworld"
    libero = "libero"


class LookMode(str, Enum):
    """The simulator's look: lerobot's own (faithful) or no shadows/MSAA/reflections (fast)."""

    faithful = "faithful"
    fast = "fast"


class DtypeName(str, Enum):
    float32 = "float32"
    bfloat16 = "bfloat16"


def _device(value: str) -> str:
    from eebench.checks import check_device

    return check_device(value)


def _device_or_meta(value: str) -> str:
    from eebench.checks import check_device

    return check_device(value, allow_meta=True)


def _results(ctx: typer.Context, param: typer.CallbackParam, value: str | None) -> str | None:
    from eebench.checks import check_results_path

    source = ctx.get_parameter_source(param.name)
    check_results_path(value, from_env=getattr(source, "name", "") == "ENVIRONMENT")
    return value


def _seed(value: int) -> int:
    from eebench.checks import check_seed

    return check_seed(value)


Policy = Annotated[
    str,
    typer.Option(
        "--policy",
        "-p",
        help="Preset name (e.g. smolvla-tiny, smolvla-metaworld, smolvla-libero; `eebench presets`), hub id, or checkpoint directory.",
    ),
]
Exits = Annotated[
    str | None,
    typer.Option("--exits", help="Exits checkpoint directory (from `eebench distil`); default: the policy's untrained exits."),
]
Device = Annotated[str, typer.Option("--device", help="cpu, cuda, or cuda:N.", callback=_device)]
DeviceOrMeta = Annotated[
    str, typer.Option("--device", help="cpu, cuda, cuda:N, or meta (FLOPs only, no compute).", callback=_device_or_meta)
]
Dtype = Annotated[DtypeName, typer.Option("--dtype", help="Weights and activations dtype.")]
Seed = Annotated[int, typer.Option("--seed", help="Seed (0 to 2**32-1).", callback=_seed)]
Json = Annotated[bool, typer.Option("--json", help="One machine-readable JSON document instead of a table.")]
Vad = Annotated[
    list[str] | None,
    typer.Option("--vad", help="Budget V,A,D (repeatable), e.g. --vad 16,24,3."),
]
Results = Annotated[
    str | None,
    typer.Option("--results", envvar="EEBENCH_RESULTS", callback=_results,
                 help="Results store (SQLite); default results/eebench.sqlite."),
]
Workers = Annotated[int, typer.Option("--workers", "-w", help="Worker processes.", min=1)]
BenchOption = Annotated[BenchmarkName, typer.Option("--benchmark", "-b", help="The benchmark.")]
BenchArgument = Annotated[
    str, typer.Argument(metavar="BENCH", help="Benchmark in the store: metaworld or libero.", show_default=False)
]
Look = Annotated[LookMode, typer.Option("--render", help="faithful (lerobot's look) or fast (no shadows/MSAA/reflections).")]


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
