"""Running a controller inside lerobot-eval's rollout, and what each episode records.

:class:`ControlledHandle` is a policy handle for :func:`eebench.envs.rollout.run_task` (the
episode pipeline, :mod:`eebench.episodes`, runs it for ``eval --controller``): its
``policy.select_action`` keeps lerobot's action queue, and whenever the queue is empty it asks
the controller for the next chunk. Each chunk is one ``ExitedPolicy.chunk(observation, noise)``:
the controller's ``run(budget)`` calls share what runs of one observation and one noise draw
have in common (:mod:`eebench.policies.chunk`) and each returns exactly what
``predict_action_chunk(observation, budget, noise=noise)`` returns. The noise is the episode's own
(``EpisodeNoise``, which the rollout passes to ``predict_action_chunk``), so ``static:B`` executes
exactly the actions ``--vad B`` executes. The instruction is read from the observation the rollout
hands the preprocessor (``batch["task"]``), as a deployed robot receives it.

Per episode (:attr:`ControlledHandle.rows`, one per episode of the batch the rollout steps
together): the chunks, the budgets run (counts, every run counted: a probe is paid for), the work
each budget's runs computed (per phase, as a share of that budget's own: what the shared cost is
summed from), the budget executed per chunk, the model's measured time and the controller's own
time (the CPU time of its decisions, waiting for runs excluded). Episodes stepped together each
choose their own budgets, their runs batched (:mod:`eebench.controllers.lockstep`), each charged
what its own runs compute.
"""

from __future__ import annotations

import copy
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

from eebench.controllers.base import ChunkContext, Controller
from eebench.mode import DEFAULT_MODE, Mode


@dataclass
class EpisodeStats:
    chunks: int = 0
    runs: Counter = field(default_factory=Counter)  # budget -> model runs
    work: dict = field(default_factory=dict)  # budget -> {phase: summed share of that budget's own work computed}
    executed: list = field(default_factory=list)  # budget executed per chunk
    model_s: float = 0.0
    overhead_s: float = 0.0

    def add_runs(self, runs) -> None:
        """Count a chunk's runs (:class:`eebench.policies.chunk.RunWork`)."""
        for run in runs:
            self.runs[run.budget] += 1
            work = self.work.setdefault(run.budget, {})
            for phase, share in run.fractions().items():
                work[phase] = work.get(phase, 0.0) + share
            self.model_s += run.seconds

    def budget_counts(self) -> dict[str, int]:
        """``{"V,A,D": runs}`` (:attr:`Budget.key`): the JSON the store keeps."""
        return {b.key: n for b, n in sorted(self.runs.items())}

    def budget_work(self) -> dict[str, dict[str, float]]:
        """``{"V,A,D": {phase: share}}``: per budget, the summed share of its own work its runs computed
        (a fresh run: 1 in every phase it has; the JSON the store keeps beside ``budget_counts``)."""
        return {b.key: {k: round(v, 9) for k, v in sorted(w.items())} for b, w in sorted(self.work.items())}

    def chunk_budgets(self) -> list[str]:
        """The budget executed at each chunk, as ``"V,A,D"`` (:attr:`Budget.key`)."""
        return [b.key for b in self.executed]

    @property
    def overhead_ms_per_chunk(self) -> float | None:
        return 1000.0 * self.overhead_s / self.chunks if self.chunks else None

    @property
    def model_ms_per_chunk(self) -> float | None:
        """Measured model time per chunk (shared runs: what was actually computed)."""
        return 1000.0 * self.model_s / self.chunks if self.chunks else None

    def report(self) -> dict:
        """What the episode's stored record keeps of it (:class:`~eebench.store.EpisodeRecord`'s controller fields)."""
        return {"budget_counts": self.budget_counts(), "chunk_budgets": self.chunk_budgets(), "chunks": self.chunks,
                "controller_overhead_ms": self.overhead_ms_per_chunk, "budget_work": self.budget_work()}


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


@dataclass(frozen=True)
class ControlledRecipe:
    """The picklable recipe a worker process rebuilds a :class:`ControlledHandle` from: the
    policy's recipe (:class:`~eebench.backends.PolicyRecipe`) and the controller as the driver
    bound it (defaults resolved, fitted controllers fitted), so every worker runs the same one.

        >>> from eebench.backends import PolicyRecipe
        >>> from eebench.controllers import parse_controller
        >>> ControlledRecipe(PolicyRecipe("smolvla-tiny"), parse_controller("adaptive-steps")).policy.source
        'smolvla-tiny'
    """

    policy: Any
    """The policy's :class:`~eebench.backends.PolicyRecipe`."""
    controller: Controller
    """The bound controller (each episode resets it, so a copy per process behaves the same)."""
    mode: Mode = DEFAULT_MODE
    """Run mode of every run the controller makes."""

    def __call__(self, meta: bool = False) -> ControlledHandle:
        return self.on(self.policy(meta=meta))

    def on(self, exited) -> ControlledHandle:
        """The handle on an already loaded policy (a worker keeps one across recipes that share it)."""
        return ControlledHandle(exited, self.controller, mode=self.mode)


