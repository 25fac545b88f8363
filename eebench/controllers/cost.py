"""Cost per action chunk of controller episodes: the phases their runs computed, priced by the profiles.

The runs of one chunk share their work (:mod:`eebench.policies.chunk`); each episode keeps, per
budget b it ran, ``runs_b`` (``budget_counts``) and the summed share ``w_b[p]`` of b's own work
its runs computed in each phase p (``budget_work``: prefix, backbone layers, VLM exit, K/V
synthesis, denoising steps). Priced by the profile of b, over episodes (total / total chunks):

    shared GFLOPs per chunk = sum_b sum_p w_b[p] * gflops_b[p] / chunks
    naive GFLOPs per chunk  = sum_b runs_b * gflops_b / chunks      (every run from scratch)

and the same for latency with ``ms_b[p]``, plus the controller's own measured time per chunk.
``gflops_b[p]`` is the profile's per-phase count (:data:`PHASE_BUCKETS`); ``ms_b[p]`` its measured
phase times (vision, prefix, denoising; the prefix's time, which holds the backbone, the exit
and the synthesis, shared among them by their FLOPs; time outside the phase marks spread over
the phases in proportion, so the phases sum to the measured median). An episode stored before
runs were shared (no ``budget_work``) computed everything: its shared cost is its naive cost.

    >>> import pandas as pd
    >>> costs = pd.DataFrame({"V": [8, 8], "A": [8, 8], "D": [1, 10], "latency_ms": [2.0, 11.0], "gflops": [1.0, 5.5]})
    >>> episode = {"budget_counts": {"8,8,1": 3, "8,8,10": 1}, "chunks": 2, "controller_overhead_ms": 0.5}
    >>> c = chunk_costs([episode], costs)
    >>> c.gflops, c.gflops_naive, c.latency_ms, c.chunks
    (4.25, 4.25, 9.0, 2)
    >>> phases = {(8, 8, 10): PhaseCost({"prefix": 1.0, "denoising": 4.5}, {"prefix": 2.0, "denoising": 9.0})}
    >>> c = chunk_costs([{"budget_counts": {"8,8,10": 2}, "budget_work": {"8,8,10": {"prefix": 1, "denoising": 1.9}},
    ...                   "chunks": 2}], costs, phases)
    >>> round(c.gflops, 3), c.gflops_naive, round(c.latency_ms, 2)
    (4.775, 5.5, 9.55)

Every row of ``eebench controllers`` is weighted the same way: per chunk (time-averaged compute,
what a deployed robot spends). A fixed-budget episode stores no chunk count; it ran
``ceil(steps / n_action_steps)`` chunks (the rollout calls the model whenever its action queue is
empty), :func:`episode_chunks`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

PHASE_BUCKETS = {
    "prefix": ("vision", "other"),  # vision tower, embeddings, masks, the backbone's final norm
    "backbone_layers": ("backbone_layers",),
    "vlm_exit": ("vlm_exit",),
    "kv_synthesis": ("kv_synthesis",),
    "denoising": ("expert_layers", "expert_exit", "action_io"),  # every step, Euler updates included
}
"""Each phase of :data:`eebench.policies.chunk.PHASES` as buckets of a profile's FLOP breakdown."""


@dataclass(frozen=True)
class PhaseCost:
    """One budget's fresh-run cost per phase (GFLOPs, ms), from its profile record."""

    gflops: dict[str, float]
    ms: dict[str, float] = field(default_factory=dict)

    @classmethod
    def of(cls, breakdown: Mapping, flops: str = "profiler", latency_ms: float | None = None) -> PhaseCost | None:
        """From a profile's ``breakdown`` JSON (None when it has no per-phase count)."""
        # profiler and complete stand in for each other where one is missing; fvcore's count is never guessed
        counts = breakdown.get(flops) or (None if flops == "fvcore"
                                          else breakdown.get("full" if flops == "profiler" else "profiler"))
        if not counts:
            return None
        flat = {k: v for k, v in counts.items() if not isinstance(v, Mapping)}
        flat.update({k: v for k, v in (counts.get("denoising") or {}).items() if k in PHASE_BUCKETS["denoising"]})
        gflops = {p: float(sum(flat.get(b, 0.0) for b in buckets)) for p, buckets in PHASE_BUCKETS.items()}
        return cls(gflops, _phase_ms(flat, breakdown.get("latency_phases_ms") or {}, latency_ms))

    def price(self, work: Mapping[str, float], what: str) -> float:
        table = self.gflops if what == "gflops" else self.ms
        if what == "ms" and not table:
            return math.nan
        return sum(float(share) * table.get(phase, 0.0) for phase, share in work.items())


