"""The rows the store writes: an episode, a profile, a distillation metric, and their defaults."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.execution import EXECUTIONS
from eebench.mode import DEFAULT_MODE
from eebench.mode import check as check_mode
from eebench.provenance import name_policy_id
from eebench.store.schema import NO_EXITS, STATIC_CONTROLLER, UNKNOWN_STEP_LIMIT

# The defaults a record's key columns get when left out, frozen here with the schema: a default
# is part of every key it fills, so it may change only with a migration (see the package
# docstring), never because a benchmark's own look or limit moved; and the store imports no
# benchmark code. tests/test_store.py checks them against the benchmarks' own (eebench.envs).
STOCK_LOOKS = {"metaworld": "faithful@480", "libero": "faithful@256"}
"""Each benchmark's stock look label: the ``render`` of a record written without one."""
LEGACY_LOOKS = ("default", "lerobot")
"""Schema v1's names of the stock look (a record without one; a ``lerobot-eval`` import)."""
STEP_LIMITS: dict[str, int | dict[str, int]] = {
    "metaworld": 500,  # lerobot's MetaworldEnv
    "libero": {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
}
"""Each benchmark's own episode limit (per LIBERO suite: lerobot's ``TASK_SUITE_MAX_STEPS``)."""


def default_step_limit(benchmark: str, group: str, task: str) -> int:
    """The benchmark's own episode limit for a task (lerobot's numbers); 0 for an unknown benchmark.

    >>> default_step_limit("metaworld", "easy", "reach-v3"), default_step_limit("libero", "libero_10", "libero_10:0")
    (500, 520)
    """
    limits = STEP_LIMITS.get(benchmark)
    if limits is None:
        return UNKNOWN_STEP_LIMIT
    if isinstance(limits, int):
        return limits
    if group not in limits:
        raise EEBenchError(f"{benchmark} group {group!r} of task {task} has no episode limit ({', '.join(limits)}); "
                           "give the record its step_limit")
    return limits[group]


def render_label(benchmark: str, render: str | None) -> str:
    """The stored label of a look: none, ``faithful`` or a schema-v1 name of the stock look -> the
    benchmark's stock label (``faithful`` for a benchmark eebench does not know).

        >>> render_label("libero", None), render_label("metaworld", "lerobot"), render_label("metaworld", "fast@64")
        ('faithful@256', 'faithful@480', 'fast@64')
    """
    if render is None or render in LEGACY_LOOKS or render == "faithful":
        return STOCK_LOOKS.get(benchmark, "faithful")
    return render


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode at one budget, or under one controller. ``latency_ms`` is the median
    inference time per chunk.

    ``budget`` is the fixed budget the episode ran (``controller`` ``static``), or None for a
    controller's episode (``controller`` its canonical spec): it ran no one budget, the budgets it
    ran are ``budget_counts`` and the one each chunk executed ``chunk_budgets``.

    ``policy`` is the name shown in reports; ``policy_id`` the weights' identity that keys the
    row (default :func:`name_policy_id`). ``render`` (default: the benchmark's stock look),
    ``mode`` and ``step_limit`` (default: the benchmark's own limit for the task) are part of the key.
    """

    policy: str
    exits_id: str
    benchmark: str
    group: str
    task: str
    budget: Budget | None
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
    # schema v6: see migrate_v6_budget_work
    budget_work: dict[str, dict[str, float]] | None = None
    # schema v7 (execution modes): see migrate_v7_execution; the defaults are a sync episode's
    execution: str = "sync"
    latency_model: str = "none"
    latency_scale: float = 1.0
    control_hz: float = 0.0
    executed_horizon: int = 0
    chunk_delays: list[int] | None = None
    stale_chunks: int | None = None

    def __post_init__(self) -> None:
        if (self.budget is None) != ((self.controller or STATIC_CONTROLLER) != STATIC_CONTROLLER):
            raise ValueError(f"an episode has a budget or a controller, not both nor neither: budget {self.budget}, "
                             f"controller {self.controller!r}")

    def row(self, run_id: int) -> tuple:
        """The ``episodes`` row in :data:`EPISODE_COLUMNS` order, defaults filled in."""
        V, A, D = self.budget.as_list() if self.budget is not None else (None, None, None)
        step_limit = (
            self.step_limit
            if self.step_limit is not None
            else default_step_limit(self.benchmark, self.group, self.task)
        )
        return (
            run_id, self.policy, self.policy_id or name_policy_id(self.policy), self.exits_id or NO_EXITS,
            self.benchmark, self.group, self.task, V, A, D, check_mode(self.mode), int(self.episode),
            int(self.seed), int(bool(self.success)), self.steps, int(step_limit), self.reward, self.latency_ms,
            render_label(self.benchmark, self.render),
        )

    def controller_row(self) -> tuple:
        """The v3 columns in :data:`CONTROLLER_COLUMNS` order."""
        return (self.controller or STATIC_CONTROLLER,
                None if self.budget_counts is None else json.dumps(self.budget_counts, sort_keys=True),
                None if self.chunk_budgets is None else json.dumps(self.chunk_budgets), self.chunks,
                self.controller_overhead_ms)

    def work_row(self) -> tuple:
        """The v6 columns in :data:`WORK_COLUMNS` order."""
        return (None if self.budget_work is None else json.dumps(self.budget_work, sort_keys=True),)

    def execution_key(self) -> tuple:
        """The v7 key columns in :data:`EXECUTION_KEY` order."""
        if self.execution not in EXECUTIONS:
            raise ValueError(f"execution {self.execution!r} is not one of {EXECUTIONS}")
        return (self.execution, self.latency_model, float(self.latency_scale), float(self.control_hz),
                int(self.executed_horizon))

    def execution_row(self) -> tuple:
        """The v7 columns in :data:`EXECUTION_COLUMNS` order."""
        return (*self.execution_key(), None if self.chunk_delays is None else json.dumps(list(self.chunk_delays)),
                self.stale_chunks)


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
    gflops_fvcore: float | None = None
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

    def fvcore_row(self) -> tuple:
        """The v7 columns in :data:`PROFILE_FVCORE_COLUMNS` order."""
        return (self.gflops_fvcore,)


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

