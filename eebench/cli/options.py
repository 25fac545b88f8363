"""Options shared by several subcommands, defined once so they read the same everywhere.

One name per concept: the benchmark is ``--benchmark/-b`` where a command runs or filters one
(eval, results export/import) and the positional ``BENCH`` where a report reads one (summary,
best, pareto, heatmap); every output location is ``--out``; looks are eval's ``faithful``/``fast``
everywhere (reports also take a stored label such as ``fast@64``); process counts are
``--workers/-w``; the default policy is ``smolvla-tiny``. Choices are enums, so ``--help`` lists them.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from enum import Enum
from typing import Annotated, Any

import typer

from eebench.envs.registry import BENCHMARKS

DEFAULT_POLICY = "smolvla-tiny"


# The benchmarks are the registry's (choices in --help): a benchmark module added there appears here.
BenchmarkName = Enum("BenchmarkName", {name: name for name in BENCHMARKS}, type=str)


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


def check_policy(value: str | None) -> str | None:
    """A preset, a checkpoint directory or a hub id, checked before torch is imported."""
    from eebench.policies.load import check_source

    if value is not None:
        check_source(value)
    return value


def _seed(value: int) -> int:
    from eebench.checks import check_seed

    return check_seed(value)


Policy = Annotated[
    str,
    typer.Option(
        "--policy",
        "-p",
        help="Preset name (e.g. smolvla-tiny, smolvla-metaworld, smolvla-libero; `eebench presets`), hub id, or "
            "checkpoint directory.",
        callback=check_policy,
    ),
]
Exits = Annotated[
    str | None,
    typer.Option(
        "--exits", help="Exits checkpoint directory (from `eebench distil`); default: the policy's untrained exits."
    ),
]
Device = Annotated[str, typer.Option("--device", help="cpu, cuda, or cuda:N.", callback=_device)]
DeviceOrMeta = Annotated[
    str, typer.Option("--device", help="cpu, cuda, cuda:N, or meta (FLOPs only, no compute).", callback=_device_or_meta)
]
Dtype = Annotated[DtypeName, typer.Option("--dtype", help="Weights and activations dtype.")]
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
    str, typer.Argument(metavar="BENCH", help=f"Benchmark in the store: {' or '.join(BENCHMARKS)}.", show_default=False)
]
Look = Annotated[
    LookMode, typer.Option("--render", help="faithful (lerobot's look) or fast (no shadows/MSAA/reflections).")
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
        help="Also judge the selection on episodes it did not choose on: each task's seeds dealt into "
        "--folds folds, chosen on all but one and reported on that one, every fold in turn, over --repeats dealings.",
    ),
]
Folds = Annotated[
    int, typer.Option("--folds", help="--held-out: folds per task (seeds dealt in turn; 2: the parity split).")
]
Repeats = Annotated[int, typer.Option("--repeats", help="--held-out: seeded dealings of the seeds averaged "
                                      "(1: the sorted seeds only).")]
FOLDS_DEFAULT, REPEATS_DEFAULT = 5, 20
Controller = Annotated[
    str | None,
    typer.Option(
        "--controller",
        help="Choose budgets online: static:V,A,D, task-map:FILE, router, adaptive-steps[:threshold=T], "
        "consistency-exit[:threshold=T] (see docs/controllers.md).",
    ),
]


class ExecutionChoice(str, Enum):
    """How chunks meet the world (eebench.execution)."""

    sync = "sync"
    async_ = "async"
    rtc = "rtc"


Execution = Annotated[
    ExecutionChoice,
    typer.Option(
        "--execution",
        help="sync (the world waits for every chunk), async (the robot runs the previous chunk's next d actions "
        "while a chunk is computed, then the new one from index d) or rtc (async with lerobot's real-time "
        "chunking guidance); d = ceil(latency x scale x control rate). See docs/realtime.md.",
    ),
]
Latency = Annotated[
    str | None,
    typer.Option(
        "--latency",
        help="async/rtc: each budget's per-chunk latency: ms:X (fixed), table:FILE (JSON {\"V,A,D\": ms}), "
        "profile (the store's measured medians on --device) or profile:REF (their ratios to the full budget "
        "times REF ms).",
    ),
]
LatencyScale = Annotated[
    float, typer.Option("--latency-scale", help="async/rtc: the latencies times K (0.5: hardware twice as fast).")
]
ControlHz = Annotated[
    float | None,
    typer.Option("--control-hz", help="async/rtc: the control rate f in Hz (default: the benchmark's, lerobot's env "
                 "fps: Meta-World 80, LIBERO 20)."),
]


# ---- the store scope: which rows of the results store a report reads ----------------------------

class FlopCount(str, Enum):
    """profiler: torch.profiler's count (the paper's convention); full: FlopCounterMode's complete count;
    fvcore: fvcore's (one FLOP per multiply-add)."""

    profiler = "profiler"
    full = "full"
    fvcore = "fvcore"


