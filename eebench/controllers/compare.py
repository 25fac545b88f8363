"""Controllers side by side (``eebench controllers BENCH``), judged on episodes they did not choose on.

Rows, each with pooled success k/n and its 95% Wilson interval, mean GFLOPs and latency per chunk:

* ``static``: every stored fixed budget (no selection; the full budget among them).
* ``best static``: the one budget of highest pooled success over all tasks (ties to the cheaper),
  **in-sample** (chosen and scored on all episodes) and **held-out** (chosen on one seed fold,
  scored on the other, both ways: two-fold cross-fitting, :func:`eebench.heldout.cross_fit`).
* ``oracle``: each task at its own best budget (``eebench best``), in-sample (the paper's figure)
  and held-out.
* ``router``: in-sample, fitted on one fold and scored on the other (**held-out**), and **leave-one-task-out**:
  each task scored by a router fitted on the other fold *without that task*, so the instruction
  it routes is one it never saw.
* every controller found in the store (``eval --controller``): per-chunk controllers are
  training-free and scored on all their episodes; a stored router's rows only where their seed is
  not one it read when fitted (``fit_seeds`` in its run's parameters); a task map is marked in-sample.

Every row's cost is a mean **per action chunk** over its scored episodes (time-averaged compute:
what a deployed robot spends; ``cost_weighting`` in the JSON): a per-task row (static, best
static, oracle, router) costs each chunk of a scored episode its budget's profiled cost, an
episode of ``ceil(steps / n_action_steps)`` chunks (:func:`eebench.controllers.cost.episode_chunks`),
so a long episode at a dear budget weighs by its length; controller rows cost what
:mod:`eebench.controllers.cost` says: what their runs computed (shared), and beside it
(``gflops_naive_per_chunk``) every run from scratch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from eebench.errors import EEBenchError

if TYPE_CHECKING:
    import pandas as pd

Assignment = dict  # task -> (V, A, D)


@dataclass(frozen=True)
class Row:
    name: str
    kind: str  # static | best-static | oracle | router | controller
    judged: str  # no selection | in-sample | held-out | leave-one-task-out | training-free
    n: int
    successes: int
    gflops: float
    latency_ms: float
    detail: dict
    mean_rate: float | None = None  # held out over several repeats: the mean rate (successes rounded)
    outcomes: tuple = ()  # ((task, seed), success) of a controller's episodes, for the paired column
    chunks: int = 0  # action chunks of the scored episodes: what the costs are averaged over

    def doc(self) -> dict[str, Any]:
        from eebench.summary import wilson_interval

        rate = self.mean_rate if self.mean_rate is not None else (self.successes / self.n if self.n else math.nan)
        lo, hi = wilson_interval(rate * self.n, self.n) if self.n else (math.nan, math.nan)
        nan = lambda x: None if x is None or (isinstance(x, float) and math.isnan(x)) else x  # noqa: E731
        return {"name": self.name, "kind": self.kind, "judged": self.judged, "episodes": self.n,
                "successes": self.successes, "rate": nan(rate),
                "ci_low": nan(lo), "ci_high": nan(hi), "gflops_per_chunk": nan(self.gflops),
                "latency_ms_per_chunk": nan(self.latency_ms), "chunks": self.chunks, **self.detail}


def _budget_detail(choice: Assignment) -> dict:
    budgets = set(choice.values())
    return {"budget": list(next(iter(budgets)))} if len(budgets) == 1 else {}


def _cost_lookup(costs: pd.DataFrame) -> dict:
    return {
        (int(r.V), int(r.A), int(r.D)): (float(r.gflops), float(r.latency_ms)) for r in costs.itertuples(index=False)
    }


def score_assignment(name: str, kind: str, judged: str, episodes: pd.DataFrame, assign: Assignment,
                     costs: dict, detail: dict | None = None) -> Row:
    """Success of ``assign`` (task -> budget) on ``episodes``; its cost per chunk: each chunk of a scored
    episode (``chunks`` column, :func:`eebench.controllers.cost.episode_chunks`) costs its budget's profile."""
    hit = episodes[[assign.get(t) == b for t, b in zip(episodes["task"], episodes["budget"])]]
    cost = [costs.get(b, (math.nan, math.nan)) for b in hit["budget"]]
    weights = [int(w) for w in hit["chunk_weight"]]
    total = sum(weights)
    mean = lambda xs: sum(w * x for w, x in zip(weights, xs)) / total if total else math.nan  # noqa: E731
    return Row(name, kind, judged, len(hit), int(hit["success"].sum()), mean([c[0] for c in cost]),
               mean([c[1] for c in cost]), detail or {}, chunks=total)


