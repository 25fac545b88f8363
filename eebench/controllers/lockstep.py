"""A batch of episodes' controllers choosing one chunk each, their model runs batched.

At ``eval --controller SPEC --batch-size B`` every episode of a batch has its own copy of the
controller choosing its own budgets for the chunk, as it would alone. Each copy runs its
unchanged ``act(ctx, run)`` in a thread of its own, and ``run(budget)`` waits until every
episode still choosing has either asked for a run or chosen. Then each budget asked for runs
once, for the whole batch, over the chunk's shared cache (:mod:`eebench.policies.chunk`: a
second budget reuses the prefix, the backbone and the first velocity), each episode that asked
gets its own row, and the next round begins. Rounds are formed only when every episode is
waiting, so which budgets run, and in which order (sorted), follows from the episodes' own
choices alone: the same at any thread timing.

An episode is charged what its own runs would have computed alone
(:class:`~eebench.policies.chunk.WorkLedger`): on the same inputs, its decisions, budgets run and
their work are the ones it gets at batch size 1, its actions equal up to a batched matmul's
round-off (tested). Over a long contact-rich episode that round-off can move it onto another
trajectory, as it moves a static budget's batched episodes (``benchmarks/controller_batch.py``
measures how often). Rows that did not ask for a budget get it computed anyway (the batch runs
as one): what that costs is wall time, never what an episode is charged.

    >>> import torch
    >>> from eebench.controllers import parse_controller
    >>> from eebench.controllers.base import ChunkContext
    >>> from eebench.policies.exited import ExitedPolicy
    >>> ep = ExitedPolicy.load("smolvla-tiny")
    >>> batch = ep.sample_batch(batch_size=2)
    >>> controller = parse_controller("adaptive-steps").bind(ep)
    >>> contexts = [ChunkContext("reach-v3", "reach", {}) for _ in range(2)]
    >>> with ep.chunk(batch, torch.zeros(ep.noise_shape(2))) as chunk:
    ...     rows = choose([controller, controller], contexts, chunk)
    >>> [row.actions.shape[0] for row in rows], rows[0].runs[0].computed["prefix"]
    ([1, 1], 1)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from eebench.budget import Budget

if TYPE_CHECKING:
    import torch

    from eebench.controllers.base import ChunkContext, Controller
    from eebench.policies.chunk import RunWork


@dataclass
class RowChoice:
    """One episode's chunk: what its controller executes and what its runs were charged."""

    actions: torch.Tensor
    """(1, chunk_size, action_dim): the executed actions, this episode's row."""
    budget: Budget
    """The budget whose actions are executed."""
    runs: list[RunWork]
    """Per run the episode asked for, in order: what it computed and reused (``RunWork``)."""
    overhead_s: float = 0.0
    """The chunk's wall time less its model runs (the controllers' own time and the rounds')."""


class _Stopped(BaseException):
    """Raised in a controller's thread when the chunk is abandoned (an error or Ctrl-C elsewhere)."""


def choose(controllers: Sequence[Controller], contexts: Sequence[ChunkContext], chunk: Any,
           rows: Sequence[int] | None = None) -> list[RowChoice]:
    """Each ``controllers[k].act(contexts[k], run)`` over one chunk of the batch (``ExitedPolicy.chunk``);
    controller ``k`` chooses for the batch's row ``rows[k]`` (default: row ``k``)."""
    from eebench.policies.chunk import RunWork, needed_work

    n = len(controllers)
    rows = list(range(n)) if rows is None else list(rows)
    if not n == len(contexts) == len(rows):
        raise ValueError(f"{n} controllers for {len(contexts)} episodes and {len(rows)} rows")
    lock = threading.Condition()
    asked: dict[int, Budget] = {}  # row -> the budget it waits for
    answers: dict[int, Any] = {}
    outcomes: dict[int, Any] = {}  # row -> (actions, budget), or the exception its act raised
    stopped = False

    def runner(j: int):
        def run(budget) -> torch.Tensor:
            budget = chunk.exited.budget(budget)
            with lock:
                asked[j] = budget
                lock.notify_all()
                lock.wait_for(lambda: j in answers or stopped)
                if j not in answers:
                    raise _Stopped
                return answers.pop(j)

        return run

    def act(j: int) -> None:
        try:
            outcome = controllers[j].act(contexts[j], runner(j))
        except BaseException as err:  # noqa: BLE001  (re-raised in the caller's thread)
            outcome = err
        with lock:
            outcomes[j] = outcome
            lock.notify_all()

    ledgers = [chunk.cache.ledger() for _ in range(n)]
    runs: list[list[RunWork]] = [[] for _ in range(n)]
    model_s = 0.0
    t0 = time.perf_counter()
    threads = [threading.Thread(target=act, args=(j,), name=f"controller-{j}", daemon=True) for j in range(n)]
    try:
        for thread in threads:
            thread.start()
        while True:
            with lock:  # a round: every row is waiting for a run or has chosen
                lock.wait_for(lambda: len(asked) + len(outcomes) == n)
                round_ = dict(asked)
                asked.clear()
            if not round_:
                break
            results = {}
            for budget in sorted(set(round_.values())):
                started = time.perf_counter()
                actions = chunk.run(budget)
                seconds = time.perf_counter() - started
                model_s += seconds
                for j in (j for j, b in round_.items() if b == budget):
                    runs[j].append(RunWork(budget, ledgers[j].charge(budget), needed_work(budget, chunk.cache.options),
                                           seconds))
                    results[j] = actions[rows[j] : rows[j] + 1]
            with lock:
                answers.update(results)
                lock.notify_all()
    finally:
        with lock:
            stopped = True
            lock.notify_all()
        for thread in threads:
            thread.join()
    for j in range(n):
        if isinstance(outcomes.get(j), BaseException):
            raise outcomes[j]
    overhead = max(0.0, time.perf_counter() - t0 - model_s)
    return [RowChoice(outcomes[j][0], outcomes[j][1], runs[j], overhead) for j in range(n)]
