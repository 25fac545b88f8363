"""Running a controller inside lerobot-eval's rollout, and what each episode records.

:class:`ControlledHandle` is a policy handle for :func:`eebench.envs.rollout.run_task` (the
episode pipeline, :mod:`eebench.episodes`, runs it for ``eval --controller``): its
``policy.select_action`` keeps lerobot's action queue, and whenever the queue is empty it asks
the controller for the next chunk. The controller runs the exit-enabled policy through its public
API only (``ExitedPolicy.predict_action_chunk(batch, budget, noise=...)``), every run of one chunk
with the same noise: the episode's own (``EpisodeNoise``, which the rollout passes to
``predict_action_chunk``), so ``static:B`` executes exactly the actions ``--vad B`` executes. The instruction is read from the observation the
rollout hands the preprocessor (``batch["task"]``), as a deployed robot receives it.

Per episode (:attr:`ControlledHandle.episode_stats`): the chunks, the budgets run (counts, every
run counted: a probe is paid for), the budget executed per chunk, and the controller's own time
(the chunk's wall time minus its model runs), which cost accounting adds to each chunk.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from eebench.budget import Budget
from eebench.controllers.base import ChunkContext, Controller
from eebench.mode import DEFAULT_MODE, Mode

@dataclass
class EpisodeStats:
    chunks: int = 0
    runs: Counter = field(default_factory=Counter)  # budget -> model runs
    executed: list = field(default_factory=list)  # budget executed per chunk
    overhead_s: float = 0.0

    def budget_counts(self) -> dict[str, int]:
        """``{"V,A,D": runs}`` (:attr:`Budget.key`): the JSON the store keeps."""
        return {b.key: n for b, n in sorted(self.runs.items())}

    def chunk_budgets(self) -> list[str]:
        """The budget executed at each chunk, as ``"V,A,D"`` (:attr:`Budget.key`)."""
        return [b.key for b in self.executed]

    @property
    def overhead_ms_per_chunk(self) -> float | None:
        return 1000.0 * self.overhead_s / self.chunks if self.chunks else None

    def report(self) -> dict:
        """What the episode's stored record keeps of it (:class:`~eebench.store.EpisodeRecord`'s controller fields)."""
        return {"budget_counts": self.budget_counts(), "chunk_budgets": self.chunk_budgets(), "chunks": self.chunks,
                "controller_overhead_ms": self.overhead_ms_per_chunk}


class _ControlledPolicy:
    """The lerobot-facing side: select_action / reset / eval like a lerobot policy."""

    _queues = None  # the rollout asks for lerobot's queues first; ours is _action_queue

    def __init__(self, owner: ControlledHandle) -> None:
        self._owner = owner
        self._action_queue: deque = deque()

    def __getattr__(self, name: str) -> Any:  # config, parameters, ... come from the real policy
        return getattr(self._owner.exited.policy, name)

    def reset(self) -> None:
        self._owner.exited.policy.reset()
        self._action_queue.clear()
        self._owner.start_episode()

    def eval(self):
        self._owner.exited.policy.eval()
        return self

    def predict_action_chunk(self, batch: dict, noise=None):
        """One chunk at the budget the controller chooses; the rollout passes each episode's noise
        (``EpisodeNoise``) here, as it does to a plain policy."""
        return self._owner.next_chunk(batch, noise)

    def select_action(self, batch: dict):
        if not self._action_queue:
            chunk = self._owner.next_chunk(batch)
            n = self._owner.exited.policy.config.n_action_steps
            self._action_queue.extend(chunk.transpose(0, 1)[:n])
        return self._action_queue.popleft()


class ControlledHandle:
    """A rollout handle whose chunks a controller chooses, every run in ``mode``; ``task`` (set by
    whoever runs the episodes, before a task's episodes) is what the controller is told it runs."""

    def __init__(self, exited, controller: Controller, mode: Mode = DEFAULT_MODE) -> None:
        self.exited = exited
        self.controller = controller
        self.mode = mode
        self.policy = _ControlledPolicy(self)
        self.task: str | None = None
        self.instruction = ""
        self.episode_stats = EpisodeStats()

    @property
    def postprocessor(self):
        return self.exited.postprocessor

    def preprocessor(self, batch: dict) -> dict:
        task = batch.get("task")
        if task:
            self.instruction = str(task[0] if isinstance(task, (list, tuple)) else task)
        return self.exited.preprocessor(batch)

    def start_episode(self) -> None:
        self.controller.reset()
        self.episode_stats = EpisodeStats()

    def next_chunk(self, observation: dict, noise=None):
        import torch

        stats = self.episode_stats
        device = next(self.exited.policy.parameters()).device
        if noise is None:  # lerobot's sample_noise: torch.normal(0, 1, size, float32, device), global RNG
            noise = torch.normal(mean=0.0, std=1.0, size=self.exited.noise_shape(1), dtype=torch.float32, device=device)
        model_s = 0.0

        def run(budget: Budget):
            nonlocal model_s
            t0 = time.perf_counter()
            actions = self.exited.predict_action_chunk(observation, budget, noise=noise, mode=self.mode)
            if device.type == "cuda":
                torch.cuda.synchronize()
            model_s += time.perf_counter() - t0
            stats.runs[budget] += 1
            return actions

        ctx = ChunkContext(task=self.task or "", instruction=self.instruction, observation=observation,
                           chunk_index=stats.chunks, history=tuple(stats.executed))
        t0 = time.perf_counter()
        actions, budget = self.controller.act(ctx, run)
        stats.overhead_s += max(0.0, time.perf_counter() - t0 - model_s)
        stats.chunks += 1
        stats.executed.append(budget)
        return actions