def _tie_key(costs: dict, b: tuple) -> tuple:
    g, lat = costs.get(b, (math.nan, math.nan))
    inf = lambda x: math.inf if math.isnan(x) else x  # noqa: E731
    return (inf(lat), inf(g), sum(b), b[2])


def best_static(episodes: pd.DataFrame, costs: dict) -> tuple | None:
    """The budget of highest pooled success among those stored for every task (ties: cheaper)."""
    tasks = set(episodes["task"])
    pooled = episodes.groupby("budget")["success"].agg(["sum", "size"])
    cover = episodes.groupby("budget")["task"].nunique()
    candidates = [b for b in pooled.index if cover[b] == len(tasks)]
    if not candidates:
        return None
    return min(
        candidates,
        key=lambda b: (-pooled.loc[[b], "sum"].iloc[0] / pooled.loc[[b], "size"].iloc[0], *_tie_key(costs, b)),
    )


def oracle(episodes: pd.DataFrame, costs: pd.DataFrame, full: tuple, rates: pd.DataFrame | None = None) -> Assignment:
    """Each task's best budget (``eebench best``) on ``episodes`` (``rates``: their rate table, when made)."""
    from eebench.select import choose_best
    from eebench.summary import rate_table

    rates = rate_table(episodes, ["task", "V", "A", "D"]) if rates is None else rates
    return choose_best(rates, costs, full).budgets


def _outcomes(episodes: pd.DataFrame, assign: Assignment) -> dict[tuple, bool]:
    """(task, seed) -> success of the episodes ``assign`` (task -> budget) runs."""
    hit = episodes[[assign.get(t) == b for t, b in zip(episodes["task"], episodes["budget"])]]
    return {(t, int(s)): bool(x) for t, s, x in zip(hit["task"], hit["seed"], hit["success"])}


def _paired(row: list[dict], ref: list[dict]):
    """A row's outcomes against the reference's, paired per (task, seed): repeat r against repeat r
    (the same dealing of seeds), a single outcome set against every repeat; counts averaged."""
    from eebench.stats import Paired

    tables = []
    for r in range(max(len(row), len(ref))):
        a, b = row[min(r, len(row) - 1)], ref[min(r, len(ref) - 1)]
        keys = sorted(set(a) & set(b))
        tables.append(Paired.of([a[k] for k in keys], [b[k] for k in keys]))
    return Paired.mean(tables)


def instruction_groups(instructions: dict[str, str]) -> list[list[str]]:
    """Tasks grouped by instruction text (only groups of two or more): routed as one unseen instruction.

    >>> instruction_groups({"push-v3": "Push the puck to a goal", "push-back-v3": "Push the puck to a goal",
    ...                     "reach-v3": "Reach"})
    [['push-back-v3', 'push-v3']]
    """
    by: dict[str, list[str]] = {}
    for task, text in instructions.items():
        by.setdefault(" ".join(text.lower().split()), []).append(task)
    return sorted(sorted(ts) for ts in by.values() if len(ts) > 1)


