"""Best budget per task under an optional cost cap, the paper's "oracle" mean, and budget maps.

The oracle is the mean success over tasks if every task ran at its own best budget, against the
mean success of the full policy (the paper: 60.7% -> 79.5% for SmolVLA on Meta-World).

    >>> import pandas as pd
    >>> rates = pd.DataFrame({"task": ["a", "a", "b", "b"], "V": [16, 8, 16, 8], "A": [16, 16, 16, 16],
    ...                       "D": [10, 10, 10, 10], "n": [10] * 4, "successes": [5, 9, 7, 7]})
    >>> costs = pd.DataFrame({"V": [16, 8], "A": [16, 16], "D": [10, 10], "latency_ms": [40.0, 30.0],
    ...                       "gflops": [300.0, 200.0]})
    >>> sel = choose_best(rates, costs, full=(16, 16, 10))
    >>> sel.budgets
    {'a': (8, 16, 10), 'b': (8, 16, 10)}
    >>> round(sel.full_mean, 2), round(sel.oracle_mean, 2)
    (0.6, 0.8)

Ties on success go to the cheaper budget: lower latency, then fewer GFLOPs, then the smaller
V + A + D, then the smaller D. With a cap, budgets whose cost is unknown cannot be shown to fit
and are left out.

Budget map file (what ``eebench best --out`` writes and ``eval --budget-map`` reads)::

    {"policy": "smolvla-metaworld", "benchmark": "metaworld", "exits_id": "none",
     "budgets": {"reach-v3": [8, 16, 10], ...}, ...}
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eebench.budget import Budget
from eebench.errors import EEBenchError, JSONTooDeep, load_json

if TYPE_CHECKING:
    import pandas as pd

BUDGET_MAP_FORMAT = "eebench-budget-map/1"


@dataclass
class Selection:
    """Per-task choice and the two means (as fractions in [0, 1])."""

    budgets: dict[str, tuple[int, int, int]]
    rates: dict[str, float]
    full_rates: dict[str, float]
    full: tuple[int, int, int]
    caps: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)  # tasks where no budget fits the cap

    @property
    def oracle_mean(self) -> float:
        return sum(self.rates.values()) / len(self.rates) if self.rates else math.nan

    @property
    def full_mean(self) -> float:
        return sum(self.full_rates.values()) / len(self.full_rates) if self.full_rates else math.nan

    @property
    def full_is_best(self) -> int:
        """How many tasks pick the full budget."""
        return sum(1 for b in self.budgets.values() if b == self.full)


def budget_text(budget: tuple[int, int, int], full: tuple[int, int, int]) -> str:
    """A budget's label with its (V, A, D), once: ``VLM8 (8,16,10)``, ``Full (16,16,10)``, ``(8,8,3)``.

    >>> budget_text((8, 16, 10), (16, 16, 10)), budget_text((8, 8, 3), (16, 16, 10))
    ('VLM8 (8,16,10)', '(8,8,3)')
    """
    from eebench.summary import budget_label

    label = budget_label(budget, full)
    V, A, D = budget
    return label if label.startswith("(") else f"{label} ({V},{A},{D})"


def _nan_inf(x: Any) -> float:
    return math.inf if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def choose_best(
    rates: pd.DataFrame,
    costs: pd.DataFrame,
    full: tuple[int, int, int],
    max_latency_ms: float | None = None,
    max_gflops: float | None = None,
) -> Selection:
    """Best budget per task from a (task, V, A, D, n, successes) table and a (V, A, D, latency_ms, gflops) table."""
    merged = (
        rates.merge(costs, on=["V", "A", "D"], how="left")
        if not costs.empty
        else rates.assign(latency_ms=math.nan, gflops=math.nan)
    )
    merged = merged.assign(rate=merged["successes"] / merged["n"])
    full_rows = merged[(merged["V"] == full[0]) & (merged["A"] == full[1]) & (merged["D"] == full[2])]
    full_rates = {str(t): float(r) for t, r in zip(full_rows["task"], full_rows["rate"])}
    caps: dict[str, float] = {}
    if max_latency_ms is not None:
        caps["max_latency_ms"] = max_latency_ms
        merged = merged[merged["latency_ms"].notna() & (merged["latency_ms"] <= max_latency_ms)]
    if max_gflops is not None:
        caps["max_gflops"] = max_gflops
        merged = merged[merged["gflops"].notna() & (merged["gflops"] <= max_gflops)]

    budgets: dict[str, tuple[int, int, int]] = {}
    chosen_rates: dict[str, float] = {}
    for task, rows in merged.groupby("task", sort=True):
        best = min(
            rows.itertuples(index=False),
            key=lambda r: (-r.rate, _nan_inf(r.latency_ms), _nan_inf(r.gflops), r.V + r.A + r.D, r.D),
        )
        budgets[str(task)] = (int(best.V), int(best.A), int(best.D))
        chosen_rates[str(task)] = float(best.rate)
    skipped = sorted(set(map(str, rates["task"])) - set(budgets))
    return Selection(budgets, chosen_rates, full_rates, tuple(full), caps, skipped)


# ---- budget map files ------------------------------------------------------------------------


@dataclass(frozen=True)
class BudgetMap:
    """A task -> Budget map for one policy and benchmark, as read by ``eval --budget-map``."""

    policy: str
    benchmark: str
    budgets: dict[str, Budget]
    exits_id: str = "none"
    mode: str = "exits"  # the run mode the budgets were chosen in

    def budget_for(self, task: str) -> Budget:
        """The budget chosen for ``task``; an EEBenchError naming the map's tasks if it has none.

        >>> BudgetMap("p", "metaworld", {"reach-v99": Budget(8, 8, 3)}).budget_for("reach-v3")
        Traceback (most recent call last):
        ...
        eebench.errors.EEBenchError: the budget map has no budget for task 'reach-v3' (it has 'reach-v99', \
a misspelling of it?); it covers: reach-v99 (write one that covers reach-v3 with `eebench best --out`)
        """
        if task not in self.budgets:
            import difflib

            close = difflib.get_close_matches(task, list(self.budgets), n=3, cutoff=0.6)
            hint = f" (it has {' or '.join(map(repr, close))}, a misspelling of it?)" if close else ""
            raise EEBenchError(
                f"the budget map has no budget for task {task!r}{hint}; it covers: {', '.join(sorted(self.budgets))} "
                f"(write one that covers {task} with `eebench best --out`)"
            )
        return self.budgets[task]


def selection_to_json(sel: Selection, policy: str, benchmark: str, exits_id: str, render: str,
                      mode: str = "exits") -> dict[str, Any]:
    """The budget map document for a selection (also what ``best --json`` prints)."""
    return {
        "format": BUDGET_MAP_FORMAT,
        "policy": policy,
        "benchmark": benchmark,
        "exits_id": exits_id,
        "render": render,
        "mode": mode,
        "full": list(sel.full),
        "caps": sel.caps,
        "budgets": {t: list(b) for t, b in sel.budgets.items()},
        "success": sel.rates,
        "full_success": sel.full_rates,
        "oracle_mean_success": sel.oracle_mean,
        "full_mean_success": sel.full_mean,
        "tasks_without_budget": sel.skipped,
    }


def write_budget_map(path: str | Path, doc: dict[str, Any]) -> Path:
    """Write a budget map document as JSON (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2, allow_nan=False, default=str) + "\n")
    return path


