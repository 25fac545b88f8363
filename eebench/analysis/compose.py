"""Joint composition (RQ1, the paper's table "Base and joint configurations").

On each axis (V, A, D: budgets that differ from full in that axis only, plus full itself) pick
one operating point by a stated :data:`Rule`, then compose the three into one joint budget
(V*, A*, D*). Success of a budget is pooled over tasks (the mean over tasks when every task ran
the same episodes); "cheapest" is the lowest cost (GFLOPs by default, else latency), with the
axis value (fewer layers or steps) breaking ties and standing in where a point has no profile.

Rules (:data:`RULES`):

* ``paired-non-inferior`` (the command's default, :data:`DEFAULT_RULE`): the cheapest point shown
  non-inferior to the full budget on the same (task, seed) episodes: the lower end of the paired
  95% interval of its success minus full's (Newcombe, :mod:`eebench.stats`) is at least
  ``-margin`` (:data:`DEFAULT_MARGIN`, 5 percentage points); none shown: the full budget;
* ``within-full-ci`` (the rule before paired comparisons): the cheapest point whose success is at
  least the lower end of the full budget's 95% Wilson interval (lies within it, or above it);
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
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal, get_args

from eebench.errors import unknown

if TYPE_CHECKING:
    import pandas as pd

    from eebench.analysis.commands import EvalContext
    from eebench.store import ResultsStore
    from eebench.summary import Scope

Rule = Literal["paired-non-inferior", "within-full-ci", "at-least-full", "best"]
RULES: tuple[str, ...] = get_args(Rule)
DEFAULT_RULE: Rule = "paired-non-inferior"
DEFAULT_MARGIN = 0.05  # non-inferiority margin: 5 percentage points of success
RULE_TEXT = {
    "paired-non-inferior": "on each axis, the cheapest point whose paired 95% interval of success minus full's, "
    "on the same (task, seed) episodes, has its lower end at least -margin",
    "within-full-ci": "on each axis, the cheapest point whose success is at least the lower end of the full "
                      "budget's 95% Wilson interval",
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
    margin: float | None = None  # the paired rule's non-inferiority margin

    def to_json(self) -> dict:
        text = (
            RULE_TEXT[self.rule].replace("-margin", f"-{self.margin * 100:g} pp")
            if self.margin is not None
            else RULE_TEXT[self.rule]
        )
        return {"rule": self.rule, "rule_text": text, "margin": self.margin,
                "points": {a: list(b) for a, b in self.points.items()}, "joint": list(self.joint)}


def paired_to_full(episodes: pd.DataFrame, budget, full, table: pd.DataFrame | None = None):
    """``budget`` against ``full`` on the (task, seed) episodes both ran (:class:`eebench.stats.Paired`);
    ``table``: :func:`outcome_table` of ``episodes``, when already made."""
    from eebench.stats import Paired

    table = outcome_table(episodes) if table is None else table
    budget, full = ",".join(str(int(x)) for x in budget), ",".join(str(int(x)) for x in full)
    if budget not in table or full not in table:
        return Paired(0, 0, 0, 0)
    both = table[list(dict.fromkeys([budget, full]))].dropna()  # the joint may be the full budget itself
    a, b = both[budget].to_numpy(dtype=bool), both[full].to_numpy(dtype=bool)
    return Paired(int((a & b).sum()), int((a & ~b).sum()), int((~a & b).sum()), int((~a & ~b).sum()))


def outcome_table(episodes: pd.DataFrame) -> pd.DataFrame:
    """Success per (task, seed) row and ``"V,A,D"`` column (NaN where a budget did not run that episode)."""
    import pandas as pd

    if episodes.empty:
        return pd.DataFrame()
    keys = [
        f"{v},{a},{d}"
        for v, a, d in zip(episodes["V"].astype(int), episodes["A"].astype(int), episodes["D"].astype(int))
    ]
    frame = pd.DataFrame({"task": episodes["task"].to_numpy(), "seed": episodes["seed"].to_numpy(),
                          "budget": keys, "success": episodes["success"].astype(float).to_numpy()})
    return frame.drop_duplicates(["task", "seed", "budget"]).pivot(index=["task", "seed"], columns="budget",
                                                                    values="success")


def pooled_rates(episodes: pd.DataFrame) -> pd.DataFrame:
    """(V, A, D, n, successes) per budget, pooled over tasks."""
    g = episodes.groupby(["V", "A", "D"], as_index=False).agg(n=("success", "size"), successes=("success", "sum"))
    g["successes"] = g["successes"].astype(int)
    return g


def compose_budget(
    rates: pd.DataFrame, full, rule: str = "within-full-ci", costs: pd.DataFrame | None = None, cost: str = "gflops",
    episodes: pd.DataFrame | None = None, margin: float = DEFAULT_MARGIN,
) -> Composition:
    """Choose a point per axis from pooled ``rates`` (V, A, D, n, successes) and compose them.

    The paired rule reads the ``episodes`` the rates pool (task, seed, V, A, D, success).
    """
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

        raise EEBenchError(f"no episodes at the full budget ({full[0]},{full[1]},{full[2]}) to compare against: "
                           f"evaluate it first (`eebench eval --vad {full[0]},{full[1]},{full[2]} ...`)")
    k, n = int(full_row["successes"].iloc[0]), int(full_row["n"].iloc[0])
    full_rate, (full_low, _) = k / n, wilson_interval(k, n)
    points = {}
    outcomes = outcome_table(episodes) if rule == "paired-non-inferior" and episodes is not None else None
    for i, axis in enumerate(AXES):
        cands = table[table["axis"].isin([axis, "full"])]

        def cheap(r):
            c = getattr(r, cost)
            return (math.inf if c is None or (isinstance(c, float) and math.isnan(c)) else c, r.budget[i])

        rows = list(cands.itertuples(index=False))
        if rule == "best":
            chosen = min(rows, key=lambda r: (-r.rate, *cheap(r)))
        elif rule == "paired-non-inferior":
            if episodes is None:
                raise ValueError("the paired rule needs the episodes the rates pool")
            ok = [r for r in rows if r.axis == "full"
                  or paired_to_full(episodes, r.budget, full, outcomes).interval[0] >= -margin - 1e-12]
            chosen = min(ok, key=cheap)
        else:
            floor = full_low if rule == "within-full-ci" else full_rate
            ok = [r for r in rows if r.rate >= floor - 1e-12] or [r for r in rows if r.axis == "full"]
            chosen = min(ok, key=cheap)
        points[axis] = chosen.budget
    joint = (points["V"][0], points["A"][1], points["D"][2])
    return Composition(rule, points, joint, margin if rule == "paired-non-inferior" else None)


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
    """The paper's table: base (full) and joint figures, the joint's reductions against base, and the
    joint against base paired on the same (task, seed) episodes (``paired``)."""
    base = budget_figures(episodes, costs, full)
    comp = budget_figures(episodes, costs, joint)

    def reduction(key):
        return (base[key] - comp[key]) / base[key] * 100 if base[key] else math.nan

    return {"base": base, "joint": comp, "delta_success_pp": (comp["success"] - base["success"]) * 100,
            "latency_reduction_pct": reduction("latency_ms"), "gflops_reduction_pct": reduction("gflops"),
            "paired": paired_to_full(episodes, joint, full).to_json()}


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


def missing_episodes(episodes: pd.DataFrame, full, budgets) -> int:
    """How many of the full budget's (task, seed) episodes ``budgets`` lack, all together.

    >>> import pandas as pd
    >>> ep = pd.DataFrame({"V": [8, 8, 4], "A": [8, 8, 4], "D": [10, 10, 3], "task": ["t"] * 3, "seed": [0, 1, 0]})
    >>> missing_episodes(ep, (8, 8, 10), [(4, 4, 3)])
    1
    """
    at = list(zip(episodes["V"].astype(int), episodes["A"].astype(int), episodes["D"].astype(int)))
    have: dict[tuple, set] = {}
    for b, task, seed in zip(at, episodes["task"], episodes["seed"]):
        have.setdefault(b, set()).add((task, int(seed)))
    base = have.get(tuple(int(x) for x in full), set())
    return sum(len(base - have.get(tuple(int(x) for x in b), set())) for b in budgets)


def evaluate_joint(context, budgets, tasks, results: str | None, show_progress: bool = True, workers: int = 1,
                   batch_size: int = 1, backend=None) -> dict:
    """Evaluate ``budgets`` (mode ``exits``) on ``tasks`` under the stored episodes' conditions ``context``
    (an :class:`~eebench.analysis.commands.EvalContext`): what ``eebench compose --run`` does
    (``backend``: as :func:`eebench.evaluate.evaluate` takes it)."""
    from eebench.evaluate import EvalRequest, evaluate

    look, _, size = context.render.partition("@")
    return evaluate(EvalRequest(policy=context.policy, exits=context.exits, benchmark=context.benchmark,
                                tasks=",".join(tasks), vads=[",".join(map(str, b)) for b in budgets],
                                episodes=context.episodes, seed=context.seed, max_steps=context.max_steps,
                                render=look if look in ("fast", "faithful") else "faithful",
                                image_size=int(size) if size else None, workers=workers, batch_size=batch_size,
                                results=results),
                    show_progress=show_progress, backend=backend)


@dataclass(frozen=True)
class StoreComposition:
    """A composition chosen from the store, with what it was chosen on."""

    scope: Scope  # the exits episodes it was chosen on
    costs: pd.DataFrame  # the profiled cost per budget ("cheapest" reads it)
    context: EvalContext  # how to evaluate more episodes like the scope's
    composition: Composition


def compose_in_store(
    store: ResultsStore, benchmark: str, options=None, rule: str = DEFAULT_RULE, cost: str = "gflops",
    margin: float = DEFAULT_MARGIN,
) -> StoreComposition:
    """What ``eebench compose`` chooses: the scope's exits episodes and profiled costs, composed by ``rule``
    (``options``: an :class:`eebench.analysis.scope.ScopeOptions`; its mode is ignored: composition reads exits)."""
    from eebench.analysis.commands import eval_context
    from eebench.analysis.scope import ScopeOptions
    from eebench.summary import cost_table

    options = options or ScopeOptions()
    scope = options.load(store, benchmark, mode="exits")
    costs = cost_table(store, scope, options.device, options.flops)
    comp = compose_budget(pooled_rates(scope.episodes), scope.full, rule, costs, cost, scope.episodes, margin)
    return StoreComposition(scope, costs, eval_context(store, scope), comp)


def selector(found: StoreComposition, rule: str, cost: str, margin: float = DEFAULT_MARGIN):
    """The joint budget ``rule`` composes on an episodes frame (what held-out selection re-runs per fold)."""
    scope, costs = found.scope, found.costs
    made: dict[tuple, tuple] = {}  # the folds' choices, checked before they are judged: made once

    def select(frame: pd.DataFrame):
        key = tuple(frame.index)
        if key not in made:
            made[key] = compose_budget(pooled_rates(frame), scope.full, rule, costs, cost, frame, margin).joint
        return made[key]

    return select


def joint_score(frame: pd.DataFrame, joint) -> tuple[int, int]:
    """(successes, episodes) of ``joint`` in ``frame``."""
    rows = frame[frame["budget"] == tuple(joint)]
    return int(rows["success"].sum()), len(rows)


def compose_document(found: StoreComposition, episodes: pd.DataFrame, cost: str, flops: str, scheme=None,
                     margin: float = DEFAULT_MARGIN, select=None) -> dict:
    """What ``eebench compose`` prints (``--json``): the rule's points and joint budget, the base and
    joint table (``episodes``: the scope's, with the joint's), in-sample and, with a fold ``scheme``,
    held out, each against the full budget paired on the same (task, seed); ``select``: the
    :func:`selector` the folds' choices were checked with (their choices are not made again)."""
    from eebench.heldout import Estimate, cross_fit
    from eebench.select import IN_SAMPLE_NOTE, held_out_vs_full

    scope, comp = found.scope, found.composition
    table = composition_table(episodes, found.costs, scope.full, comp.joint)
    select = select or selector(found, comp.rule, cost, margin)
    fit = cross_fit(episodes, select, joint_score, scheme) if scheme else None
    in_sample = fit.in_sample if fit else Estimate(*joint_score(episodes, comp.joint))
    doc = {"policy": scope.policy, "benchmark": scope.benchmark, "exits_id": scope.exits_id, "render": scope.render,
           "full": list(scope.full), **comp.to_json(), "cost": cost, "flops": flops, **table,
           "in_sample": {**in_sample.to_json(), "note": IN_SAMPLE_NOTE, "text": in_sample.text()}}
    if fit:
        tasks = sorted(set(episodes["task"]))
        held = fit.to_json(list)["held_out"]
        as_map = type(fit)(fit.in_sample, fit.choice, fit.scheme,
                           tuple(replace(p, choice={t: tuple(p.choice) for t in tasks}) for p in fit.parts))
        held["vs_full"] = held_out_vs_full(episodes, as_map, scope.full).to_json()
        held["text"] = fit.held_out.text()
        held["how"] = fit.scheme.text()
        held["joints"] = [list(c) for c in fit.choices]
        doc["held_out"] = held
    return doc
