"""``router``: the instruction -> budget, by nearest neighbours among calibration tasks' instructions.

Fitting (from the results store, on the calibration fold ``fold`` of the seeds only, see
:mod:`eebench.controllers.split`): for every stored task, its instruction, and its success rate
at every stored static budget on that fold. Routing a task (seen or not): embed its instruction
as a TF-IDF bag of words (lower-cased words; idf = ln((1 + N) / (1 + df)) + 1 over the N fitted
instructions; L2-normalised), take the ``k`` fitted tasks of highest cosine similarity (ties by
name), and choose the budget with the highest similarity-weighted mean success over them, ties to
the cheaper (lower latency, then GFLOPs, then V + A + D, then D: ``eebench best``'s order). An
instruction that shares no word with any fitted one is routed with all fitted tasks weighted
equally, i.e. to the best single budget of the calibration fold.

    >>> import pandas as pd
    >>> rates = pd.DataFrame({"task": ["a", "a", "b", "b"], "V": [8, 4] * 2, "A": [8] * 4, "D": [10] * 4,
    ...                       "n": [2] * 4, "successes": [2, 0, 0, 2]})
    >>> fit = RouterFit.build(rates, pd.DataFrame(), {"a": "open the door", "b": "close the drawer"})
    >>> fit.route("open a door", k=1), fit.route("close a drawer", k=1), fit.route("press it", k=1)
    (Budget(V=8, A=8, D=10), Budget(V=4, A=8, D=10), Budget(V=4, A=8, D=10))
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from eebench.budget import Budget
from eebench.controllers.base import PerTaskController, register_controller
from eebench.errors import EEBenchError

if TYPE_CHECKING:
    import pandas as pd


def words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


@dataclass(frozen=True)
class RouterFit:
    """What a router learned: fitted tasks' instruction vectors and per-budget success."""

    tasks: tuple[str, ...]
    vectors: tuple[dict, ...]
    idf: dict
    rates: dict  # task -> {budget tuple: rate}
    cost_key: dict  # budget tuple -> tie-break key (latency, gflops, V+A+D, D)
    seeds: frozenset = frozenset()  # the episodes' seeds it read: never to be scored on

    @classmethod
    def build(cls, rates: pd.DataFrame, costs: pd.DataFrame, instructions: dict[str, str],
              seeds: frozenset = frozenset()) -> RouterFit:
        """From a (task, V, A, D, n, successes) table, a (V, A, D, latency_ms, gflops) table and task instructions."""
        if rates.empty:
            raise EEBenchError("router: no calibration episodes to fit on (evaluate static budgets first)")
        tasks = tuple(sorted(map(str, rates["task"].unique())))
        docs = [Counter(words(instructions.get(t, t))) for t in tasks]
        df = Counter(w for d in docs for w in d)
        idf = {w: math.log((1 + len(docs)) / (1 + n)) + 1 for w, n in df.items()}
        per_task: dict[str, dict] = {t: {} for t in tasks}
        for r in rates.itertuples(index=False):
            per_task[str(r.task)][(int(r.V), int(r.A), int(r.D))] = r.successes / r.n
        cost = {}
        lookup = costs.set_index(["V", "A", "D"]) if not costs.empty else None
        for b in {b for rs in per_task.values() for b in rs}:
            row = lookup.loc[b] if lookup is not None and b in lookup.index else None
            lat = float(row["latency_ms"]) if row is not None and not math.isnan(row["latency_ms"]) else math.inf
            gf = float(row["gflops"]) if row is not None and not math.isnan(row["gflops"]) else math.inf
            cost[b] = (lat, gf, sum(b), b[2])
        return cls(tasks, tuple(_embed(d, idf) for d in docs), idf, per_task, cost, frozenset(seeds))

    def neighbours(self, instruction: str, k: int) -> list[tuple[str, float]]:
        """The ``k`` most similar fitted tasks with their cosine similarity (all, weight 1, if none shares a word)."""
        q = _embed(Counter(words(instruction)), self.idf)
        sims = [(t, sum(w * v.get(x, 0.0) for x, w in q.items())) for t, v in zip(self.tasks, self.vectors)]
        sims = [s for s in sims if s[1] > 0]
        if not sims:
            return [(t, 1.0) for t in self.tasks]
        return sorted(sims, key=lambda s: (-s[1], s[0]))[:k]

    def route(self, instruction: str, k: int = 1) -> Budget:
        near = self.neighbours(instruction, k)
        score: dict[tuple, list[float]] = {}
        for task, w in near:
            for b, rate in self.rates[task].items():
                acc = score.setdefault(b, [0.0, 0.0])
                acc[0] += w * rate
                acc[1] += w
        best = min(score, key=lambda b: (-score[b][0] / score[b][1], *self.cost_key[b]))
        return Budget(*best)

    def digest(self) -> str:
        doc = {t: sorted((list(b), r) for b, r in rs.items()) for t, rs in self.rates.items()}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]