def compare(store, benchmark: str, options=None, k: int = 1, scheme=None) -> dict[str, Any]:
    """The comparison document (what ``eebench controllers --json`` prints).

    ``options``: an :class:`eebench.analysis.scope.ScopeOptions`; ``scheme``: the held-out
    :class:`eebench.heldout.FoldScheme` (default the two-fold parity split, which the router's
    ``fold=`` calibration uses too).
    """
    from eebench.analysis.scope import ScopeOptions
    from eebench.controllers.cost import action_steps, episode_chunks, weighting_note
    from eebench.controllers.router import RouterFit, instruction_of
    from eebench.heldout import PARITY, cross_fit, seed_folds
    from eebench.stats import POWER_NOTE
    from eebench.summary import budget_label, cost_table, order_budgets, rate_table

    options = options or ScopeOptions()
    scheme = scheme or PARITY
    mode = options.mode
    if benchmark in store.benchmarks() and store.episodes(benchmark=benchmark, mode=mode).empty:
        raise EEBenchError(f"no fixed-budget episodes for {benchmark} in {store.path}: controllers are compared with "
                           f"static budgets; run `eebench eval -b {benchmark} --vad V,A,D ...` first")
    scope = options.load(store, benchmark)
    costs_df = cost_table(store, scope, options.device, options.flops)
    devices = sorted(set(map(str, costs_df["device"].dropna())))
    costs_df = costs_df.drop(columns=["device"])
    costs = _cost_lookup(costs_df)
    n_action_steps = action_steps(scope.policy)
    eps = scope.episodes
    eps = eps.assign(chunk_weight=episode_chunks(eps, n_action_steps))
    full = scope.full
    rows: list[Row] = []
    outcomes: dict[int, list[dict]] = {}  # row index -> its outcomes per repeat, for the paired column
    everything = {t: None for t in eps["task"].unique()}

    for b in order_budgets(list(eps["budget"]), full):
        assign = {t: b for t in everything}
        outcomes[len(rows)] = [_outcomes(eps, assign)]
        rows.append(score_assignment(f"static {budget_label(b, full)} {b[0]},{b[1]},{b[2]}", "static", "no selection",
                                     eps, assign, costs, {"budget": list(b)}))

    # Selections, each in-sample and held-out by eebench.heldout's repeated K-fold cross-fitting
    instructions = {t: instruction_of(benchmark, t) for t in everything}
    groups = instruction_groups(instructions)
    unseen = {t: {t} for t in everything}
    for group in groups:  # a task sharing its instruction is routed by a router that saw none of them
        for t in group:
            unseen[t] = set(group)

    made: dict[tuple, Any] = {}

    def rates_of(df):  # each fold's rates, read by three selections: made once
        key = tuple(df.index)
        if key not in made:
            made[key] = rate_table(df, ["task", "V", "A", "D"])
        return made[key]

    def route_all(df):
        fit = RouterFit.build(rates_of(df), costs_df, instructions)
        return {t: tuple(fit.route(instructions[t], k).as_list()) for t in everything}

    def route_unseen(df):  # each task routed by a router fitted without it (and its instruction's other tasks)
        rates = rates_of(df)
        out = {}
        for t in everything:
            others = rates[~rates["task"].isin(unseen[t])]
            if len(others):
                out[t] = tuple(RouterFit.build(others, costs_df, instructions).route(instructions[t], k).as_list())
        return out

    def one_budget(df):
        b = best_static(df, costs)
        return {t: b for t in everything} if b is not None else {}

    unseen_name, unseen_judged = (("router LOIO", "leave-one-instruction-out") if groups
                                  else ("router LOTO", "leave-one-task-out"))
    selections = [("best static", "best-static", one_budget, True), ("oracle per task", "oracle",
                  lambda df: oracle(df, costs_df, full, rates_of(df)), True), ("router", "router", route_all, True),
                  (unseen_name, "router", route_unseen, False)]
    folds = seed_folds(eps)
    checks = [{"fold": f, "fit_seeds": sorted(map(int, eps[folds == f]["seed"].unique())),
               "scored_seeds": sorted(map(int, eps[folds != f]["seed"].unique())),
               "disjoint_per_task": all(not set(g[folds[g.index] == f]["seed"]) & set(g[folds[g.index] != f]["seed"])
                                        for _, g in eps.groupby("task"))} for f in (0, 1)] if scheme == PARITY else []
    notes = []
    reference = None  # the held-out best static budget's row: the paired column's reference
    for name, kind, select, report_in_sample in selections:
        def score(df, assign, name=name, kind=kind):
            r = score_assignment(name, kind, "", df, assign, costs)
            return r.successes, r.n
        try:
            fit = cross_fit(eps, select, score, scheme)
        except EEBenchError as err:
            notes.append(f"{name}: no held-out figure ({err})")
            fit = None
        if report_in_sample:
            choice = fit.choice if fit else select(eps)
            outcomes[len(rows)] = [_outcomes(eps, choice)]
            rows.append(score_assignment(name, kind, "in-sample", eps, choice, costs, _budget_detail(choice)))
        if fit is None:
            continue
        parts = [score_assignment(name, kind, "", eps.loc[p.scored], p.choice, costs) for p in fit.parts]
        per_repeat: dict[int, dict] = {}
        for p in fit.parts:
            per_repeat.setdefault(p.repeat, {}).update(_outcomes(eps.loc[p.scored], p.choice))
        n = sum(r.chunks for r in parts)  # costs per chunk: the parts pooled by their chunks
        wmean = lambda xs: sum(x * r.chunks for x, r in zip(xs, parts)) / n if n else math.nan  # noqa: E731
        held = fit.held_out
        if kind == "best-static":
            reference = len(rows)
        outcomes[len(rows)] = list(per_repeat.values())
        detail = {"k": k} if kind == "router" else {}
        if name == unseen_name and groups:
            detail["instruction_groups"] = groups
        if held.repeats > 1:
            detail |= {"repeats": held.repeats, "sd": held.sd}
        rows.append(Row(name, kind, unseen_judged if name == unseen_name else "held-out",
                        held.n, round(held.successes), wmean([r.gflops for r in parts]),
                        wmean([r.latency_ms for r in parts]), detail, held.rate, chunks=n))

    for row in controller_rows(store, benchmark, scope, costs_df, options.device, options.flops):
        outcomes[len(rows)] = [dict(row.outcomes)]
        rows.append(row)
    docs = [r.doc() for r in rows]
    if reference is not None:
        for i, d in enumerate(docs):
            if i != reference:
                d["vs_best_static"] = _paired(outcomes[i], outcomes[reference]).to_json()
    return {"benchmark": benchmark, "policy": scope.policy, "exits_id": scope.exits_id, "render": scope.render,
            "mode": scope.mode, "step_limit": scope.step_limit, "full": list(full), "flops": options.flops,
            "device": options.device, "latency_devices": devices, "cost_weighting": weighting_note(n_action_steps),
            "split": scheme.to_json()["split"], "scheme": scheme.to_json(),
            "reference": docs[reference]["name"] + " (held-out)" if reference is not None else None,
            "paired": "vs_best_static: success minus the held-out best static budget's, paired per (task, seed); "
                      + POWER_NOTE,
            "instruction_groups": groups, "folds": checks, "notes": notes, "rows": docs}


