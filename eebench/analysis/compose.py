"""Joint composition (RQ1, the paper's table "Base and joint configurations").

On each axis (V, A, D: budgets that differ from full in that axis only, plus full itself) pick
one operating point by a stated :data:`Rule`, then compose the three into one joint budget
(V*, A*, D*). Success of a budget is pooled over tasks (the mean over tasks when every task ran
the same episodes); "cheapest" is the lowest cost (GFLOPs by default, else latency), with the
axis value (fewer layers or steps) breaking ties and standing in where a point has no profile.

Rules (:data:`RULES`):

* ``within-full-ci`` (default): the cheapest point whose success is at least the lower end of
  the full budget's 95% Wilson interval (lies within it, or above it);
* ``at-least-full``: the cheapest point whose success is at least the full budget's;
* ``best``: the point with the highest success (ties: the cheapest).

    >>> import pandas as pd
    >>> rates = pd.DataFrame({"V": [16, 8, 4, 16, 16], "A": [16, 16, 16, 8, 16], "D": [10, 10, 10, 10, 3],
    ...                       "n": [20] * 5, "successes": [12, 11, 4, 12, 13]})
    >>> compose_budget(rates, full=(16, 16, 10)).joint
    (8, 8, 3)
    >>> compose_budget(rates, full=(16, 16, 10), rule="best").joint
    (16, 8, 3)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, get_args

from eebench.errors import unknown

if TYPE_CHECKING:
    import pandas as pd

    from eebench.analysis.commands import EvalContext
    from eebench.store import ResultsStore
    from eebench.summary import Scope

Rule = Literal["within-full-ci", "at-least-full", "best"]
RULES: tuple[str, ...] = get_args(Rule)
DEFAULT_RULE: Rule = "within-full-ci"
RULE_TEXT = {
    "within-full-ci": "on each axis, the cheapest point whose success is at least the lower end of the full budget's 95% Wilson interval",
    "at-least-full": "on each axis, the cheapest point whose success is at least the full budget's",
    "best": "on each axis, the point with the highest success (ties: the cheapest)",
}
Cost = Literal["gflops", "latency_ms"]
AXES = ("V", "A", "D")


@dataclass(frozen=True)
class Composition:
    """The chosen point on each axis and the joint budget they compose."""

    rule: str
    points: dict[str, tuple[int, int, int]]  # axis -> chosen budget on that axis
    joint: tuple[int, int, int]

    def to_json(self) -> dict:
        return {"rule": self.rule, "rule_text": RULE_TEXT[self.rule],
                "points": {a: list(b) for a, b in self.points.items()}, "joint": list(self.joint)}


def pooled_rates(episodes: pd.DataFrame) -> pd.DataFrame:
    """(V, A, D, n, successes) per budget, pooled over tasks."""
    g = episodes.groupby(["V", "A", "D"], as_index=False).agg(n=("success", "size"), successes=("success", "sum"))
    g["successes"] = g["successes"].astype(int)
    return g


def compose_budget(
    rates: pd.DataFrame, full, rule: str = DEFAULT_RULE, costs: pd.DataFrame | None = None, cost: str = "gflops"
) -> Composition:
    """Choose a point per axis from pooled ``rates`` (V, A, D, n, successes) and compose them."""
    from eebench.summary import axis_of, wilson_interval

    if rule not in RULES:
        raise unknown("--rule", rule, RULES)
    full = tuple(int(x) for x in full)
    table = rates.copy()
    if costs is not None and not costs.empty and cost in costs:
        table = table.merge(costs[["V", "A", "D", cost]], on=["V", "A", "D"], how="left")
    else:
        table[cost] = math.nan
    table["budget"] = list(zip(table["V"].astype(int), table["A"].astype(int), table["D"].astype(int)))
    table["axis"] = [axis_of(b, full) for b in table["budget"]]
    table["rate"] = table["successes"] / table["n"]
    full_row = table[table["axis"] == "full"]
    if full_row.empty:
        from eebench.errors import EEBenchError

        raise EEBenchError(f"no episodes at the full budget ({full[0]},{full[1]},{full[2]}) to compare against")
    k, n = int(full_row["successes"].iloc[0]), int(full_row["n"].iloc[0])
    full_rate, (full_low, _) = k / n, wilson_interval(k, n)
    points = {}
    for i, axis in enumerate(AXES):
        cands = table[table["axis"].isin([axis, "full"])]

        def cheap(r):
            c = getattr(r, cost)
            return (math.inf if c is None or (isinstance(c, float) and math.isnan(c)) else c, r.budget[i])

        rows = list(cands.itertuples(index=False))
        if rule == "best":
            chosen = min(rows, key=lambda r: (-r.rate, *cheap(r)))
        else:
            floor = full_low if rule == "within-full-ci" else full_rate
            ok = [r for r in rows if r.rate >= floor - 1e-12] or [r for r in rows if r.axis == "full"]
            chosen = min(ok, key=cheap)
        points[axis] = chosen.budget
    joint = (points["V"][0], points["A"][1], points["D"][2])
    return Composition(rule, points, joint)


def budget_figures(episodes: pd.DataFrame, costs: pd.DataFrame | None, budget) -> dict:
    """Success (pooled, Wilson), latency and GFLOPs of one budget."""
    from eebench.summary import wilson_interval

    V, A, D = budget
    rows = episodes[(episodes["V"] == V) & (episodes["A"] == A) & (episodes["D"] == D)]
    k, n = int(rows["success"].sum()), len(rows)
    low, high = wilson_interval(k, n)
    cost = None
    if costs is not None and not costs.empty:
        match = costs[(costs["V"] == V) & (costs["A"] == A) & (costs["D"] == D)]
        cost = match.iloc[0] if len(match) else None
    return {"budget": [V, A, D], "n": n, "successes": k, "success": k / n if n else math.nan, "ci_low": low,
            "ci_high": high, "latency_ms": math.nan if cost is None else float(cost["latency_ms"]),
            "gflops": math.nan if cost is None else float(cost["gflops"])}


def composition_table(episodes: pd.DataFrame, costs: pd.DataFrame | None, full, joint) -> dict:
    """The paper's table: base (full) and joint figures, and the joint's reductions against base."""
    base = budget_figures(episodes, costs, full)
    comp = budget_figures(episodes, costs, joint)

    def reduction(key):
        return (base[key] - comp[key]) / base[key] * 100 if base[key] else math.nan

    return {"base": base, "joint": comp, "delta_success_pp": (comp["success"] - base["success"]) * 100,
            "latency_reduction_pct": reduction("latency_ms"), "gflops_reduction_pct": reduction("gflops")}


def tasks_lacking(episodes: pd.DataFrame, full, budgets) -> dict[tuple[int, int, int], list[str]]:
    """Per budget of ``budgets``: the tasks with fewer of the full budget's episodes (task, seed) at
    that budget than at full, e.g. none at all, or 1 of 6 after an interrupted ``--run`` (only
    budgets lacking some)."""
    full = tuple(int(x) for x in full)
    at = list(zip(episodes["V"].astype(int), episodes["A"].astype(int), episodes["D"].astype(int)))
    seeds: dict[tuple, dict[str, set]] = {}
    for b, task, seed in zip(at, episodes["task"], episodes["seed"]):
        seeds.setdefault(b, {}).setdefault(task, set()).add(int(seed))
    base = seeds.get(full, {})
    lacking = {tuple(b): sorted(t for t, s in base.items() if not s <= seeds.get(tuple(b), {}).get(t, set()))
               for b in budgets}
    return {b: t for b, t in lacking.items() if t}


def evaluate_joint(context, budgets, tasks, results: str | None, show_progress: bool = True, workers: int = 1,
                   batch_size: int = 1) -> dict:
    """Evaluate ``budgets`` (mode ``exits``) on ``tasks`` under the stored episodes' conditions ``context``
    (an :class:`~eebench.analysis.commands.EvalContext`): what ``eebench compose --run`` does."""
    from eebench.evaluate import EvalRequest, evaluate

    look, _, size = context.render.partition("@")
    return evaluate(EvalRequest(policy=context.policy, exits=context.exits, benchmark=context.benchmark,
                                tasks=",".join(tasks), vads=[",".join(map(str, b)) for b in budgets],
                                episodes=context.episodes, seed=context.seed, max_steps=context.max_steps,
                                render=look if look in ("fast", "faithful") else "faithful",
                                image_size=int(size) if size else None, workers=workers, batch_size=batch_size,
                                results=results),
                    show_progress=show_progress)


@dataclass(frozen=True)
class StoreComposition:
    """A composition chosen from the store, with what it was chosen on."""

    scope: Scope  # the exits episodes it was chosen on
    costs: pd.DataFrame  # the profiled cost per budget ("cheapest" reads it)
    context: EvalContext  # how to evaluate more episodes like the scope's
    composition: Composition


def compose_in_store(
    store: ResultsStore, benchmark: str, policy: str | None = None, exits_id: str | None = None,
    render: str | None = None, full=None, rule: str = DEFAULT_RULE, cost: str = "gflops",
    device: str | None = None, flops: str = "profiler", step_limit: int | None = None,
) -> StoreComposition:
    """What ``eebench compose`` chooses: the scope's exits episodes and profiled costs, composed by ``rule``."""
    from eebench.analysis.commands import eval_context
    from eebench.summary import cost_table, load_scope

    scope = load_scope(store, benchmark, policy, exits_id, render, full, step_limit=step_limit)
    costs = cost_table(store, scope, device, flops)
    comp = compose_budget(pooled_rates(scope.episodes), scope.full, rule, costs, cost)
    return StoreComposition(scope, costs, eval_context(store, scope), comp)