def _phase_ms(flat: Mapping, timed: Mapping, median: float | None) -> dict[str, float]:
    """Measured phase times as :data:`PHASE_BUCKETS` phases (see the module docstring); {} if untimed."""
    med = {k: (v or {}).get("median") for k, v in timed.items()}
    if any(med.get(k) is None for k in ("vision", "prefix", "denoising")):
        return {}
    # the timed "prefix" (vision excluded) holds embeddings ("other"), backbone, exit and synthesis
    parts = {
        "prefix": "other",
        "backbone_layers": "backbone_layers",
        "vlm_exit": "vlm_exit",
        "kv_synthesis": "kv_synthesis",
    }
    weight = sum(float(flat.get(b, 0.0)) for b in parts.values())
    ms = {p: med["prefix"] * float(flat.get(b, 0.0)) / weight if weight else 0.0 for p, b in parts.items()}
    ms["prefix"] += med["vision"]
    ms["denoising"] = med["denoising"]
    total = sum(ms.values())
    if median is not None and total > 0 and not math.isnan(median):
        ms = {p: t * median / total for p, t in ms.items()}
    return ms


def phase_costs(store, scope, device: str | None = None, flops: str = "profiler") -> dict[tuple, PhaseCost]:
    """Per budget (V, A, D): its :class:`PhaseCost` from the profile :func:`eebench.summary.cost_table` prices it by."""
    from eebench.store import NO_EXITS
    from eebench.summary import BUDGET_COLS

    prof = store.profiles(policy_id=scope.policy_id, device=device, mode=scope.mode)
    prof = prof[prof["exits_id"].isin({scope.exits_id, NO_EXITS})]
    if prof.empty:
        return {}
    prof = prof.assign(_own=(prof["exits_id"] == scope.exits_id).astype(int)).sort_values(["_own", "id"])
    prof = prof.groupby(BUDGET_COLS, as_index=False).last()
    out = {}
    for r in prof.itertuples(index=False):
        cost = PhaseCost.of(json.loads(r.breakdown or "{}"), flops, r.latency_median_ms)
        if cost is not None:
            out[(int(r.V), int(r.A), int(r.D))] = cost
    return out


