"""The actions a robot executes while its policy computes: naive async execution and real-time chunking.

The protocol (the real-time chunking paper's simulation protocol, generalised to any delay): the
simulator is frozen during inference and stepped, never paced by a wall clock. Chunks have ``H``
actions (the policy's ``chunk_size``); ``s`` is the executed horizon (``n_action_steps``); ``d`` is
the delay of every chunk of the run's budget, in control steps (:mod:`eebench.execution`).

* The first chunk of an episode is computed with the world waiting (the robot starts at rest):
  its ``s`` first actions run, as under ``sync``.
* At each later chunk boundary the policy sees the current observation; ``L`` is what is left of
  the plan (the previous chunk from the current step on). While the chunk is computed the robot
  executes ``L[0..d-1]`` (the benchmark's hold action at a step where ``L`` has run out), then the
  new chunk ``C`` from its index ``d``: the executed segment is ``L[:d] + C[d:s]``, ``max(s, d)``
  steps, after which the next boundary comes and ``L`` is ``C[max(s, d):]``.
* ``d = 0`` is ``sync`` exactly (the same actions, bit for bit); ``d >= s`` executes nothing of
  ``C`` before the next boundary, only what of it the next boundary's ``L[:d]`` holds; ``d >= H``
  leaves nothing of ``C`` at all (a *stale* chunk: counted and stored with the episode).
* ``rtc`` computes each chunk after the first with lerobot's guidance,
  ``predict_action_chunk(batch, inference_delay=d, prev_chunk_left_over=L)``, ``L`` in the
  model's action space (before the postprocessor): lerobot's ``RTCConfig`` with
  ``execution_horizon = H - s`` (where lerobot's soft prefix mask ends: the paper's
  ``H - s``, not the executed horizon; lerobot cuts it to ``len(L)``) and ``max_guidance_weight``
  the budget's ``D`` (the number of flow steps). The guidance differentiates with autograd, so
  those chunks run under ``torch.no_grad``, not ``torch.inference_mode``.

    >>> from eebench.envs.realtime import executed_plan
    >>> executed_plan(leftover=5, chunk=10, horizon=5, delay=3)   # (source, index) per step, then what is left
    ([('prev', 0), ('prev', 1), ('prev', 2), ('new', 3), ('new', 4)], 5)
    >>> executed_plan(leftover=2, chunk=10, horizon=5, delay=4)
    ([('prev', 0), ('prev', 1), ('hold', 2), ('hold', 3), ('new', 4)], 5)
    >>> executed_plan(leftover=5, chunk=10, horizon=5, delay=12)[1]   # a stale chunk: nothing of it is left
    0
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Sequence
from typing import Any

from eebench.errors import EEBenchError

HOLD = None
"""A step with no action to execute: the rollout executes the benchmark's hold action."""


def executed_plan(leftover: int, chunk: int, horizon: int, delay: int) -> tuple[list[tuple[str, int]], int]:
    """What runs from one chunk boundary to the next: per step ``("prev", i)`` (the leftover's
    action ``i``), ``("hold", i)`` (the leftover ran out) or ``("new", i)`` (the new chunk's action
    ``i``); and how many of the new chunk's actions are left for the next boundary."""
    steps = max(horizon, delay)
    plan = [(("prev" if i < leftover else "hold") if i < delay else "new", i) for i in range(steps)]
    return plan, max(0, chunk - steps)


@contextlib.contextmanager
def realtime_chunking(policy: Any, guidance_weight: float, horizon: int):
    """Within the block, lerobot's real-time chunking is on for ``policy`` (a lerobot
    SmolVLA/pi0/pi0.5 policy): an ``RTCConfig`` with ``execution_horizon = chunk_size - horizon``
    and ``max_guidance_weight = guidance_weight``, installed the way lerobot does
    (``config.rtc_config`` and ``init_rtc_processor``); the policy's own state comes back after."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    supports = getattr(policy, "supports_rtc", None)
    if supports is None or not supports():
        raise EEBenchError(f"--execution rtc: lerobot's {type(policy).__name__} does not support real-time "
                           "chunking (SmolVLA, pi0 and pi0.5 do); use --execution async")
    config, model = policy.config, policy.model
    saved = config.rtc_config, policy.rtc_processor, model.rtc_processor
    config.rtc_config = RTCConfig(execution_horizon=max(1, config.chunk_size - horizon),
                                  max_guidance_weight=float(guidance_weight))
    policy.init_rtc_processor()
    try:
        yield policy.rtc_processor
    finally:
        config.rtc_config, policy.rtc_processor, model.rtc_processor = saved


class RealtimeActions:
    """The rollout's action source under ``async`` and ``rtc`` (see the module docstring): a drop-in
    for the rollout's synchronous chunk queue. Each call returns the next step's action of every
    episode (model space, (n, action_dim)) or :data:`HOLD`; ``delays`` is ``(step, d)`` per chunk."""

    chunked = True

    def __init__(self, policy: Any, noise: Any, delay: int, rtc: bool = False):
        cfg = policy.config
        self.policy, self.noise, self.delay, self.rtc = policy, noise, int(delay), bool(rtc)
        self.chunk_size, self.horizon = int(cfg.chunk_size), int(cfg.n_action_steps)
        self.queue: deque = deque()
        self.leftover = None  # (n, len(L), action_dim) in the model's space; None before the first chunk
        self.delays: list[tuple[int, int]] = []
        self.step = 0

    @property
    def needs_grad(self) -> bool:
        """Whether the model call needs autograd (the guidance differentiates)."""
        return self.rtc

    def runs_model(self) -> bool:
        return not self.queue

    def stale(self, d: int) -> bool:
        return d >= self.chunk_size

    def __call__(self, batch: dict, rows: Sequence[int] | None = None, n: int | None = None) -> Any:
        if not self.queue:
            self._boundary(batch, rows, n)
        self.step += 1
        return self.queue.popleft()

    def _boundary(self, batch: dict, rows: Sequence[int] | None, n: int | None) -> None:
        first = self.leftover is None
        d = 0 if first else self.delay
        kwargs = {}
        if self.rtc and not first:
            left = self.leftover if rows is None or len(rows) == n else self.leftover[list(rows)]
            kwargs = {"inference_delay": d, "prev_chunk_left_over": left}
        chunk = self.policy.predict_action_chunk(batch, noise=self.noise.draw(rows), **kwargs)
        if rows is not None and len(rows) != n:
            whole = chunk.new_zeros((n, *chunk.shape[1:]))
            whole[list(rows)] = chunk
            chunk = whole
        length = 0 if first else self.leftover.shape[1]
        plan, _ = executed_plan(length, self.chunk_size, self.horizon, d)
        for source, i in plan:
            self.queue.append(chunk[:, i] if source == "new" else self.leftover[:, i] if source == "prev" else HOLD)
        self.leftover = chunk[:, len(plan):]
        self.delays.append((self.step, d))

    def report(self, steps: int) -> dict:
        """What an episode that ran ``steps`` steps stores: each of its chunks' delay, and how many were stale."""
        delays = [d for at, d in self.delays if at < steps]
        return {"chunk_delays": delays, "stale_chunks": sum(self.stale(d) for d in delays)}