def _embed(counts: Counter, idf: dict) -> dict:
    vec = {w: c * idf[w] for w, c in counts.items() if w in idf}
    norm = math.sqrt(sum(x * x for x in vec.values()))
    return {w: x / norm for w, x in vec.items()} if norm else {}


def instruction_of(benchmark: str, task: str) -> str:
    """The instruction a benchmark gives the policy for ``task`` (its name when unknown here)."""
    try:
        from eebench.envs.registry import benchmark_spec

        ref = benchmark_spec(benchmark).resolve_tasks(task)[0]
        return getattr(ref, "description", None) or getattr(ref, "language", None) or task
    except Exception:  # a task this install cannot resolve still has a name to route by
        return task.replace("_", " ").replace("-", " ")


@register_controller("router")
@dataclass(frozen=True)
class Router(PerTaskController):
    """Route each task by its instruction to a budget learned on calibration episodes."""

    fold: int = 0
    """Calibration fold (eebench.heldout's split: each task's seeds sorted, alternating): only its episodes are read."""
    k: int = 1
    """Neighbours among the fitted tasks whose success is averaged (weighted by similarity)."""
    fit: RouterFit | None = field(default=None, repr=False, compare=False)
    fit_sha: str = field(default="", repr=False)

    fitted = True

    def bind(self, policy, fit=None):
        if self.fold not in (0, 1):
            raise EEBenchError(
                f"router: fold={self.fold} must be 0 or 1 (the half of each task's seeds it is fitted on)"
            )
        if self.k < 1:
            raise EEBenchError(f"router: k={self.k} must be >= 1")
        if self.fit is not None:
            return self
        if fit is None:
            raise EEBenchError("router needs a results store to fit on: "
                               "run it through `eebench eval --controller router --results STORE`")
        return self.fitted_on(load_calibration(fit, self.fold))

    def fitted_on(self, router_fit: RouterFit) -> Router:
        return replace(self, fit=router_fit, fit_sha=router_fit.digest())

    def identity(self):
        return {"fold": self.fold, "k": self.k, "fit": self.fit_sha}

    def params(self):
        return {"fold": self.fold, "k": self.k, "fit_sha": self.fit_sha,
                "fitted_tasks": list(self.fit.tasks) if self.fit else [],
                "fit_seeds": sorted(self.fit.seeds) if self.fit else []}

    @property
    def seeds_read(self) -> frozenset:
        return self.fit.seeds if self.fit else frozenset()

    def budget_for(self, task: str, instruction: str) -> Budget:
        if self.fit is None:
            raise RuntimeError("router used before bind()")
        return self.fit.route(instruction, self.k)


def load_calibration(source, fold: int, exclude: tuple[str, ...] = ()) -> RouterFit:
    """A RouterFit from the store slice ``source`` (a FitSource), on ``fold``'s seeds, without ``exclude`` tasks."""
    from eebench.controllers.split import in_fold
    from eebench.store import ResultsStore
    from eebench.summary import cost_table, load_scope, rate_table

    with ResultsStore.open(source.store, create=False) as store:
        scope = load_scope(store, source.benchmark, source.policy, source.exits_id, source.render,
                           mode=source.mode, step_limit=source.step_limit)
        costs = cost_table(store, scope).drop(columns=["device"])
    episodes = in_fold(scope.episodes, fold)
    episodes = episodes[~episodes["task"].isin(exclude)]
    rates = rate_table(episodes, ["task", "V", "A", "D"])
    return RouterFit.build(rates, costs, {t: instruction_of(source.benchmark, t) for t in rates["task"].unique()},
                           frozenset(int(x) for x in episodes["seed"]))
