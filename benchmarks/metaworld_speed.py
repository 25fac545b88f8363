"""Measure Meta-World speeds on this machine: render cost per look, expert demos/min, policy rollout.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python benchmarks/metaworld_speed.py

Prints the measurements and writes them to ``results/benchmarks/metaworld_speed.json``.
"""

import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from eebench.envs.metaworld import Look, cached_env, resolve_tasks
from eebench.envs.rollout import run_task
from eebench.policies.load import load_policy
from eebench.testbed.demos import collect_task


def main() -> None:
    torch.set_num_threads(1)
    out = {"load_average": os.getloadavg()[0], "cpu_count": os.cpu_count(), "render_ms_per_step": {}}
    print(f"load average {out['load_average']:.1f} on {os.cpu_count()} cores")
    for look in (Look("fast", 64), Look("fast", 224), Look("faithful")):
        env = cached_env("push-v3", look)
        env.reset(seed=1000)
        t = time.perf_counter()
        for _ in range(100):
            env.step(np.zeros(4, np.float32))
        out["render_ms_per_step"][str(look)] = (time.perf_counter() - t) * 10
        print(f"{look}: {out['render_ms_per_step'][str(look)]:.1f} ms per step (with render)")
    tasks = resolve_tasks("reach,door-open,drawer-close,push")
    t, n, steps = time.perf_counter(), 0, 0
    for ref in tasks:
        r = collect_task(ref, 5, Look("fast", 64))
        n += len(r["demos"])
        steps += sum(len(d.actions) for d in r["demos"])
    dt = time.perf_counter() - t
    print(
        f"expert demos fast@64, 1 process: {n / dt * 60:.1f} episodes/min, {dt / steps * 1000:.1f} ms per step, "
        f"{steps / n:.0f} steps/episode"
    )
    tiny = load_policy("smolvla-tiny")
    res = run_task(tiny, "push", 3, look=Look("fast", 64), max_steps=100)
    lat = np.median([r.latency_ms for r in res])
    per_step = sum(r.wall_s for r in res) / sum(r.steps for r in res) * 1000
    print(
        f"smolvla-tiny rollout fast@64: {lat:.0f} ms per chunk (median), {per_step:.1f} ms per env step incl. policy, "
        f"{len(res) / sum(r.wall_s for r in res) * 60:.1f} episodes/min at 100 steps"
    )
    out.update(expert_episodes_per_min=n / dt * 60, expert_ms_per_step=dt / steps * 1000, tiny_policy_ms_per_chunk=lat,
               tiny_rollout_ms_per_step=per_step)
    path = Path("results/benchmarks/metaworld_speed.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
