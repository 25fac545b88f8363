"""What an analysis needs that the store lacks, and the exact command that makes it.

An analysis collects :class:`Gap` s (a mode, budgets, tasks) and raises :func:`missing_error`:
one line naming what is missing and the ``eebench eval`` / ``eebench profile`` command(s) that
make it, under the same conditions as the episodes already stored (policy, exits, look, seeds,
episodes, step limit), so the new rows sit beside the old ones.

    >>> ctx = EvalContext("smolvla-tiny", None, "metaworld", "fast@64", episodes=5, seed=1000, max_steps=30)
    >>> eval_command(ctx, [(4, 8, 10)], "truncate", ["reach-v3"])
    'eebench eval --policy smolvla-tiny --benchmark metaworld --tasks reach-v3 --vad 4,8,10 --mode truncate ...'
    >>> eval_command(ctx, [(4, 8, 10)], "truncate", ["reach-v3"]).split("--mode truncate ")[1]
    '--episodes 5 --seed 1000 --max-steps 30 --render fast --image-size 64'
    >>> profile_command(ctx, [(4, 8, 10)], "no-kv-synthesis", "cpu")
    'eebench profile --policy smolvla-tiny --vad 4,8,10 --mode no-kv-synthesis --device cpu'
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from eebench.errors import EEBenchError

if TYPE_CHECKING:
    from eebench.store import ResultsStore
    from eebench.summary import Scope

Budget3 = tuple[int, int, int]


@dataclass(frozen=True)
class EvalContext:
    """The conditions of a scope's stored episodes, which a new ``eval`` must repeat."""

    policy: str
    exits: str | None  # the --exits directory, None for the policy's own exits
    benchmark: str
    render: str  # stored look label, e.g. "fast@64"
    episodes: int = 10
    seed: int = 1000
    max_steps: int | None = None
    exits_id: str | None = None  # the stored exits identity of those episodes
    results: str | None = None  # the store, where it is not the default one (--results)

    @property
    def exits_unknown(self) -> bool:
        """The episodes ran a trained exits checkpoint whose folder their runs do not name (runs
        written before eebench kept it): a new eval without ``--exits DIR`` would run other exits."""
        return self.exits is None and bool(self.exits_id) and self.exits_id.startswith("exits:")


@dataclass(frozen=True)
class Gap:
    """Episodes (or profiles, ``kind="profile"``) of one mode missing at some budgets."""

    mode: str
    budgets: tuple[Budget3, ...]
    tasks: tuple[str, ...] = ()
    kind: str = "eval"

    def describe(self) -> str:
        budgets = ", ".join(f"({V},{A},{D})" for V, A, D in self.budgets)
        what = "profiles" if self.kind == "profile" else "episodes"
        where = f" on {len(self.tasks)} task{'s' * (len(self.tasks) != 1)}" if self.tasks else ""
        return f"{self.mode} {what} at {budgets}{where}"


def _vads(budgets) -> str:
    return " ".join(f"--vad {V},{A},{D}" for V, A, D in budgets)


def _policy_opts(ctx: EvalContext) -> str:
    opts = f"--policy {shlex.quote(ctx.policy)}"
    if ctx.exits_unknown:
        return opts + " --exits DIR"  # DIR: the folder distil wrote; the store does not say which
    return opts + (f" --exits {shlex.quote(ctx.exits)}" if ctx.exits else "")


def eval_command(ctx: EvalContext, budgets, mode: str, tasks) -> str:
    """The ``eebench eval`` line that evaluates ``budgets`` in ``mode`` on ``tasks`` under ``ctx``."""
    look, _, size = ctx.render.partition("@")
    render = f" --render {look}" + (f" --image-size {size}" if size else "") if look in ("fast", "faithful") else ""
    steps = f" --max-steps {ctx.max_steps}" if ctx.max_steps else ""
    store = f" --results {shlex.quote(ctx.results)}" if ctx.results else ""
    return (
        f"eebench eval {_policy_opts(ctx)} --benchmark {ctx.benchmark} --tasks {','.join(tasks)} {_vads(budgets)} "
        f"--mode {mode} --episodes {ctx.episodes} --seed {ctx.seed}{steps}{render}{store}"
    )


def profile_command(ctx: EvalContext, budgets, mode: str, device: str = "cpu") -> str:
    """The ``eebench profile`` line that profiles ``budgets`` in ``mode``."""
    store = f" --results {shlex.quote(ctx.results)}" if ctx.results else ""
    return f"eebench profile {_policy_opts(ctx)} {_vads(budgets)} --mode {mode} --device {device}{store}"


def missing_error(gaps: list[Gap], ctx: EvalContext, device: str = "cpu") -> EEBenchError:
    """One line: what is missing, then the command(s) that make it."""
    commands = [
        profile_command(ctx, g.budgets, g.mode, device)
        if g.kind == "profile"
        else eval_command(ctx, g.budgets, g.mode, g.tasks)
        for g in gaps
    ]
    return EEBenchError(
        f"the store lacks {'; '.join(g.describe() for g in gaps)} (make them with: {' && '.join(commands)})"
    )


def eval_context(store: ResultsStore, scope: Scope) -> EvalContext:
    """The conditions of ``scope``'s episodes: episodes and first seed per task at the full budget,
    the look, their step limit (the episodes' own, whichever producer wrote them: eval records
    ``max_steps``, sweep ``step_limits``), the ``--exits`` of the eval runs that wrote them, and the
    store where it is not the default."""
    from eebench.store import resolve_path
    ep = scope.episodes
    at_full = ep[ep["budget"] == scope.full] if "budget" in ep else ep
    per_task = at_full.groupby("task")["seed"].nunique()
    episodes = int(per_task.max()) if len(per_task) else 10
    seed = int(at_full["seed"].min()) if len(at_full) else 1000
    runs = store.runs("eval")
    runs = runs[runs["id"].isin(set(ep["run_id"]))]
    extras = [json.loads(x or "{}") for x in runs["extra"]]
    max_steps = {x.get("max_steps") for x in extras} - {None}
    recorded = {x["exits"] for x in extras if x.get("exits")}
    exits = recorded.pop() if len(recorded) == 1 else None
    for command in runs["command"].dropna() if exits is None else []:  # runs written before the path was kept
        words = shlex.split(command)
        for i, w in enumerate(words):
            if w == "--exits" and i + 1 < len(words):
                exits = words[i + 1]
            elif w.startswith("--exits="):
                exits = w.split("=", 1)[1]
    if scope.step_limit:  # the episodes' own limit: a new episode at another limit is another key
        max_steps = {int(scope.step_limit)}
    default = Path(resolve_path(None)).resolve()
    return EvalContext(scope.policy, exits, scope.benchmark, scope.render, episodes, seed,
                       max_steps.pop() if len(max_steps) == 1 else None, exits_id=scope.exits_id,
                       results=None if Path(store.path).resolve() == default else str(store.path))
