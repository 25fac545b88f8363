"""A real writer process for the store tests: writes episodes one by one, resuming what exists.

    python tests/store_writer.py STORE WORKER N_TASKS N_EPISODES [SLEEP_S]

Prints ``wrote <count>`` after each committed episode so a test can kill it mid-way.
"""

from __future__ import annotations

import sys
import time

from eebench.budget import Budget
from eebench.store import EpisodeRecord, ResultsStore

BUDGET = Budget(16, 16, 10)


def record(worker: str, task: int, episode: int) -> EpisodeRecord:
    return EpisodeRecord(
        policy="writer-policy", exits_id="none", benchmark="metaworld", group="easy",
        task=f"task-{worker}-{task}", budget=BUDGET, episode=episode, seed=1000 + episode,
        success=(task + episode) % 3 == 0, steps=100 + episode, reward=float(episode), latency_ms=5.0,
    )


def write(path: str, worker: str, n_tasks: int, n_episodes: int, sleep_s: float = 0.0, verbose: bool = False) -> int:
    """Write every missing episode of ``n_tasks`` x ``n_episodes``; returns how many were new."""
    store = ResultsStore.open(path)
    run = store.start_run("eval", policy="writer-policy", device="cpu", extra={"worker": worker})
    new = 0
    for task in range(n_tasks):
        done = store.finished_episodes("writer-policy", "none", "metaworld", f"task-{worker}-{task}", BUDGET)
        for episode in range(n_episodes):
            if (episode, 1000 + episode) in done:
                continue  # resume: the caller skips what the store already has
            new += store.add_episode(run, record(worker, task, episode))
            if verbose:
                print(f"wrote {new}", flush=True)
            if sleep_s:
                time.sleep(sleep_s)
    store.finish_run(run, "ok")
    store.close()
    return new


if __name__ == "__main__":
    args = sys.argv[1:]
    write(args[0], args[1], int(args[2]), int(args[3]), float(args[4]) if len(args) > 4 else 0.0, verbose=True)
