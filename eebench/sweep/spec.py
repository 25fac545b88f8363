"""What a sweep evaluates: :class:`SweepSpec`, read from TOML or one of the built-in named specs.

A TOML spec names everything that changes a result (keys not given take the defaults below)::

    name = "reach-quick"
    policy = "smolvla-tiny"
    benchmark = "metaworld"
    tasks = "reach,push"
    axes = ["v", "d"]            # single-axis sweeps from the full budget (or "grid")
    budgets = ["8,8,10"]         # explicit budgets, added to the axes' ones
    steps = [1, 3, 10]           # D values of the d axis / the grid
    modes = ["exits"]
    episodes = 2
    look = "fast"
    image_size = 64
    max_steps = 30
    execution = "async"          # sync (default) | async | rtc (docs/realtime.md)
    latency = "ms:80"            # ms:X | table:FILE | profile[:REF]
    latency_scale = 1.0
    control_hz = 80              # default: the benchmark's control rate

Built-in specs reproduce the paper's grids; their exit depths are the paper's "Training
hyperparameters" table, which each family's adapter declares as fractions of its depth (SmolVLA
quarters: 8/16/24 of 32 layers, 4/8/12 of 16; pi0.5, and pi0 with pi0.5's backbone: 6/9/12/14/16
of 18), so they resolve on any size of policy:

    >>> from eebench.sweep.spec import builtin
    >>> spec = builtin("paper-metaworld-heatmap")
    >>> spec.benchmark, spec.tasks, spec.axes, spec.episodes
    ('metaworld', 'all', ('v', 'a', 'd'), 30)
    >>> paper_exit_depths("smolvla", 32), paper_exit_depths("smolvla", 16), paper_exit_depths("pi05", 18)
    ([8, 16, 24], [4, 8, 12], [6, 9, 12, 14, 16])
    >>> paper_exit_depths("pi0", 18), paper_exit_depths("pi0", 6)
    ([6, 9, 12, 14, 16], [2, 3, 4, 5])
    >>> builtin("paper-metaworld-heatmp")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: unknown sweep spec 'paper-metaworld-heatmp' (did you mean 'paper-metaworld-heatmap'...
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import UnionType
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from eebench.envs.look import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE
from eebench.envs.registry import BENCHMARKS
from eebench.errors import EEBenchError, unknown
from eebench.mode import MODES, Mode

Axis = Literal["v", "a", "d"]
ExitDepths = Literal["attached", "paper"]
LookMode = Literal["faithful", "fast"]

def paper_exit_depths(family: str, depth: int) -> list[int]:
    """The paper's exit depths for a ``family`` policy of ``depth`` layers, as its adapter declares
    them (:meth:`~eebench.policies.adapter.FamilyAdapter.paper_exit_depths`)."""
    from eebench.policies.adapter import adapter_class

    return adapter_class(family).paper_exit_depths(depth)


@dataclass(frozen=True)
class SweepSpec:
    """One declared experiment. Every field that changes a stored result is here."""

    name: str
    """Label of the sweep (shown in progress and stored with its runs)."""
    policy: str | None = None
    """Policy source (preset, hub id, checkpoint directory); ``--policy`` overrides it."""
    exits: str | None = None
    """Exits checkpoint from ``eebench distil``; None: fresh (untrained) exits at ``exit_depths``."""
    benchmark: str = "metaworld"
    """Benchmark the tasks come from (one of :data:`eebench.envs.registry.BENCHMARKS`)."""
    tasks: str = "easy"
    """Tasks, groups (easy, hard, all, ...) or LIBERO suites, comma-separated, as ``eval --tasks``."""
    axes: tuple[Axis, ...] = ()
    """Single-axis sweeps from the full budget: ``v`` over the VLM exits, ``a`` over the expert
    exits, ``d`` over ``steps``; the full budget is always included."""
    grid: bool = False
    """Every combination of V (exits and full), A (exits and full) and D (``steps``)."""
    budgets: tuple[str, ...] = ()
    """Explicit budgets "V,A,D", in addition to the axes' and grid's."""
    steps: tuple[int, ...] = (1, 2, 3, 5, 10)
    """D values for the ``d`` axis and the grid (the policy's default D is always added)."""
    exit_depths: ExitDepths | tuple[int, ...] = "attached"
    """Where the exits are: ``attached`` (those of ``exits``, or the policy's default fresh ones),
    ``paper`` (the paper's table, resolved against the policy's depth), or explicit depths."""
    modes: tuple[Mode, ...] = ("exits",)
    """Run modes: ``exits`` (exit transformers), ``truncate`` (layer truncation, no exit),
    ``no-kv-synthesis`` (exits without the synthesised prefix KV cache)."""
    episodes: int = 10
    """Episodes per task, budget and mode."""
    seed: int = 1000
    """Seed of episode 0 (lerobot-eval's default); episode i uses seed + i."""
    look: LookMode = "faithful"
    """Rendering: ``faithful`` (lerobot's look) or ``fast``."""
    image_size: int | None = None
    """Camera resolution; None: the benchmark's default for the look."""
    max_steps: int | None = None
    """Cut episodes at this many steps; None: lerobot's limit for the task."""
    rename_map: dict[str, str] = dataclasses.field(default_factory=dict)
    """Observation keys to the policy's (as ``eval --rename-map``), e.g. a table
    ``[rename_map]`` with ``"observation.image" = "observation.images.image"``."""
    execution: Literal["sync", "async", "rtc"] = "sync"
    """How chunks meet the world (:mod:`eebench.execution`): ``sync``, or ``async``/``rtc`` with delays."""
    latency: str | None = None
    """``async``/``rtc``: each budget's per-chunk latency, as ``eval --latency`` (``ms:X``,
    ``table:FILE``, ``profile[:REF]``)."""
    latency_scale: float = 1.0
    """``async``/``rtc``: the latencies times this factor."""
    control_hz: float | None = None
    """``async``/``rtc``: the control rate in Hz; None: the benchmark's."""
    description: str = ""
    """One line saying what the sweep reproduces (``--list``)."""

    def __post_init__(self):
        problems = self.problems()
        if problems:
            raise SpecError(f"sweep {self.name!r}", problems)

    def problems(self) -> list[str]:
        """What is wrong with this spec's values, one line each (empty: nothing)."""
        from eebench.budget import Budget
        from eebench.checks import MAX_SEED

        out = [_choice("benchmark", self.benchmark, BENCHMARKS), _choice("look", self.look, get_args(LookMode))]
        out += [_choice("axis", axis, get_args(Axis)) for axis in self.axes]
        out += [_choice("mode", mode, MODES) for mode in self.modes]
        out.append(_execution_problem(self))
        if isinstance(self.exit_depths, str):
            out.append(_choice("exit_depths", self.exit_depths, get_args(ExitDepths)))
        elif not self.exit_depths or any(d < 1 for d in self.exit_depths):
            out.append(f"exit_depths = {list(self.exit_depths)}: give depths of at least 1, \"attached\" or \"paper\"")
        if not self.modes:
            out.append(f"modes is empty (give at least one of {', '.join(MODES)})")
        if not self.tasks.strip():
            out.append("tasks is empty (give tasks or groups, e.g. tasks = \"reach,push\")")
        if self.episodes < 1:
            out.append(f"episodes = {self.episodes}: give at least 1")
        if not 0 <= self.seed <= MAX_SEED:
            out.append(f"seed = {self.seed}: give a seed from 0 to {MAX_SEED}")
        elif self.episodes >= 1 and self.seed + self.episodes - 1 > MAX_SEED:
            out.append(f"seed + episodes - 1 = {self.seed + self.episodes - 1}: episode seeds go up to {MAX_SEED}")
        if self.max_steps is not None and self.max_steps < 1:
            out.append(f"max_steps = {self.max_steps}: give at least 1")
        if self.image_size is not None and not MIN_IMAGE_SIZE <= self.image_size <= MAX_IMAGE_SIZE:
            out.append(f"image_size = {self.image_size}: give {MIN_IMAGE_SIZE}..{MAX_IMAGE_SIZE} pixels")
        if not self.steps or any(d < 1 for d in self.steps):
            out.append(f"steps = {list(self.steps)}: give D values of at least 1")
        for text in self.budgets:
            try:
                b = Budget.parse(text)
            except EEBenchError:
                out.append(f"budgets entry {text!r} is not V,A,D (give three integers, e.g. \"8,8,10\")")
                continue
            if min(b.as_list()) < 1:
                out.append(f"budgets entry {text!r}: V, A and D must each be at least 1")
        return [p for p in out if p]

    def replace(self, **changes: Any) -> SweepSpec:
        """A copy with some fields changed (command-line overrides); None values change nothing."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _execution_problem(spec: SweepSpec) -> str:
    """'' when the spec's execution fields fit together (``eval``'s checks), else their one line."""
    from eebench.request import check_execution_request

    if spec.execution not in ("sync", "async", "rtc"):
        return _choice("execution", spec.execution, ("sync", "async", "rtc"))
    try:
        check_execution_request(spec.execution, spec.latency, spec.latency_scale, spec.control_hz, spec.policy or "")
    except EEBenchError as err:
        return str(err).replace("--execution", "execution").replace("--latency-scale", "latency_scale") \
            .replace("--latency", "latency").replace("--control-hz", "control_hz")
    if spec.execution != "sync" and str(spec.latency).startswith("profile") and len(spec.modes) > 1:
        return ("latency = \"profile\" prices each budget in one mode: give one mode, or latency = \"ms:X\" or "
                "\"table:FILE\"")
    return ""


class SpecError(EEBenchError):
    """A spec's problems, each one line, reported together in one: ``sweep spec F: p1; p2``."""

    def __init__(self, where: str, problems: list[str]):
        super().__init__(f"{where}: {'; '.join(problems)} (fix the spec)")
        self.where, self.problems = where, problems


