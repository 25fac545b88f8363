"""The rows the store writes: an episode, a profile, a distillation metric, and their defaults."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from eebench.budget import Budget
from eebench.mode import DEFAULT_MODE
from eebench.mode import check as check_mode
from eebench.provenance import name_policy_id
from eebench.store.schema import NO_EXITS, STATIC_CONTROLLER, UNKNOWN_STEP_LIMIT


def default_step_limit(benchmark: str, group: str, task: str) -> int:
    """The benchmark's own episode limit for a task (lerobot's numbers); 0 for an unknown benchmark."""
    from eebench.envs.registry import BENCHMARKS, benchmark_spec

    if benchmark not in BENCHMARKS:
        return UNKNOWN_STEP_LIMIT
    return int(benchmark_spec(benchmark).episode_limit(group, task))


def _render_label(benchmark: str, render: str | None) -> str:
    from eebench.envs.look import render_label

    return render_label(benchmark, render)



@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode at one budget. ``latency_ms`` is the median inference time per chunk.

    ``policy`` is the name shown in reports; ``policy_id`` the weights' identity that keys the
    row (default :func:`name_policy_id`). ``render`` (default: the benchmark's stock look),
    ``mode`` and ``step_limit`` (default: the benchmark's own limit for the task) are part of the key.
    """

    policy: str
    exits_id: str
    benchmark: str
    group: str
    task: str
    budget: Budget
    episode: int
    seed: int
    success: bool
    steps: int | None = None
    reward: float | None = None
    latency_ms: float | None = None
    render: str | None = None
    mode: str = DEFAULT_MODE
    step_limit: int | None = None
    policy_id: str | None = None
    # schema v3 (controllers): see migrate_v3_controllers
    controller: str = STATIC_CONTROLLER
    budget_counts: dict[str, int] | None = None
    chunk_budgets: list[str] | None = None
    chunks: int | None = None
    controller_overhead_ms: float | None = None

    def row(self, run_id: int) -> tuple:
        """The ``episodes`` row in :data:`EPISODE_COLUMNS` order, defaults filled in."""
        b = self.budget
        step_limit = self.step_limit if self.step_limit is not None else default_step_limit(self.benchmark, self.group, self.task)
        return (
            run_id, self.policy, self.policy_id or name_policy_id(self.policy), self.exits_id or NO_EXITS,
            self.benchmark, self.group, self.task, b.V, b.A, b.D, check_mode(self.mode), int(self.episode),
            int(self.seed), int(bool(self.success)), self.steps, int(step_limit), self.reward, self.latency_ms,
            _render_label(self.benchmark, self.render),
        )

    def controller_row(self) -> tuple:
        """The v3 columns in :data:`CONTROLLER_COLUMNS` order."""
        return (self.controller or STATIC_CONTROLLER,
                None if self.budget_counts is None else json.dumps(self.budget_counts, sort_keys=True),
                None if self.chunk_budgets is None else json.dumps(self.chunk_budgets), self.chunks,
                self.controller_overhead_ms)


@dataclass(frozen=True)
class ProfileRecord:
    """Cost of one action chunk at one budget on one device/dtype for given inputs, in one mode.

    ``inputs`` describes what was fed (cameras, resolution, token counts, batch); its hash is part
    of the unique key so profiles of different inputs sit side by side, as is ``mode``. Like an
    episode, a profile is keyed by ``policy_id`` (the weights' identity, default
    :func:`name_policy_id`), so the costs of a checkpoint join its episodes however its path was typed.
    """

    policy: str
    exits_id: str
    budget: Budget
    device: str
    dtype: str
    gflops_profiler: float | None = None
    gflops_full: float | None = None
    breakdown: dict[str, Any] = field(default_factory=dict)
    latency_median_ms: float | None = None
    latency_p10_ms: float | None = None
    latency_p90_ms: float | None = None
    peak_memory_mb: float | None = None
    params_added: int | None = None
    inputs: dict[str, Any] = field(default_factory=dict)
    mode: str = DEFAULT_MODE
    policy_id: str | None = None

    @property
    def inputs_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def row(self, run_id: int) -> tuple:
        """The ``profile_records`` row in :data:`PROFILE_COLUMNS` order."""
        b = self.budget
        return (
            run_id, self.policy, self.exits_id or NO_EXITS, b.V, b.A, b.D, self.device, self.dtype,
            self.gflops_profiler, self.gflops_full, json.dumps(self.breakdown, sort_keys=True, default=str),
            self.latency_median_ms, self.latency_p10_ms, self.latency_p90_ms, self.peak_memory_mb,
            self.params_added, json.dumps(self.inputs, sort_keys=True, default=str), self.inputs_hash,
            check_mode(self.mode),
        )

    def identity_row(self) -> tuple:
        """The v4 columns in :data:`PROFILE_IDENTITY_COLUMNS` order."""
        return (self.policy_id or name_policy_id(self.policy),)


@dataclass(frozen=True)
class DistilMetric:
    """One logged distillation metric (e.g. a loss) of the exit at ``depth`` on ``axis``."""

    policy: str
    exits_id: str
    axis: str  # "vlm" or "expert"
    depth: int
    metric: str
    value: float
    step: int | None = None

