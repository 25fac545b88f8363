"""The controller interface: what picks the compute budget of the next action chunk.

A controller sees only what a deployed robot knows: the task (its name and the instruction the
policy is given), the current observation (the preprocessed model input) and the chunks so far
(their budgets). It never sees the episode's outcome. For each chunk it may run the policy at one
or several budgets through ``run(budget)`` -- every call of one chunk sees the same flow-matching
noise, and the calls share what they have in common (``ExitedPolicy.chunk``) -- and returns the
actions to execute. Everything it runs is recorded and paid for (what each run computed).

    >>> from eebench.controllers import parse_controller
    >>> c = parse_controller("static:8,8,10")
    >>> c.spec
    'static:vad=8,8,10'
    >>> parse_controller("adaptive-steps:threshold=0.1").params()["threshold"]
    0.1
    >>> parse_controller("adaptive-stepz")  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    eebench.errors.EEBenchError: unknown controller 'adaptive-stepz' (did you mean 'adaptive-steps'?); ...

Specs: ``NAME`` or ``NAME:VALUE`` (the controller's positional parameter, e.g. ``static:8,8,10``,
``task-map:results/budget_map.json``) or ``NAME:KEY=VALUE,KEY=VALUE`` (a value may itself hold
commas: ``static:vad=8,8,10``). Parameters are the controller's dataclass fields; ``spec`` is the
canonical form with every parameter, stored with each episode so different settings never mix.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from eebench.budget import Budget
from eebench.errors import EEBenchError, unknown

if TYPE_CHECKING:
    import torch

# name -> "module:Class"; modules register their class on import (lazy: nothing imports torch here)
BUILTIN: dict[str, str] = {
    "static": "eebench.controllers.static",
    "task-map": "eebench.controllers.task_map",
    "router": "eebench.controllers.router",
    "adaptive-steps": "eebench.controllers.adaptive_steps",
    "consistency-exit": "eebench.controllers.consistency_exit",
}
CONTROLLERS: dict[str, type[Controller]] = {}


def register_controller(name: str) -> Callable[[type[Controller]], type[Controller]]:
    """Class decorator: make a controller available under ``name``; a second ``name`` is refused."""

    def deco(cls: type[Controller]) -> type[Controller]:
        if name in CONTROLLERS and CONTROLLERS[name] is not cls:
            raise ValueError(f"controller {name!r} is already registered by {CONTROLLERS[name].__qualname__}")
        cls.name = name
        CONTROLLERS[name] = cls
        return cls

    return deco


def controller_class(name: str) -> type[Controller]:
    """The class registered under ``name`` (importing its module); "did you mean" otherwise."""
    if name not in CONTROLLERS and name in BUILTIN:
        importlib.import_module(BUILTIN[name])
    if name not in CONTROLLERS:
        raise unknown("controller", name, set(BUILTIN) | set(CONTROLLERS))
    return CONTROLLERS[name]


def controller_names() -> list[str]:
    return sorted(set(BUILTIN) | set(CONTROLLERS))


@dataclass(frozen=True)
class ChunkContext:
    """What a controller may look at when it chooses the budget of one chunk."""

    task: str
    """The task's name in its benchmark (e.g. ``reach-v3``)."""
    instruction: str
    """The language instruction the policy is given for this episode."""
    observation: dict = field(repr=False)
    """The preprocessed model input of this step (images, state, language tokens)."""
    chunk_index: int = 0
    """0 for the episode's first chunk."""
    history: tuple[Budget, ...] = ()
    """The budget whose actions were executed, for each earlier chunk of the episode."""


class Geometry(typing.Protocol):
    """What a controller needs of the policy to resolve its parameters (an ExitedPolicy has it)."""

    full_budget: Budget
    vlm_exits: list[int]
    expert_exits: list[int]

    def budget(self, spec: str | Budget) -> Budget: ...


Runner = Callable[[Budget], "torch.Tensor"]


