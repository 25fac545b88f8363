"""Time LIBERO reset and step on this machine (one process per look: the look is per process).

Usage: MUJOCO_GL=egl python benchmarks/libero_speed.py [--size 256] [--fast] [--steps 20] [--task libero_spatial:0]
Prints one JSON line (first reset, which builds the model twice; later resets; mean step with 2
cameras) and appends it to ``results/benchmarks/libero_speed.jsonl``.
"""

import argparse
import json
import os
import time

import numpy as np

from eebench.envs import libero as L

ap = argparse.ArgumentParser()
ap.add_argument("--size", type=int, default=256)
ap.add_argument("--fast", action="store_true")
ap.add_argument("--steps", type=int, default=20)
ap.add_argument("--task", default="libero_spatial:0")
a = ap.parse_args()
env = L.make_env(a.task, image_size=a.size, fast_render=a.fast)
t = time.perf_counter()
L.reset(env, seed=0)
first = time.perf_counter() - t
resets = []
for s in (1, 2):
    t = time.perf_counter()
    L.reset(env, seed=s)
    resets.append(time.perf_counter() - t)
t = time.perf_counter()
for _ in range(a.steps):
    env.step(np.zeros(L.ACTION_DIM, dtype=np.float32))
step = (time.perf_counter() - t) / a.steps
line = json.dumps(
    {
        "task": a.task,
        "size": a.size,
        "look": "fast" if a.fast else "lerobot",
        "first_reset_s": round(first, 2),
        "reset_s": round(float(np.mean(resets)), 2),
        "step_s": round(step, 3),
        "load1": os.getloadavg()[0],
    }
)
print(line)
os.makedirs("results/benchmarks", exist_ok=True)
with open("results/benchmarks/libero_speed.jsonl", "a") as f:
    f.write(line + "\n")