class ControlledHandle:
    """A rollout handle whose chunks a controller chooses, every run in ``mode``; ``task`` (set by
    whoever runs the episodes, before a task's episodes) is what the controller is told it runs."""

    def __init__(self, exited, controller: Controller, mode: Mode = DEFAULT_MODE) -> None:
        self.exited = exited
        self.controller = controller
        self.mode = mode
        self.policy = _ControlledPolicy(self)
        self.task: str | None = None
        self.instructions: list[str] = []
        """Per episode of the batch: the instruction the rollout handed the preprocessor."""
        self.rows: list[EpisodeStats] = []
        """Per episode of the batch (sized at its first chunk): what it ran."""
        self.ended: set[int] = set()
        """Rows whose episode has ended (the rollout says so): their controllers choose no more."""
        self._controllers: list[Controller] = []

    @property
    def instruction(self) -> str:
        return self.instructions[0] if self.instructions else ""

    @instruction.setter
    def instruction(self, text: str) -> None:
        self.instructions = [text]

    @property
    def episode_stats(self) -> EpisodeStats:
        """The stats of the one episode this handle runs (a batch of one: the server's episodes)."""
        if len(self.rows) > 1:
            raise RuntimeError(f"{len(self.rows)} episodes run together: read handle.rows")
        return self.rows[0] if self.rows else EpisodeStats()

    def end_episode(self, row: int) -> None:
        """Row ``row``'s episode ended while the batch runs on: nothing more is chosen or counted for it."""
        self.ended.add(row)

    def episode_reports(self) -> list[dict]:
        """Per episode of the batch just run: its stored controller fields (the rollout's ``report``)."""
        return [stats.report() for stats in self.rows]

    @property
    def postprocessor(self):
        return self.exited.postprocessor

    def preprocessor(self, batch: dict) -> dict:
        task = batch.get("task")
        if task:
            self.instructions = [str(t) for t in task] if isinstance(task, (list, tuple)) else [str(task)]
        return self.exited.preprocessor(batch)

    def start_episode(self) -> None:
        """A new batch of episodes (the rollout's ``policy.reset()``): stats and controllers come fresh
        at its first chunk, one per episode."""
        self.rows, self._controllers, self.ended = [], [], set()

    def _start_rows(self, n: int) -> None:
        self.rows = [EpisodeStats() for _ in range(n)]
        self._controllers = [copy.copy(self.controller) for _ in range(n)]
        for controller in self._controllers:
            controller.reset()

    def next_chunk(self, observation: dict, noise=None):
        """One chunk for every episode of the batch (rows of ``observation``), each at the budgets
        its own controller chooses (:mod:`eebench.controllers.lockstep`)."""
        import torch

        from eebench.controllers.lockstep import choose
        from eebench.policies.rows import split_batch

        m = _batch_size(observation)
        if not self.rows:
            self._start_rows(m)
        n = len(self.rows)
        running = [j for j in range(n) if j not in self.ended]  # an ended episode's env ignores its actions
        if m == n:  # every episode's row, ended ones too (they get zeros)
            positions = running
        elif m == len(running):  # the running episodes' rows only (the rollout's batches)
            positions = list(range(m))
        else:
            raise ValueError(f"a batch of {m} rows for {n} episodes of which {len(running)} run")
        if noise is None:  # lerobot's sample_noise: torch.normal(0, 1, size, float32, device), global RNG
            device = next(self.exited.policy.parameters()).device
            noise = torch.normal(mean=0.0, std=1.0, size=self.exited.noise_shape(m), dtype=torch.float32, device=device)
        instructions = self.instructions if len(self.instructions) == m else [self.instruction] * m
        observations = split_batch(observation, m) if m > 1 else [observation]
        contexts = [ChunkContext(task=self.task or "", instruction=instructions[p], observation=observations[p],
                                 chunk_index=self.rows[j].chunks, history=tuple(self.rows[j].executed))
                    for j, p in zip(running, positions, strict=True)]
        with self.exited.chunk(observation, noise, mode=self.mode) as chunk:
            choices = choose([self._controllers[j] for j in running], contexts, chunk, rows=positions)
        actions = {}
        for j, p, choice in zip(running, positions, choices, strict=True):
            stats = self.rows[j]
            stats.add_runs(choice.runs)
            stats.overhead_s += choice.overhead_s
            stats.chunks += 1
            stats.executed.append(choice.budget)
            actions[p] = choice.actions
        idle = torch.zeros_like(choices[0].actions)
        return torch.cat([actions.get(p, idle) for p in range(m)])


def _batch_size(observation: dict) -> int:
    return next(len(v) for v in observation.values() if hasattr(v, "shape") and len(v.shape))