def load_budget_map(path: str | Path) -> BudgetMap:
    """Read a budget map written by ``eebench best --out``; one-line EEBenchError if it is not one.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "m.json")
    >>> _ = open(p, "w").write('{"policy": "p", "benchmark": "metaworld", "budgets": {"reach-v3": [8, 16, 10]}}')
    >>> load_budget_map(p).budget_for("reach-v3")
    Budget(V=8, A=16, D=10)
    """
    path = Path(path)
    if not path.is_file():
        raise EEBenchError(f"no budget map at {path}: write one with `eebench best BENCHMARK --out {path}`")
    try:
        doc = load_json(path.read_text(), f"budget map {path}")
    except JSONTooDeep:
        raise
    except (OSError, ValueError) as err:
        raise EEBenchError(f"budget map {path} is not JSON ({err}): give a map `eebench best --out` wrote") from None
    if (
        not isinstance(doc, dict)
        or not isinstance(doc.get("budgets"), dict)
        or "policy" not in doc
        or "benchmark" not in doc
    ):
        raise EEBenchError(f"budget map {path} needs 'policy', 'benchmark' and a 'budgets' object of task -> "
                           "[V, A, D]: give a map `eebench best --out` wrote")
    budgets: dict[str, Budget] = {}
    for task, value in doc["budgets"].items():
        if not (isinstance(value, list) and len(value) == 3 and all(isinstance(x, int) for x in value)):
            raise EEBenchError(f"budget map {path}: task {task!r} has {value!r}, expected [V, A, D] integers")
        budgets[task] = Budget(*value)
    return BudgetMap(str(doc["policy"]), str(doc["benchmark"]), budgets, str(doc.get("exits_id", "none")),
                     str(doc.get("mode", "exits")))