def _choice(what: str, value: Any, choices: tuple) -> str:
    """'' when ``value`` is one of ``choices``, else the "unknown ..., did you mean" line."""
    return "" if value in choices else str(unknown(f"sweep {what}", str(value), [str(c) for c in choices]))


def _conform(key: str, value: Any, hint: Any) -> tuple[Any, str]:
    """``value`` read from TOML as the field's type ``hint`` (a list as a tuple, a lone item as a
    one-item tuple); the problem is '' when it fits, else one line naming the field."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, UnionType):
        problem = ""
        for arm in (a for a in args if a is not type(None)):
            conformed, problem = _conform(key, value, arm)
            if not problem:
                return conformed, ""
        if len(args) - (type(None) in args) == 1:
            return value, problem
        return value, f"{key} = {_toml(value)}: give {_what(hint)}"
    if origin is tuple:
        items = list(value) if isinstance(value, list) else [value]
        if isinstance(value, list) and not value:
            return value, f"{key} = []: give at least one item, or leave {key} out"
        out = []
        for item in items:
            conformed, problem = _conform(key, item, args[0])
            if problem:
                return value, f"{key} = {_toml(value)}: give {_what(hint)}"
            out.append(conformed)
        return tuple(out), ""
    if origin is dict:
        fits = isinstance(value, dict) and all(isinstance(v, str) for v in value.values())
        return dict(value) if fits else value, "" if fits else f"{key} = {_toml(value)}: give {_what(hint)}"
    if origin is Literal:
        return value, "" if isinstance(value, str) else f"{key} = {_toml(value)}: give {_what(hint)}"
    if hint is float:  # TOML's 2 is an integer, and a fine factor
        fits = isinstance(value, int | float) and not isinstance(value, bool)
        return (float(value) if fits else value), "" if fits else f"{key} = {_toml(value)}: give {_what(hint)}"
    fits = isinstance(value, hint) and not (hint is int and isinstance(value, bool))
    return value, "" if fits else f"{key} = {_toml(value)}: give {_what(hint)}"


def _what(hint: Any) -> str:
    """A field type in words: ``a list of integers``, ``a string``, ``"attached" or "paper"``."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, UnionType):
        return " or ".join(_what(a) for a in args if a is not type(None))
    if origin is tuple:
        return "a list of " + {str: "strings", int: "integers"}.get(args[0], _what(args[0]) + " values")
    if origin is dict:
        return "a table of strings"
    if origin is Literal:
        return " or ".join(f'"{a}"' for a in args)
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}[hint]


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value)


