"""Evaluation throughput (episodes per minute) in one run: eebench at batch 1 against batched
rollouts, one process against local workers and a local Ray instance with two actors, and
lerobot-eval's own ``eval_policy`` at the same batch sizes as the reference, and eebench rendering
every observation beside eebench rendering only those the policy reads: what that saves, on the
same episodes, rows checked equal.

    $ MUJOCO_GL=egl python benchmarks/eval_throughput.py                      # the testbed policy (or its size)
    $ MUJOCO_GL=egl python benchmarks/eval_throughput.py --policy smolvla-tiny --episodes 4 --max-steps 20

Every configuration runs the same episodes (seeds 1000..1000+E-1 of one task at the full budget,
same look, same step limit) in this one invocation, so the ratios compare like with like on
whatever machine runs it. In-process configurations load the policy and build their envs before
the clock starts (a short warm-up at the same batch size); worker and Ray configurations include
starting their processes / actors and loading the policy there (``startup`` says how long Ray's
own start took). Writes results/benchmarks/eval_throughput.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _rate(episodes: int, wall: float) -> float:
    return 60.0 * episodes / wall if wall > 0 else float("nan")


PARTS = ("simulator", "rendering", "preprocessing", "policy", "postprocessing", "store", "other")


class StepClock:
    """Where an episode step's time goes, measured by timing the callables a rollout goes through
    (nothing in eebench is changed): lerobot's Meta-World ``step`` minus the observation it
    formats (``simulator``), that formatting: the MuJoCo render, lerobot's flip and copy
    (``rendering``), ``preprocess_observation`` and the policy's preprocessor (``preprocessing``),
    the policy's chunk inference (``policy``), the postprocessor (``postprocessing``), and writing
    the episodes to a results store (``store``); ``other`` is the rest of the wall time."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self.rendering_in_steps = 0.0  # the part of ``rendering`` inside step() (reset renders too)
        self._stepping = False
        self._undo: list = []

    def _timed(self, part: str, fn):
        clock = self

        def timed(*args, **kwargs):
            stepping = part == "simulator" and not clock._stepping
            clock._stepping = clock._stepping or stepping
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                clock.seconds[part] += dt
                if part == "rendering" and clock._stepping:
                    clock.rendering_in_steps += dt
                if stepping:
                    clock._stepping = False

        return timed

    def patch(self, owner, name: str, part: str) -> None:
        original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        self._undo.append((owner, name, original))
        setattr(owner, name, self._timed(part, original))

    def install(self, ep) -> StepClock:
        import lerobot.envs

        from eebench.envs.metaworld import _env_class

        env_cls = _env_class()
        base = env_cls.__mro__[1]  # lerobot's MetaworldEnv: its step formats (renders) the observation
        self.patch(base, "step", "simulator")
        self.patch(env_cls, "_format_raw_obs", "rendering")
        self.patch(lerobot.envs, "preprocess_observation", "preprocessing")
        self.patch(ep.loaded, "preprocessor", "preprocessing")
        self.patch(ep.policy, "predict_action_chunk", "policy")
        self.patch(ep.loaded, "postprocessor", "postprocessing")
        return self

    def remove(self) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo.clear()

    def per_step_ms(self, wall: float, steps: int) -> dict:
        s = dict(self.seconds)
        s["simulator"] -= self.rendering_in_steps  # step() includes the formatting (render) of its observation
        s["other"] = max(0.0, wall - sum(v for k, v in s.items() if k != "other"))
        return {k: 1e3 * v / max(1, steps) for k, v in s.items()}


EVERY_FRAME = "eebench, every frame rendered"


@contextmanager
def _every_frame_rendered(on: bool):
    """Meta-World renders every observation, read or not (what it did before rendering only the
    frames the policy reads; lerobot's env always does): ``render_next`` pinned to True."""
    from eebench.envs.metaworld import _env_class

    env_cls = _env_class()
    if not on:
        yield
        return
    # a data descriptor outranks the instance's attribute, which the setter still keeps for after
    env_cls.render_next = property(lambda self: True,
                                   lambda self, value: self.__dict__.__setitem__("render_next", value))
    try:
        yield
    finally:
        del env_cls.render_next


