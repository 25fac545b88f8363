"""Hand-made stores for the analysis commands, written through the store's real write path."""

from __future__ import annotations

from pathlib import Path

from eebench.budget import Budget
from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

POLICY = "smolvla-metaworld"
FULL = (16, 16, 10)
TASKS = [("easy", "reach-v3"), ("easy", "button-press-v3"), ("medium", "basketball-v3")]


def outcome(task_index: int, budget, mode: str, seed: int) -> bool:
    """A fixed, budget- and mode-dependent pattern (exits beat truncation at shallow depth)."""
    V, A, D = budget
    depth = min(V / FULL[0], A / FULL[1])
    p = {"exits": 0.5 + 0.3 * depth, "truncate": 0.9 * depth ** 2, "no-kv-synthesis": 0.5 + 0.25 * depth}[mode]
    return ((seed * 37 + task_index * 11 + V * 3 + A * 5 + D) % 100) / 100 < p


def write_episodes(store: ResultsStore, cells, episodes: int = 6, seed: int = 1000, render: str = "fast@64",
                   wins=outcome) -> None:
    """Episodes of ``(budget, mode)`` cells on every task in :data:`TASKS`; ``wins(task index, budget, mode, seed)``."""
    run = store.start_run("eval", policy=POLICY, exits_id="none", device="cpu",
                          argv=["eebench", "eval", "--policy", POLICY])
    recs = [EpisodeRecord(POLICY, "none", "metaworld", group, task, Budget(*b), e, seed + e,
                          wins(ti, b, mode, seed + e), 10, 1.0, 5.0, render=render, mode=mode)
            for b, mode in cells for ti, (group, task) in enumerate(TASKS) for e in range(episodes)]
    store.add_episodes(run, recs)
    store.finish_run(run, "ok")


def write_profiles(store: ResultsStore, cells, gflops_scale: float = 1.0) -> None:
    """Profiles of ``(budget, mode)`` cells with a phase breakdown shaped like the profiler's; every GFLOPs
    figure times ``gflops_scale`` (a tiny policy's are a few thousandths)."""
    run = store.start_run("profile", policy=POLICY, device="cpu")
    for (V, A, D), mode in cells:
        ran = A if mode == "no-kv-synthesis" else V  # backbone layers that run
        backbone = 2.0 * ran
        synth = 0.0 if mode == "no-kv-synthesis" or V == A else 0.1 * (A - V)
        total = 100.0 + backbone + synth + 3.0 * D
        breakdown = {conv: {"vision": 100.0 * gflops_scale, "backbone_layers": backbone * gflops_scale,
                            "vlm_exit": (0.5 if V < FULL[0] else 0.0) * gflops_scale,
                            "kv_synthesis": synth * gflops_scale, "total": total * gflops_scale}
                     for conv in ("profiler", "full")}
        store.add_profile(
            run,
            ProfileRecord(
                POLICY,
                "none",
                Budget(V, A, D),
                "cpu",
                "float32",
                gflops_profiler=total * gflops_scale,
                gflops_full=total * 1.1 * gflops_scale,
                breakdown=breakdown,
                latency_median_ms=total / 10,
                mode=mode,
            ),
        )
    store.finish_run(run, "ok")


def make_store(path: Path, cells, profiles=(), episodes: int = 6, wins=outcome, gflops_scale: float = 1.0) -> Path:
    with ResultsStore.open(path) as store:
        write_episodes(store, cells, episodes, wins=wins)
        if profiles:
            write_profiles(store, profiles, gflops_scale)
    return path


def write_async_episodes(store: ResultsStore, budgets, episodes: int = 6, seed: int = 1000,
                         render: str = "fast@64") -> None:
    """Mode ``exits`` episodes of ``budgets`` under ``async`` at a fixed 397 ms per chunk (80 Hz, s=5):
    the full budget's chunks are 32 steps late and fail every third episode more than under sync."""
    key = {"execution": "async", "latency_model": "ms:397", "latency_scale": 1.0, "control_hz": 80.0,
           "executed_horizon": 5}
    run = store.start_run("eval", policy=POLICY, exits_id="none", device="cpu",
                          argv=["eebench", "eval", "--policy", POLICY, "--execution", "async", "--latency", "ms:397"])
    recs = []
    for b in budgets:
        d = 32 if tuple(b) == FULL else 16
        for ti, (group, task) in enumerate(TASKS):
            for e in range(episodes):
                ok = outcome(ti, b, "exits", seed + e) and not (tuple(b) == FULL and e % 3 == 0)
                recs.append(EpisodeRecord(POLICY, "none", "metaworld", group, task, Budget(*b), e, seed + e, ok, 10,
                                          1.0, 5.0, render=render, **key, chunk_delays=[0, d], stale_chunks=1))
    store.add_episodes(run, recs)
    store.finish_run(run, "ok")
