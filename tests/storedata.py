"""Test data written through the store's real write path (imported by conftest and tests)."""

from __future__ import annotations

import json
import random
from pathlib import Path

from eebench.budget import Budget
from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

FULL = (16, 16, 10)
BUDGETS = [FULL, (8, 16, 10), (4, 16, 10), (16, 8, 10), (16, 4, 10), (16, 16, 5), (16, 16, 2), (8, 8, 3)]


def metaworld_groups() -> dict[str, list[str]]:
    from eebench.envs.metaworld import GROUPS

    return GROUPS


def cost(b: tuple[int, int, int]) -> tuple[float, float]:
    """A made-up but monotone cost model: (latency ms, GFLOPs)."""
    V, A, D = b
    return (5.0 + 1.5 * V + 0.4 * A * D, 10.0 * V + 1.2 * A * D)


def populate(path: Path, n_tasks: int | None = None, episodes: int = 6, profile: bool = True, seed: int = 0) -> Path:
    """A Meta-World store with every budget in BUDGETS on the first ``n_tasks`` tasks (all 50 if None)."""
    rng = random.Random(seed)
    tasks = [(g, t) for g, ts in metaworld_groups().items() for t in ts]
    if n_tasks is not None:
        # a few tasks from every group, so grouping is exercised
        by_group: dict[str, list] = {}
        for g, t in tasks:
            by_group.setdefault(g, []).append((g, t))
        tasks = [x for i in range(n_tasks) for ts in by_group.values() if i < len(ts) for x in [ts[i]]][:n_tasks]
    store = ResultsStore.open(path)
    run = store.start_run("eval", policy="smolvla-metaworld", exits_id="none", device="cpu")
    recs = []
    for ti, (group, task) in enumerate(tasks):
        for b in BUDGETS:
            p = 0.15 + 0.7 * ((ti * 7 + sum(b)) % 11) / 10
            for e in range(episodes):
                recs.append(EpisodeRecord("smolvla-metaworld", "none", "metaworld", group, task, Budget(*b), e,
                                          1000 + e, rng.random() < min(p, 1.0), 100, 1.0, cost(b)[0] * 1.1))
    store.add_episodes(run, recs)
    store.finish_run(run, "ok")
    if profile:
        prun = store.start_run("profile", policy="smolvla-metaworld", device="cpu")
        for b in BUDGETS:
            lat, gf = cost(b)
            store.add_profile(prun, ProfileRecord("smolvla-metaworld", "none", Budget(*b), "cpu", "float32",
                                                  gflops_profiler=gf, gflops_full=gf * 1.3, latency_median_ms=lat,
                                                  latency_p10_ms=lat * 0.9, latency_p90_ms=lat * 1.2,
                                                  inputs={"cameras": 1, "resolution": 64}))
        store.finish_run(prun, "ok")
    store.close()
    return path


def write_eval_info(path: Path, per_task: list[tuple[str, int, list[bool]]]) -> Path:
    """An eval_info.json in exactly the structure lerobot_eval.eval_policy_all returns and dumps."""
    infos, groups, all_s = [], {}, []
    for group, tid, successes in per_task:
        rewards = [float(10 * s + i) for i, s in enumerate(successes)]
        infos.append({"task_group": group, "task_id": tid, "metrics": {
            "sum_rewards": rewards, "max_rewards": [1.0 if s else 0.2 for s in successes],
            "successes": successes, "video_paths": [], "predicted_video_paths": []}})
        g = groups.setdefault(group, [])
        g.extend(successes)
        all_s.extend(successes)
    doc = {
        "per_task": infos,
        "per_group": {
            g: {
                "avg_sum_reward": 1.0,
                "avg_max_reward": 0.5,
                "pc_success": 100 * sum(s) / len(s),
                "n_episodes": len(s),
                "video_paths": [],
                "predicted_video_paths": [],
            }
            for g, s in groups.items()
        },
        "overall": {
            "avg_sum_reward": 1.0,
            "avg_max_reward": 0.5,
            "pc_success": 100 * sum(all_s) / len(all_s),
            "n_episodes": len(all_s),
            "eval_s": 12.5,
            "eval_ep_s": 0.4,
            "video_paths": [],
            "predicted_video_paths": [],
        },
    }
    path.write_text(json.dumps(doc, indent=2))
    return path