def controller_rows(store, benchmark: str, scope, costs_df, device=None, flops: str = "profiler") -> list[Row]:
    """One row per controller spec stored for the scope (``eval --controller``): its cost is what its
    runs computed (shared), with the naive cost (every run from scratch) beside it."""
    from eebench.controllers.base import controller_class
    from eebench.controllers.cost import chunk_costs, phase_costs
    from eebench.store import NO_EXITS, STATIC_CONTROLLER
    from eebench.summary import counted_once

    df = store.episodes(benchmark=benchmark, policy_id=scope.policy_id, render=scope.render, mode=scope.mode,
                        step_limit=scope.step_limit, controller=None)
    df = df[df["exits_id"].isin({scope.exits_id, NO_EXITS}) & (df["controller"] != STATIC_CONTROLLER)]
    df = counted_once(df, scope.exits_id, also=["controller"])
    read = _seeds_read(store)
    phases = phase_costs(store, scope, device, flops)
    rows = []
    for spec, eps in df.groupby("controller", sort=True):
        name = spec.partition(":")[0]
        try:
            cls = controller_class(name)
        except EEBenchError:
            continue
        judged = "training-free" if cls.per_chunk else "in-sample"
        if cls.fitted:  # only episodes whose seed the fit did not read (eval runs no others)
            eps = eps[[seed not in read.get(run, ()) for run, seed in zip(eps["run_id"], eps["seed"])]]
            judged = "held-out"
        cost = chunk_costs(eps.to_dict("records"), costs_df, phases)
        rows.append(
            Row(
                spec,
                "controller",
                judged,
                len(eps),
                int(eps["success"].sum()),
                cost.gflops,
                cost.latency_ms,
                {
                    "chunks": cost.chunks,
                    "budget_runs": cost.runs,
                    "overhead_ms_per_chunk": cost.overhead_ms,
                    "gflops_naive_per_chunk": _finite(cost.gflops_naive),
                    "latency_naive_ms_per_chunk": _finite(cost.latency_naive_ms),
                    "unprofiled_budgets": [list(b) for b in cost.unprofiled],
                    "executed": _executed_shares(eps["chunk_budgets"]),
                },
                outcomes=tuple(((t, int(x)), bool(y)) for t, x, y in zip(eps["task"], eps["seed"], eps["success"])),
                chunks=cost.chunks,
            )
        )
    return rows


def _finite(x: float) -> float | None:
    return None if math.isnan(x) else x


def _executed_shares(chunk_budgets) -> dict[str, float]:
    """``{"V,A,D": share of chunks}``: where a controller's chunks stopped (the budget executed)."""
    import json
    from collections import Counter

    executed = Counter(b for text in chunk_budgets if text for b in json.loads(text))
    total = sum(executed.values())
    return {b: n / total for b, n in sorted(executed.items())} if total else {}


def _seeds_read(store) -> dict[int, set[int]]:
    """Eval run id -> the seeds its fitted controller read when it was fitted (kept in the run's extra)."""
    import json

    out, runs = {}, store.runs("eval")
    for run_id, extra in zip(runs["id"], runs["extra"]):
        params = json.loads(extra or "{}").get("controller_params") or {}
        if "fit_seeds" in params:
            out[int(run_id)] = set(params["fit_seeds"])
    return out