def action_steps(policy: str) -> int | None:
    """The policy's ``n_action_steps`` without building it: a preset's, or a checkpoint directory's
    ``config.json``; None when neither is here (a hub id).

    >>> action_steps("smolvla-tiny")
    5
    """
    from pathlib import Path

    from eebench.policies.presets import PRESETS

    if policy in PRESETS:
        return int(PRESETS[policy].n_action_steps)
    try:
        return int(json.loads((Path(policy) / "config.json").read_text())["n_action_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def episode_chunks(episodes: pd.DataFrame, n_action_steps: int | None) -> list[int]:
    """Action chunks of each episode: its stored ``chunks`` (a controller's), else
    ``ceil(steps / n_action_steps)``; with ``n_action_steps`` unknown its ``steps`` (proportional
    to its chunks up to the last partial one); with no steps stored, 1.

    >>> import pandas as pd
    >>> episode_chunks(pd.DataFrame({"steps": [12, 10, None], "chunks": [None, 4, None]}), 5)
    [3, 4, 1]
    """
    out = []
    stored = episodes["chunks"] if "chunks" in episodes else [None] * len(episodes)
    for steps, chunks in zip(episodes["steps"], stored):
        if chunks is not None and not (isinstance(chunks, float) and math.isnan(chunks)):
            out.append(int(chunks))
        elif steps is None or (isinstance(steps, float) and math.isnan(steps)):
            out.append(1)
        else:
            out.append(max(1, math.ceil(int(steps) / (n_action_steps or 1))))
    return out


def weighting_note(n_action_steps: int | None) -> str:
    """How :func:`episode_chunks` weighted a table's fixed-budget episodes (the JSON's ``cost_weighting``)."""
    how = (f"ceil(steps / {n_action_steps}) chunks (n_action_steps {n_action_steps})" if n_action_steps
           else "its steps (n_action_steps unknown here: a hub id or a checkpoint elsewhere; proportional to "
              "chunks up to the last partial one)")
    return ("per action chunk, every row: a mean over the chunks of its scored episodes, a controller's "
            f"episode by its stored chunks, a fixed-budget episode by {how}")


@dataclass(frozen=True)
class ChunkCost:
    gflops: float
    """Mean GFLOPs per chunk of what the runs computed (NaN if a budget run has no profile record)."""
    latency_ms: float
    """Mean latency per chunk of what the runs computed, plus the controller's measured overhead."""
    overhead_ms: float
    """The controller's own mean time per chunk (included in latency_ms)."""
    chunks: int
    runs: dict = field(default_factory=dict)
    """Model runs per budget, summed over the episodes."""
    unprofiled: tuple = ()
    """Budgets run that have no profile record."""
    gflops_naive: float = math.nan
    """Mean GFLOPs per chunk had every run been computed from scratch."""
    latency_naive_ms: float = math.nan
    """Mean latency per chunk had every run been computed from scratch (plus the overhead)."""


def _key(text: str) -> tuple[int, int, int]:
    v, a, d = (int(x) for x in text.split(","))
    return (v, a, d)


def _json(value):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    return json.loads(value) if isinstance(value, str) else value


def chunk_costs(
    episodes: Iterable[Mapping], costs: pd.DataFrame, phases: Mapping[tuple, PhaseCost] | None = None
) -> ChunkCost:
    """Pool episodes (``budget_counts``, ``budget_work``, ``chunks``, ``controller_overhead_ms``) into mean costs
    per chunk.

    ``costs``: a budget's whole-run GFLOPs and latency (:func:`eebench.summary.cost_table`);
    ``phases``: its per-phase cost (:func:`phase_costs`). Without ``phases``, or for an episode
    without ``budget_work``, every run is priced whole.
    """
    runs: dict[tuple, int] = {}
    work: list[tuple[tuple, dict | None, int]] = []  # (budget, summed shares or None, runs)
    chunks, overhead = 0, 0.0
    for ep in episodes:
        counts = _json(ep["budget_counts"]) or {}
        shares = _json(ep.get("budget_work")) or {}
        for b, n in counts.items():
            runs[_key(b)] = runs.get(_key(b), 0) + int(n)
            work.append((_key(b), shares.get(b), int(n)))
        n_chunks = int(ep["chunks"] or 0)
        chunks += n_chunks
        oh = ep.get("controller_overhead_ms")
        overhead += 0.0 if oh is None or (isinstance(oh, float) and math.isnan(oh)) else float(oh) * n_chunks
    table = {(int(r.V), int(r.A), int(r.D)): r for r in costs.itertuples(index=False)} if not costs.empty else {}
    missing = tuple(sorted(b for b in runs if b not in table))
    if not chunks:
        return ChunkCost(math.nan, math.nan, math.nan, 0, runs, missing)
    phases = phases or {}

    def priced(what: str, shared: bool) -> float:
        if missing:
            return math.nan
        whole = "gflops" if what == "gflops" else "latency_ms"
        total = 0.0
        for b, shares, n in work:
            if shared and shares is not None and b in phases:
                total += phases[b].price(shares, what)
            else:
                total += n * float(getattr(table[b], whole))
        return total / chunks

    oh = overhead / chunks
    return ChunkCost(priced("gflops", True), priced("ms", True) + oh, oh, chunks,
                     {",".join(map(str, b)): n for b, n in sorted(runs.items())}, missing,
                     priced("gflops", False), priced("ms", False) + oh)
