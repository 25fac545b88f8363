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
    """The controller's own time: the CPU time of its decisions (its thread's, waiting for runs excluded)."""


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
    lock = threading.Lock()
    everyone_waits = threading.Event()  # set when every row has asked for a run or chosen
    answered = [threading.Event() for _ in range(n)]
    asked: dict[int, Budget] = {}  # row -> the budget it waits for
    answers: dict[int, Any] = {}
    outcomes: dict[int, Any] = {}  # row -> (actions, budget), or the exception its act raised
    own = [0.0] * n  # CPU seconds of each row's own thread: its controller's decisions
    choosing = n  # rows neither waiting nor done
    stopped = False

    def settle() -> None:  # under the lock: one more row waits or is done
        nonlocal choosing
        choosing -= 1
        if choosing == 0:
            everyone_waits.set()

    def runner(j: int):
        def run(budget) -> torch.Tensor:
            budget = chunk.exited.budget(budget)
            with lock:
                asked[j] = budget
                settle()
            answered[j].wait()
            answered[j].clear()
            if stopped:
                raise _Stopped
            return answers.pop(j)

        return run

    def act(j: int) -> None:
        start = time.thread_time()
        try:
            outcome = controllers[j].act(contexts[j], runner(j))
        except BaseException as err:  # noqa: BLE001  (re-raised in the caller's thread)
            outcome = err
        own[j] = time.thread_time() - start
        with lock:
            outcomes[j] = outcome
            settle()

    ledgers = [chunk.cache.ledger() for _ in range(n)]
    runs: list[list[RunWork]] = [[] for _ in range(n)]
    threads = [threading.Thread(target=act, args=(j,), name=f"controller-{j}", daemon=True) for j in range(n)]
    try:
        for thread in threads:
            thread.start()
        while True:
            everyone_waits.wait()  # a round: every row is waiting for a run or has chosen
            with lock:
                round_ = dict(asked)
                asked.clear()
                everyone_waits.clear()
                choosing = len(round_)
            if not round_:
                break
            for budget in sorted(set(round_.values())):
                started = time.perf_counter()
                actions = chunk.run(budget)
                seconds = time.perf_counter() - started
                for j in (j for j, b in round_.items() if b == budget):
                    runs[j].append(RunWork(budget, ledgers[j].charge(budget), needed_work(budget, chunk.cache.options),
                                           seconds))
                    answers[j] = actions[rows[j] : rows[j] + 1]
            for j in round_:
                answered[j].set()
    finally:
        stopped = True
        for event in answered:
            event.set()
        for thread in threads:
            thread.join()
    for j in range(n):
        if isinstance(outcomes.get(j), BaseException):
            raise outcomes[j]
    return [RowChoice(outcomes[j][0], outcomes[j][1], runs[j], own[j]) for j in range(n)]