# ---- the oracle judged on episodes it did not choose on ---------------------------------------

IN_SAMPLE_NOTE = "chosen and reported on the same episodes"


def successes_at(episodes: pd.DataFrame, budgets: dict[str, tuple[int, int, int]]) -> tuple[int, int]:
    """(successes, episodes) of every task at its budget in ``budgets``."""
    chosen = {(t, *b) for t, b in budgets.items()}
    rows = episodes[[k in chosen for k in zip(episodes["task"], episodes["V"], episodes["A"], episodes["D"])]]
    return int(rows["success"].sum()), len(rows)


def oracle_in_sample(episodes: pd.DataFrame, sel: Selection):
    """The pooled success of every task at its chosen budget, on the episodes it was chosen on."""
    from eebench.heldout import Estimate

    return Estimate(*successes_at(episodes, sel.budgets))


def oracle_cross_fit(
    episodes: pd.DataFrame,
    costs: pd.DataFrame,
    full: tuple[int, int, int],
    max_latency_ms: float | None = None,
    max_gflops: float | None = None,
    scheme=None,
):
    """The per-task-best oracle in-sample and held out (K folds by seed, repeated: :mod:`eebench.heldout`;
    default the two-fold parity split).

    The figure is the pooled success of every task at its chosen budget (the mean over tasks
    when every task ran the same episodes). Returns a :class:`eebench.heldout.CrossFit` whose
    choices are task -> budget maps.
    """
    from eebench.heldout import PARITY, cross_fit
    from eebench.summary import rate_table

    def select(ep: pd.DataFrame) -> dict[str, tuple[int, int, int]]:
        return choose_best(rate_table(ep, ["task", "V", "A", "D"]), costs, full, max_latency_ms, max_gflops).budgets

    return cross_fit(episodes, select, successes_at, scheme or PARITY)


def _outcomes(episodes: pd.DataFrame, budgets: dict) -> dict[tuple, bool]:
    """(task, seed) -> success of every task's episodes at its budget in ``budgets``."""
    chosen = {(t, *b) for t, b in budgets.items()}
    keys = zip(episodes["task"], episodes["V"], episodes["A"], episodes["D"])
    rows = episodes[[k in chosen for k in keys]]
    return {(t, s): bool(x) for t, s, x in zip(rows["task"], rows["seed"], rows["success"])}