PolicyFilter = Annotated[
    str | None, typer.Option("--policy", "-p", help="Only this policy (needed when the store holds several).")
]
ExitsFilter = Annotated[str | None, typer.Option("--exits", help="Exits id (needed when the policy has several).")]
RenderFilter = Annotated[str | None, typer.Option(
    "--render", help="Look of the episodes: faithful or fast (as eval's --render), or a stored label such as fast@64.")]
DeviceFilter = Annotated[str | None, typer.Option("--device", help="Use profile records of this device only.")]
Flops = Annotated[
    FlopCount,
    typer.Option("--flops", help="FLOP count: profiler (the paper's convention), full (complete) or fvcore "
                 "(one per multiply-add)."),
]
FullBudget = Annotated[
    str | None, typer.Option("--full", help="Full budget V,A,D (default: max V, max A, max D seen).")
]
StepLimitFilter = Annotated[
    int | None, typer.Option("--step-limit", help="Episodes of this step limit (default: the largest).", min=1)
]

# name -> (annotation, default), in the order the options are listed in --help
_SCOPE_OPTIONS: dict[str, tuple[Any, Any]] = {
    "policy": (PolicyFilter, None),
    "exits": (ExitsFilter, None),
    "render": (RenderFilter, None),
    "device": (DeviceFilter, None),
    "flops": (Flops, FlopCount.profiler),
    "full": (FullBudget, None),
    "mode": (ModeFilter, DEFAULT_MODE_CHOICE),
    "step_limit": (StepLimitFilter, None),
    "results": (Results, None),
}


# the options as one object, passed whole to summaries, analyses and plots
from eebench.analysis.scope import ScopeOptions  # noqa: E402


def scope_options(*names: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Give a command the store-scope options ``names``; it receives them as one ``options: ScopeOptions``.

    The options stand where the command's ``options`` parameter stands, in the order of
    ``ScopeOptions``'s fields, so each option's name, help and default are written here only::

        @app.command("heatmap")
        @scope_options("policy", "exits", "render", "results")
        def heatmap_cmd(benchmark: BenchArgument, options: ScopeOptions = ScopeOptions()) -> None: ...
    """
    unknown = [n for n in names if n not in _SCOPE_OPTIONS]
    if unknown:
        raise ValueError(f"not store-scope options: {unknown} (choose from {list(_SCOPE_OPTIONS)})")
    chosen = [n for n in _SCOPE_OPTIONS if n in names]

    def decorate(func: Callable[..., Any]) -> Callable[..., Any]:
        signature = inspect.signature(func, eval_str=True)
        params = list(signature.parameters.values())
        at = [p.name for p in params].index("options")
        added = [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=_SCOPE_OPTIONS[n][0],
                                   default=_SCOPE_OPTIONS[n][1]) for n in chosen]

        @functools.wraps(func)
        def command(*args: Any, **kwargs: Any) -> Any:
            values = {n: kwargs.pop(n) for n in chosen}
            values = {n: v.value if isinstance(v, Enum) else v for n, v in values.items()}
            return func(*args, options=ScopeOptions(**values), **kwargs)

        # typer reads the options from the signature; the annotations are resolved already, so
        # typer need not resolve `func`'s string annotations (from __future__) again
        command.__signature__ = signature.replace(parameters=params[:at] + added + params[at + 1:])
        command.__annotations__ = {p.name: p.annotation for p in command.__signature__.parameters.values()}
        return command

    return decorate