def from_dict(data: dict, name: str, source: str | None = None) -> SweepSpec:
    """A spec from parsed TOML, checked against :class:`SweepSpec`'s field types and ranges; every
    problem (an unknown key answered with "did you mean", a wrong type, a value out of range) is
    reported in one line naming the field and ``source`` (the file)."""
    hints = get_type_hints(SweepSpec)
    values: dict[str, Any] = {"name": name}
    problems = []
    for key, value in data.items():
        if key not in hints:
            problems.append(str(unknown("sweep spec key", key, hints)))
            continue
        if key == "axes" and value in ("grid", ["grid"]):
            key, value = "grid", True
        value, problem = _conform(key, value, hints[key])
        if problem:
            problems.append(problem)
        values[key] = value
    where = f"sweep spec {source or repr(name)}"
    if problems:
        raise SpecError(where, problems)
    try:
        return SweepSpec(**values)
    except SpecError as err:
        raise SpecError(where, err.problems) from None


def load_toml(path: str | Path) -> SweepSpec:
    """Read a TOML spec file (its ``name`` defaults to the file's stem)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise EEBenchError(
            f"sweep spec {path} does not exist (give a TOML file or a name from `eebench sweep --list`)"
        ) from None
    except tomllib.TOMLDecodeError as err:
        raise EEBenchError(f"sweep spec {path} is not valid TOML: {err} (fix the file)") from None
    return from_dict(data, str(data.pop("name", path.stem)), source=str(path))


# --- built-in specs -------------------------------------------------------------------------------

_BUILTINS: dict[str, Callable[[], SweepSpec]] = {}


def register(fn: Callable[[], SweepSpec]) -> Callable[[], SweepSpec]:
    """Register a built-in spec under its ``name``; a second spec with the same name is refused."""
    spec = fn()
    if spec.name in _BUILTINS:
        raise ValueError(f"sweep spec {spec.name!r} is already registered")
    _BUILTINS[spec.name] = fn
    return fn


@register
def _paper_metaworld_heatmap() -> SweepSpec:
    return SweepSpec(
        name="paper-metaworld-heatmap",
        benchmark="metaworld",
        tasks="all",
        axes=("v", "a", "d"),
        exit_depths="paper",
        episodes=30,
        description="Fig. 'Task analysis' heatmap: MT50, one axis at a time, 30 episodes",
    )


@register
def _paper_libero_truncation() -> SweepSpec:
    return SweepSpec(
        name="paper-libero-truncation",
        benchmark="libero",
        tasks="libero_spatial,libero_object,libero_goal,libero_10",
        axes=("v", "a"),
        exit_depths="paper",
        modes=("exits", "truncate"),
        episodes=50,
        description="Fig. 'Early exits vs. layer truncation': LIBERO, V and A axes, both modes",
    )


@register
def _paper_libero_kv() -> SweepSpec:
    return SweepSpec(
        name="paper-libero-kv",
        benchmark="libero",
        tasks="libero_spatial,libero_object,libero_goal,libero_10",
        axes=("v",),
        exit_depths="paper",
        modes=("exits", "no-kv-synthesis"),
        episodes=30,
        # 30 episodes per task as for SmolVLA (300 per suite); pi0.5's table used 40: --episodes 40.
        description="Table 'KV cache synthesis ablation': LIBERO, V axis, synthesis on/off",
    )


@register
def _smoke() -> SweepSpec:
    return SweepSpec(
        name="smoke",
        benchmark="metaworld",
        tasks="reach",
        axes=("v",),
        episodes=2,
        look="fast",
        image_size=64,
        max_steps=20,
        description="A minute on a CPU: reach-v3, V axis, 2 short episodes, fast look",
    )


def builtin_names() -> list[str]:
    return sorted(_BUILTINS)


def builtin(name: str) -> SweepSpec:
    """The built-in spec called ``name``; an unknown name is answered with "did you mean"."""
    if name not in _BUILTINS:
        raise unknown("sweep spec", name, _BUILTINS)
    return _BUILTINS[name]()


def resolve(spec_or_path: str) -> SweepSpec:
    """A built-in name or a TOML file path."""
    if spec_or_path.endswith(".toml") or Path(spec_or_path).is_file():
        return load_toml(spec_or_path)
    return builtin(spec_or_path)