def paired_vs_full(episodes: pd.DataFrame, budgets: dict, full: tuple[int, int, int]):
    """The chosen budgets against the full budget on the (task, seed) episodes both ran
    (:class:`eebench.stats.Paired`, first: the choice)."""
    from eebench.stats import Paired

    chosen = _outcomes(episodes, budgets)
    base = _outcomes(episodes, {t: tuple(full) for t in budgets})
    keys = sorted(set(chosen) & set(base))
    return Paired.of([chosen[k] for k in keys], [base[k] for k in keys])


def held_out_vs_full(episodes: pd.DataFrame, fit, full: tuple[int, int, int]):
    """The held-out choices against the full budget, paired per (task, seed): per repeat, each
    fold's choice on that fold's episodes; the counts averaged over repeats (:meth:`Paired.mean`)."""
    from eebench.stats import Paired

    per_repeat: dict[int, list] = {}
    for part in fit.parts:
        scored = episodes.loc[part.scored]
        chosen = _outcomes(scored, part.choice)
        base = _outcomes(scored, {t: tuple(full) for t in part.choice})
        keys = sorted(set(chosen) & set(base))
        acc = per_repeat.setdefault(part.repeat, [[], []])
        acc[0] += [chosen[k] for k in keys]
        acc[1] += [base[k] for k in keys]
    return Paired.mean([Paired.of(a, b) for a, b in per_repeat.values()])


# ---- the document of `eebench best` ----------------------------------------------------------

def best_document(store, benchmark: str, options, max_latency_ms: float | None = None,
                  max_gflops: float | None = None, scheme=None) -> dict[str, Any]:
    """What ``eebench best`` prints (``--json``) and writes (``--out``): the budget map, each task's
    row, the oracle in-sample and, with a fold ``scheme``, held out; each against the full budget paired
    on the same (task, seed), with the smallest difference the pairs could detect."""
    from eebench.errors import EEBenchError
    from eebench.summary import cost_table, rate_table

    scope = options.load(store, benchmark)
    costs = cost_table(store, scope, options.device, options.flops).drop(columns=["device"])
    rates = rate_table(scope.episodes, ["task", "V", "A", "D"])
    sel = choose_best(rates, costs, scope.full, max_latency_ms, max_gflops)
    if not sel.budgets:
        raise EEBenchError(
            "no budget fits the cost cap on any task (budgets without profiled cost cannot be shown to fit: "
            "run `eebench profile`)"
        )
    doc = selection_to_json(sel, scope.policy, benchmark, scope.exits_id, scope.render, mode=scope.mode)
    fit = oracle_cross_fit(scope.episodes, costs, scope.full, max_latency_ms, max_gflops, scheme) if scheme else None
    in_sample = fit.in_sample if fit else oracle_in_sample(scope.episodes, sel)
    doc["in_sample"] = {**in_sample.to_json(), "note": IN_SAMPLE_NOTE,
                        "vs_full": paired_vs_full(scope.episodes, sel.budgets, scope.full).to_json()}
    if fit:
        doc["held_out"] = fit.to_json(lambda budgets: {t: list(b) for t, b in budgets.items()})["held_out"]
        doc["held_out"]["vs_full"] = held_out_vs_full(scope.episodes, fit, scope.full).to_json()
        doc["held_out"]["text"] = fit.held_out.text()
        doc["held_out"]["how"] = scheme.text()
    doc["in_sample"]["text"] = in_sample.text()
    group = scope.episodes.groupby("task")["group"].first()
    cost = costs.set_index(["V", "A", "D"]) if not costs.empty else None
    rows = []
    for task, b in sel.budgets.items():
        c = cost.loc[b] if cost is not None and b in cost.index else None
        rows.append({"group": str(group[task]), "task": task, "best": budget_text(b, scope.full),
                     "rate": sel.rates[task], "full_success": sel.full_rates.get(task, math.nan),
                     "latency_ms": float(c["latency_ms"]) if c is not None else math.nan,
                     "gflops": float(c["gflops"]) if c is not None else math.nan})
    doc["rows"] = rows
    doc["full_is_best"] = sel.full_is_best
    return doc