def _store_episodes(results, task: str, policy: str, look) -> float:
    """Seconds to write ``results`` to a fresh results store through its real write path."""
    import tempfile

    from eebench.store import EpisodeRecord, ResultsStore

    with tempfile.TemporaryDirectory() as tmp:
        store = ResultsStore.open(Path(tmp) / "s.sqlite")
        t0 = time.perf_counter()
        run = store.start_run("eval", policy=policy, device="cpu")
        store.add_episodes(run, [EpisodeRecord(policy, "untrained", "metaworld", r.group, task, r.budget, r.episode,
                                               r.seed, r.success, r.steps, r.reward, r.latency_ms,
                                               render=str(look))
                                 for r in results])
        store.finish_run(run, "ok")
        seconds = time.perf_counter() - t0
        store.close()
    return seconds


def main() -> None:
    from _testbed import default_policy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy", default=None, help="default: the testbed checkpoint, else smolvla-testbed (its size)"
    )
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=None, help="default: Meta-World's 500")
    parser.add_argument("--batch-sizes", default="1,4,8")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--render", default="fast")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--skip", default="", help="comma-separated configurations to leave out: workers,ray,lerobot")
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TQDM_DISABLE", "1")  # lerobot's per-rollout progress bars

    import gymnasium as gym
    import torch
    from lerobot.scripts.lerobot_eval import eval_policy

    from eebench.backends import LocalBackend, PolicyRecipe, RayBackend, UnitJob
    from eebench.envs.metaworld import Look, env_processors, make_env, resolve_tasks
    from eebench.envs.rollout import run_task
    from eebench.sweep.units import plan_units

    torch.set_num_threads(args.threads)
    policy = args.policy or default_policy(fallback="smolvla-testbed")
    batches = [int(b) for b in args.batch_sizes.split(",")]
    skip = set(filter(None, args.skip.split(",")))
    look = Look.parse(args.render, args.image_size)
    [ref] = resolve_tasks(args.task)
    recipe = PolicyRecipe(policy)
    ep = recipe()
    full = ep.full_budget
    E = args.episodes
    rows = []

    def record(name: str, batch: int, wall: float, **extra) -> None:
        rows.append({"config": name, "batch_size": batch, "episodes": E, "wall_s": wall,
                     "episodes_per_min": _rate(E, wall), **extra})
        print(f"{name:<34} batch {batch:>2}: {wall:8.1f} s  {_rate(E, wall):7.2f} episodes/min", flush=True)

    kw = dict(look=look, max_steps=args.max_steps, budgets=[full])
    rows_of = {}
    for every_frame in (True, False):  # before (every observation rendered) and after (only those the policy reads)
        name = EVERY_FRAME if every_frame else "eebench, one process"
        for b in batches:  # with the per-step breakdown
            with _every_frame_rendered(every_frame):
                run_task(ep, ref, b, batch_size=b, **{**kw, "max_steps": 2})  # warm-up: envs of every slot exist
                clock = StepClock().install(ep)
                try:
                    t0 = time.perf_counter()
                    out = run_task(ep, ref, E, batch_size=b, **kw)
                    clock.seconds["store"] += _store_episodes(out, ref.name, policy, look)
                    wall = time.perf_counter() - t0
                finally:
                    clock.remove()
            steps = sum(r.steps for r in out)
            batch_steps = -(-steps // b)  # vector steps: one policy call serves b episodes
            rows_of[name, b] = [(r.seed, r.success, r.steps, r.reward) for r in out]
            record(name, b, wall, steps=steps, per_step_ms=clock.per_step_ms(wall, steps),
                   per_batch_step_ms=clock.per_step_ms(wall, batch_steps))
    # the same episodes either way: rendering only what the policy reads changes no row
    assert all(rows_of[EVERY_FRAME, b] == rows_of["eebench, one process", b] for b in batches)

    job = lambda b: UnitJob(recipe, "metaworld", str(look), 1000, args.max_steps, b, args.threads)  # noqa: E731
    b_par = max(1, max(batches) // args.workers)  # each worker gets a share of one batch
    if "workers" not in skip:
        units = plan_units([ref.name], [full], ["exits"], E, block=max(1, -(-E // args.workers)))
        t0 = time.perf_counter()
        LocalBackend(workers=args.workers).run(job(b_par), units, lambda u, r: None)
        record(f"eebench, {args.workers} local workers", b_par, time.perf_counter() - t0)
    if "ray" not in skip:
        units = plan_units([ref.name], [full], ["exits"], E, block=max(1, -(-E // 2)))
        backend = RayBackend(workers=2, num_cpus=max(2, args.workers))
        t0 = time.perf_counter()
        try:
            backend.run(job(b_par), units, lambda u, r: None)
            record("eebench, local Ray, 2 actors", b_par, time.perf_counter() - t0, startup_s=backend.startup_s)
        finally:
            import ray

            ray.shutdown()

    if "lerobot" not in skip:  # lerobot-eval's eval_policy on the same envs, stock policy (no budget installed)
        env_pre, env_post = env_processors(ref.name, ep.policy.config)
        for b in batches:
            envs = [make_env(ref.name, look) for _ in range(b)]
            for env in envs:
                if args.max_steps:
                    env._max_episode_steps = args.max_steps  # lerobot's rollout reads its limit here
            vec = gym.vector.SyncVectorEnv([lambda env=env: env for env in envs])
            with torch.no_grad():
                eval_policy(vec, ep.policy, env_pre, env_post, ep.preprocessor, ep.postprocessor,
                            n_episodes=b, start_seed=1000)  # warm-up
                t0 = time.perf_counter()
                eval_policy(vec, ep.policy, env_pre, env_post, ep.preprocessor, ep.postprocessor,
                            n_episodes=E, start_seed=1000)
            record("lerobot eval_policy", b, time.perf_counter() - t0)
            for env in envs:
                env.close()

    base = next(r["episodes_per_min"] for r in rows if r["config"] == "eebench, one process" and r["batch_size"] == 1)
    for r in rows:
        r["vs_eebench_batch1"] = r["episodes_per_min"] / base
    from _provenance import command_line, portable, provenance, with_provenance

    prov = provenance("benchmarks/eval_throughput.py", sys.argv[1:])
    meta = {"provenance": prov,
            "policy": portable(policy), "task": ref.name, "episodes": E, "max_steps": args.max_steps or 500,
            "look": str(look), "budget": full.as_list(), "threads": args.threads, "cpus": os.cpu_count(),
            "machine": platform.machine(), "command": command_line("benchmarks/eval_throughput.py", sys.argv[1:])}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval_throughput.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# Evaluation throughput", "",
        f"`{meta['command']}`: policy `{meta['policy']}`, {ref.name}, {E} episodes per configuration, at most "
        f"{meta['max_steps']} steps, look {look}, full budget {full}, {args.threads} torch thread(s) per process, "
        f"{meta['cpus']} CPUs.", "",
        "| configuration | batch | wall s | episodes/min | vs eebench batch 1 |", "|---|---:|---:|---:|---:|",
        *[f"| {r['config']} | {r['batch_size']} | {r['wall_s']:.1f} | {r['episodes_per_min']:.2f} | "
          f"{r['vs_eebench_batch1']:.2f}x |" for r in rows], "",
        "Worker and Ray rows include starting their processes and loading the policy there"
        + (f" (Ray's own start: {next(r['startup_s'] for r in rows if 'startup_s' in r):.1f} s)."
           if any("startup_s" in r for r in rows) else "."), "",
    ]
    lines += [
        "Rendering only the observations the policy reads (each n_action_steps-th; the rest of a chunk's "
        "actions come from its queue) against rendering every one, same episodes (rows identical, checked):", "",
        "| batch | every frame, episodes/min | only read frames, episodes/min | after / before |",
        "|---:|---:|---:|---:|",
        *[f"| {b} | {before['episodes_per_min']:.2f} | {after['episodes_per_min']:.2f} | "
          f"{after['episodes_per_min'] / before['episodes_per_min']:.2f}x |"
          for b in batches
          for before in [next(r for r in rows if r["config"] == EVERY_FRAME and r["batch_size"] == b)]
          for after in [next(r for r in rows if r["config"] == "eebench, one process" and r["batch_size"] == b)]], "",
    ]
    split = [r for r in rows if "per_step_ms" in r]
    if split:
        lines += [
            "Where an episode step's time goes (eebench in one process, both ways; ms per episode step, share of "
            "the wall time; simulator excludes rendering; store: writing the episodes to a results store):", "",
            "| configuration | batch | " + " | ".join(PARTS) + " |", "|---|---:|" + "---:|" * len(PARTS),
            *[f"| {r['config']} | {r['batch_size']} | " + " | ".join(
                f"{r['per_step_ms'][k]:.2f} ({100 * r['per_step_ms'][k] * r['steps'] / 1e3 / r['wall_s']:.0f}%)"
                for k in PARTS) + " |" for r in split], "",
        ]
    (out / "eval_throughput.md").write_text("\n".join(with_provenance(lines, prov)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