class Controller(abc.ABC):
    """Chooses and computes each action chunk. Subclasses are frozen dataclasses of their parameters."""

    name: ClassVar[str]
    positional: ClassVar[str | None] = None
    """The parameter a bare ``NAME:VALUE`` spec sets."""
    fitted: ClassVar[bool] = False
    """True when the controller is fitted on stored episodes (then judged only on other episodes)."""
    per_chunk: ClassVar[bool] = False
    """True when the budget can change from chunk to chunk (the observation is looked at)."""

    # --- parameters ---
    @classmethod
    def from_spec(cls, text: str) -> Controller:
        return cls(**_parse_params(cls, text))

    def params(self) -> dict[str, Any]:
        """The parameters, JSON-ready (budgets as [V, A, D])."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self) if f.repr}

    @property
    def spec(self) -> str:
        """Canonical spec with every parameter: what the store records as the episode's controller."""
        parts = [f"{k}={_text(v)}" for k, v in self.identity().items() if v is not None]
        return self.name + (":" + ",".join(parts) if parts else "")

    def identity(self) -> dict[str, Any]:
        """The parameters that change what the controller does (default: all fields)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.repr}

    @property
    def seeds_read(self) -> frozenset:
        """Seeds of the stored episodes a fitted controller read; ``eval`` never scores it on them."""
        return frozenset()

    def bind(self, policy: Geometry, fit: FitSource | None = None) -> Controller:
        """A copy with defaults resolved against the policy (and fitted, for fitted controllers)."""
        return self

    # --- running ---
    def reset(self) -> None:  # noqa: B027  (an optional hook: empty for a controller without state)
        """Called before each episode (controllers keep no state across episodes)."""

    @abc.abstractmethod
    def act(self, ctx: ChunkContext, run: Runner) -> tuple[torch.Tensor, Budget]:
        """Compute one chunk: call ``run(budget)`` as often as needed; return (actions, their budget)."""


class PerTaskController(Controller):
    """A controller that fixes one budget per episode from the task alone (static, task-map, router)."""

    @abc.abstractmethod
    def budget_for(self, task: str, instruction: str) -> Budget: ...

    def act(self, ctx: ChunkContext, run: Runner):
        budget = self.budget_for(ctx.task, ctx.instruction)
        return run(budget), budget


def short_name(spec: str) -> str:
    """A controller spec as a figure or table shows it: the name, its rule when not the default,
    and the mean cost its threshold was calibrated for (``@F``, a fraction of the full budget's),
    else the threshold to three significant figures.

    What a user varies, in a label that fits a table column; the full canonical spec stays in
    the JSON (and under the table).

    >>> short_name("adaptive-steps:threshold=0.15,steps=1-2-10,v=8,a=8")
    'adaptive-steps t=0.15'
    >>> short_name("adaptive-steps:threshold=0.3744922,steps=1-2-10,rule=look-ahead,target=0.3,dataset=d@ab/64")
    'adaptive-steps/look-ahead @0.3'
    >>> short_name("router LOTO")
    'router LOTO'
    """
    name, _, text = spec.partition(":")
    params = dict(p.partition("=")[::2] for p in text.split(",") if p)
    if not params:
        return name
    if "rule" in params:
        name += f"/{params['rule']}"
    if "target" in params:
        return f"{name} @{params['target']}"
    if "threshold" in params:
        return f"{name} t={float(params['threshold']):.3g}"
    key, value = next(iter(params.items()))
    return f"{name} {key}={value}" if value else f"{name} {key}"


def row_label(row: dict) -> str:
    """A row of ``eebench controllers`` as its tables and figure show it: a controller by
    :func:`short_name`, a static budget by its paper label and (V,A,D), a selection by its name.

    >>> row_label({"kind": "static", "name": "static D2 8,8,2", "budget": [8, 8, 2]})
    'D2 (8,8,2)'
    >>> row_label({"kind": "static", "name": "static (6,6,2) 6,6,2", "budget": [6, 6, 2]})
    '(6,6,2)'
    """
    if row["kind"] == "controller":
        return short_name(row["name"])
    if row["kind"] == "static":
        label = row["name"].split(" ")[1]
        budget = "({},{},{})".format(*row["budget"])
        return budget if label == budget else f"{label} {budget}"
    return row["name"]


def rms_difference(a, b) -> float:
    """Root-mean-square difference of two action chunks (normalised action units)."""
    return float(((a - b) ** 2).mean().sqrt())


@dataclass(frozen=True)
class FitSource:
    """Where a fitted controller reads its calibration episodes: one slice of the results store."""

    store: str | None
    """Results store path (None: the default store)."""
    benchmark: str
    policy: str
    exits_id: str
    render: str
    mode: str = "exits"
    """Run mode of the calibration episodes (eebench.mode)."""
    step_limit: int | None = None
    """Step limit of the calibration episodes (None: the largest stored)."""


# --- spec parsing ---------------------------------------------------------------------------


def parse_controller(text: str) -> Controller:
    """A controller from its spec (``adaptive-steps:threshold=0.05``); one-line errors otherwise."""
    name, _, rest = text.strip().partition(":")
    return controller_class(name.strip()).from_spec(rest)


def _parse_params(cls: type[Controller], text: str) -> dict[str, Any]:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.repr}
    raw: dict[str, str] = {}
    key = None
    for token in [t.strip() for t in text.split(",") if t.strip()]:
        k, eq, v = token.partition("=")
        if eq and k.strip() in fields:
            key = k.strip()
            raw[key] = v.strip()
        elif eq:
            raise unknown(f"parameter of controller {cls.name!r}", k.strip(), fields)
        elif key is None:  # the positional value, possibly with commas of its own
            if cls.positional is None:
                raise EEBenchError(
                    f"controller {cls.name!r} takes KEY=VALUE parameters ({', '.join(fields)}), not {token!r}"
                )
            key = cls.positional
            raw[key] = token
        else:
            raw[key] += "," + token
    hints = typing.get_type_hints(cls)
    return {k: _convert(cls.name, k, v, hints[k]) for k, v in raw.items()}


def _convert(controller: str, key: str, value: str, hint: Any) -> Any:
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    target = args[0] if args and typing.get_origin(hint) is not tuple else hint
    try:
        if target is Budget:
            return Budget.parse(value)
        if target is float:
            return float(value)
        if target is int:
            return int(value)
        if typing.get_origin(target) is tuple:
            return tuple(int(x) for x in value.replace("/", "-").split("-") if x)
        return value
    except EEBenchError:
        raise
    except ValueError:
        raise EEBenchError(
            f"controller {controller!r}: {key}={value!r} is not a valid {getattr(target, '__name__', target)}: "
            f"give {key}=<{getattr(target, '__name__', target)}>"
        ) from None


def _jsonable(v: Any) -> Any:
    if isinstance(v, Budget):
        return v.as_list()
    if isinstance(v, tuple):
        return list(v)
    return v


def _text(v: Any) -> str:
    if isinstance(v, Budget):
        return ",".join(map(str, v.as_list()))
    if isinstance(v, tuple):
        return "-".join(map(str, v))
    return str(v)


class AgreementLadder(Controller):
    """Per chunk: walk a ladder of budgets, cheap to dear, and stop where adjacent levels agree.

    Subclasses give ``threshold`` as their first field and :meth:`resolve` (defaults resolved,
    the ladder validated against the policy) and :meth:`ladder`.
    """

    per_chunk = True
    rules: ClassVar[tuple[str, ...]] = ("agreement",)
    """The values of the subclass's ``rule`` field; the first is the default."""

    def identity(self) -> dict[str, Any]:
        # the default rule is what every episode stored before rules existed ran: left out of
        # the spec so those episodes keep their key
        out = super().identity()
        if out.get("rule") == self.rules[0]:
            del out["rule"]
        return out

    def __post_init__(self):  # checked when the spec is parsed, before a model is built
        if self.threshold < 0:
            raise EEBenchError(
                f"{self.name}: threshold={self.threshold} must be >= 0 (e.g. {self.name}:threshold=0.05)"
            )

    def bind(self, policy, fit=None):
        if getattr(self, "rule", self.rules[0]) not in self.rules:
            raise unknown(f"rule of controller {self.name!r}", self.rule, self.rules)
        bound = self.resolve(policy)
        ladder = bound.ladder()
        if len(ladder) < 2 or ladder != sorted(set(ladder)):
            raise EEBenchError(f"{self.name}: {bound.spec} needs at least two increasing levels: "
                               "give a cheaper first and a dearer last level")
        for budget in bound.budgets():
            policy.budget(budget)
        return bound

    @abc.abstractmethod
    def resolve(self, policy: Geometry) -> AgreementLadder: ...

    @abc.abstractmethod
    def ladder(self) -> list[Budget]:
        """The levels compared, cheap to dear."""

    def budgets(self) -> list[Budget]:
        """Every budget :meth:`act` may run, in the order it may run them (default: the ladder)."""
        return self.ladder()

    def act(self, ctx, run):
        return first_agreement(run, self.ladder(), self.threshold)


def first_agreement(run: Runner, ladder: list[Budget], threshold: float):
    """Walk ``ladder`` (cheap to dear); stop at the first budget whose actions agree with the previous one's.

    Agreement: :func:`rms_difference` of the two chunks (same noise) at most ``threshold``. The
    last budget is taken when no pair agrees. Returns (actions, budget).
    """
    previous = run(ladder[0])
    for budget in ladder[1:]:
        actions = run(budget)
        if rms_difference(actions, previous) <= threshold:
            return actions, budget
        previous = actions
    return previous, ladder[-1]
