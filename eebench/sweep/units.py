"""A sweep spec planned against a policy: its budgets, its units, what the store already holds,
and how long the rest should take.

A unit (:class:`eebench.backends.Unit`) is one (task, budget, mode) and a block of episode
indices: the grain a backend hands to a worker. Units come in a fixed order for a spec and a policy, so ``--shard
K/N`` (every N-th unit,
starting at the K-th) splits the same sweep the same way on every machine of a job array.

    >>> from eebench import Budget
    >>> from eebench.sweep.units import plan_units, shard
    >>> units = plan_units(["reach-v3"], [Budget(8, 8, 10), Budget(4, 8, 10)], ["exits"], episodes=5, block=2)
    >>> [u.label for u in units[:3]]
    ['reach-v3 (8,8,10) exits ep 0-1', 'reach-v3 (8,8,10) exits ep 2-3', 'reach-v3 (8,8,10) exits ep 4']
    >>> len(shard(units, "1/2")), len(shard(units, "2/2"))
    (3, 3)
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence

from eebench.backends import Unit
from eebench.budget import Budget
from eebench.errors import EEBenchError


def sweep_budgets(spec, policy) -> list:
    """The spec's budgets for an :class:`~eebench.policies.exited.ExitedPolicy`: its axes, grid and
    explicit budgets (validated against the policy's depths and exits), full budget first, no repeats."""
    out = [policy.full_budget]
    for axis in spec.axes:
        out += policy.budgets(axis, steps=spec.steps)
    if spec.grid:
        out += policy.budgets("grid", steps=spec.steps)
    out += [policy.budget(b) for b in spec.budgets]
    return list(dict.fromkeys(out))


def plan_units(tasks: Sequence[str], budgets: Sequence[Budget], modes: Sequence[str], episodes: int,
               block: int) -> list[Unit]:
    """Every (task, budget, mode) with its episodes ``0..episodes-1`` cut into blocks of ``block``,
    task by task (a worker keeps one task's envs warm across its budgets)."""
    if block < 1:
        raise EEBenchError(f"--block {block}: give at least 1")
    blocks = [tuple(range(k, min(k + block, episodes))) for k in range(0, episodes, block)]
    return [Unit(task, b, mode, eps) for task in tasks for mode in modes for b in budgets for eps in blocks]


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` -> (K, N) with 1 <= K <= N."""
    try:
        k, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise EEBenchError(f"--shard {text!r} is not K/N (e.g. --shard 2/8 runs the second of 8 shards)") from None
    if not 1 <= k <= n:
        raise EEBenchError(f"--shard {text}: K must be between 1 and N")
    return k, n


def shard(units: Sequence[Unit], spec: str | None) -> list[Unit]:
    """Shard ``K/N`` of the units: every N-th unit from the K-th (None: all of them)."""
    if spec is None:
        return list(units)
    k, n = parse_shard(spec)
    return [u for i, u in enumerate(units) if i % n == k - 1]


def seconds_per_step(store, policy: str) -> float | None:
    """Measured wall seconds per env step of this policy's finished eval runs in the store (all
    policies' when it has none); None when the store has no finished run with episodes."""
    import pandas as pd

    runs = store.runs("eval")
    if runs.empty:
        return None
    runs = runs[(runs["status"] == "ok") & runs["ended_at"].notna() & (runs["n_episodes"] > 0)]
    mine = runs[runs["policy"] == policy]
    runs = mine if not mine.empty else runs
    if runs.empty:
        return None
    episodes = store.episodes(mode=None, execution=None)  # every run's steps, with or without latency
    steps = episodes.groupby("run_id")["steps"].sum()
    wall = (pd.to_datetime(runs["ended_at"]) - pd.to_datetime(runs["started_at"])).dt.total_seconds()
    total_steps = float(sum(steps.get(r, 0) for r in runs["id"]))
    return float(wall.sum()) / total_steps if total_steps > 0 else None


def expected_steps(store, benchmark: str, task: str, limit: int) -> float:
    """Steps an episode of ``task`` should take: the stored mean where episodes exist (they stop at
    success), else the limit."""
    df = store.episodes(benchmark=benchmark, task=task, mode=None)
    if df.empty:
        return float(limit)
    return float(min(limit, statistics.fmean(df["steps"].fillna(limit))))
