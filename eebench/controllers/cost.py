"""Cost per action chunk of controller episodes, from the profile records of the budgets they ran.

A chunk's cost is the sum of the costs of every model run made for it (a probe that was thrown
away is paid for) plus the controller's own time; over episodes, total cost / total chunks:

    GFLOPs per chunk  = sum_b runs_b * gflops_b / chunks
    latency per chunk = sum_b runs_b * latency_b / chunks + controller overhead per chunk

where ``gflops_b`` and ``latency_b`` come from the profile records of budget b (one device,
:func:`eebench.summary.cost_table`); the overhead is measured during the episodes.

    >>> import pandas as pd
    >>> costs = pd.DataFrame({"V": [8, 8], "A": [8, 8], "D": [1, 10], "latency_ms": [2.0, 11.0], "gflops": [1.0, 5.5]})
    >>> episode = {"budget_counts": {"8,8,1": 3, "8,8,10": 1}, "chunks": 2, "controller_overhead_ms": 0.5}
    >>> c = chunk_costs([episode], costs)
    >>> c.gflops, c.latency_ms, c.chunks
    (4.25, 9.0, 2)
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd


@dataclass(frozen=True)
class ChunkCost:
    gflops: float
    """Mean GFLOPs per chunk (NaN if a budget run has no profile record)."""
    latency_ms: float
    """Mean latency per chunk: profiled model runs plus the controller's measured overhead."""
    overhead_ms: float
    """The controller's own mean time per chunk (included in latency_ms)."""
    chunks: int
    runs: dict = field(default_factory=dict)
    """Model runs per budget, summed over the episodes."""
    unprofiled: tuple = ()
    """Budgets run that have no profile record."""


def _key(text: str) -> tuple[int, int, int]:
    v, a, d = (int(x) for x in text.split(","))
    return (v, a, d)


def chunk_costs(episodes: Iterable[Mapping], costs: pd.DataFrame) -> ChunkCost:
    """Pool episodes (``budget_counts`` dict or JSON, ``chunks``, ``controller_overhead_ms``) into mean costs per
    chunk."""
    runs: dict[tuple, int] = {}
    chunks, overhead = 0, 0.0
    for ep in episodes:
        counts = ep["budget_counts"]
        counts = json.loads(counts) if isinstance(counts, str) else counts
        for b, n in (counts or {}).items():
            runs[_key(b)] = runs.get(_key(b), 0) + int(n)
        n_chunks = int(ep["chunks"] or 0)
        chunks += n_chunks
        oh = ep.get("controller_overhead_ms")
        overhead += 0.0 if oh is None or (isinstance(oh, float) and math.isnan(oh)) else float(oh) * n_chunks
    table = {(int(r.V), int(r.A), int(r.D)): r for r in costs.itertuples(index=False)} if not costs.empty else {}
    missing = tuple(sorted(b for b in runs if b not in table))
    if not chunks:
        return ChunkCost(math.nan, math.nan, math.nan, 0, runs, missing)
    gflops = sum(n * float(table[b].gflops) for b, n in runs.items() if b in table) / chunks
    latency = sum(n * float(table[b].latency_ms) for b, n in runs.items() if b in table) / chunks
    if missing:
        gflops = latency = math.nan
    return ChunkCost(gflops, latency + overhead / chunks, overhead / chunks, chunks,
                     {",".join(map(str, b)): n for b, n in sorted(runs.items())}, missing)
