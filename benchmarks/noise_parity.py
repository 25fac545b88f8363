"""eebench's per-episode noise against lerobot-eval's global noise stream, in distribution.

    $ MUJOCO_GL=egl python benchmarks/noise_parity.py                     # the testbed policy
    $ MUJOCO_GL=egl python benchmarks/noise_parity.py --policy smolvla-tiny --tasks reach --episodes 4 --max-steps 30

eebench draws episode i's flow-matching noise from a generator seeded by that episode's seed
(``EpisodeNoise``), so its rows do not depend on batch size, workers, shards or resume.
lerobot-eval calls ``set_seed`` once and draws every episode's noise from that one stream in
episode order, so its episode i depends on episodes 0..i-1. Same env seeds (1000 + i), same
checkpoint and budget (full), same look and step limit: per episode the two differ, but they are
draws of the same distribution. For each task this runs E episodes both ways and compares success
(rates with 95% Wilson intervals, Fisher's exact test) and summed reward (means, Mann-Whitney U),
and the pooled result over all tasks. Writes results/benchmarks/noise_parity.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / d
    return (c - h, c + h)


def _compare(ours: list[dict], theirs: list[dict]) -> dict:
    from scipy.stats import fisher_exact, mannwhitneyu

    ks, kt, n = sum(r["success"] for r in ours), sum(r["success"] for r in theirs), len(ours)
    rs, rt = [r["reward"] for r in ours], [r["reward"] for r in theirs]
    fisher_p = float(fisher_exact([[ks, n - ks], [kt, n - kt]])[1])
    mw_p = float(mannwhitneyu(rs, rt).pvalue) if len(set(rs + rt)) > 1 else 1.0
    return {"episodes": n, "eebench_success": ks, "lerobot_success": kt,
            "eebench_ci": _wilson(ks, n), "lerobot_ci": _wilson(kt, n), "fisher_p": fisher_p,
            "eebench_reward_mean": sum(rs) / n, "lerobot_reward_mean": sum(rt) / n, "mannwhitney_p": mw_p}


def main() -> None:
    from _testbed import default_policy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=None, help="default: the testbed checkpoint, else smolvla-tiny")
    parser.add_argument("--tasks", default="push,sweep-into,door-open")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--render", default="fast")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    import gymnasium as gym
    import torch
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.random_utils import set_seed

    from eebench.envs.metaworld import Look, env_processors, make_env, resolve_tasks
    from eebench.envs.rollout import run_task
    from eebench.policies.load import load_policy

    torch.set_num_threads(1)
    policy = args.policy or default_policy()
    loaded = load_policy(policy)  # stock lerobot policy at its full depth on both sides
    look = Look.parse(args.render, args.image_size)
    per_task, all_ours, all_theirs = {}, [], []
    for ref in resolve_tasks(args.tasks):
        ours = [{"seed": r.seed, "success": r.success, "reward": r.reward, "steps": r.steps}
                for r in run_task(loaded, ref, args.episodes, look=look, max_steps=args.max_steps)]
        env = make_env(ref.name, look)
        if args.max_steps:
            env._max_episode_steps = args.max_steps  # lerobot's rollout reads its step limit here
        vec = gym.vector.SyncVectorEnv([lambda env=env: env])
        env_pre, env_post = env_processors(ref.name, loaded.policy.config)
        set_seed(1000)  # lerobot-eval --seed=1000 --eval.n_episodes=E --eval.batch_size=1
        with torch.no_grad():
            info = eval_policy(vec, loaded.policy, env_pre, env_post, loaded.preprocessor, loaded.postprocessor,
                               n_episodes=args.episodes, start_seed=1000)
        theirs = [{"seed": e["seed"], "success": bool(e["success"]), "reward": float(e["sum_reward"])}
                  for e in info["per_episode"]]
        per_task[ref.name] = _compare(ours, theirs) | {"eebench": ours, "lerobot": theirs}
        all_ours += ours
        all_theirs += theirs
        print(ref.name, {k: v for k, v in per_task[ref.name].items() if k not in ("eebench", "lerobot")}, flush=True)
    pooled = _compare(all_ours, all_theirs)
    command = " ".join(["python", "benchmarks/noise_parity.py", *sys.argv[1:]])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "noise_parity.json").write_text(json.dumps({"policy": policy, "command": command, "look": str(look),
                                                       "tasks": per_task, "pooled": pooled}, indent=2))

    differ = [t for t, c in [*per_task.items(), ("all", pooled)] if min(c["fisher_p"], c["mannwhitney_p"]) < 0.05]
    verdict = (f"At the 5% level the two differ on: {', '.join(differ)}." if differ else
               "At the 5% level, no test finds a difference between the two noise schemes' success or reward.")

    def line(name, c):
        return (
            f"| {name} | {c['episodes']} | {c['eebench_success']} [{c['eebench_ci'][0]:.2f}, "
            f"{c['eebench_ci'][1]:.2f}] | "
            f"{c['lerobot_success']} [{c['lerobot_ci'][0]:.2f}, {c['lerobot_ci'][1]:.2f}] | {c['fisher_p']:.2f} | "
            f"{c['eebench_reward_mean']:.1f} | {c['lerobot_reward_mean']:.1f} | {c['mannwhitney_p']:.2f} |"
        )

    lines = [
        "# Per-episode noise (eebench) vs one global stream (lerobot-eval), in distribution", "",
        f"`{command}`: policy `{policy}`, full depth, look {look}, env seeds 1000..{999 + args.episodes}.", "",
        "| task | episodes | eebench successes [95% CI of rate] | lerobot-eval successes | Fisher p | "
        "eebench mean reward | lerobot-eval mean reward | Mann-Whitney p |",
        "|---|---:|---|---|---:|---:|---:|---:|",
        *[line(t, c) for t, c in per_task.items()], line("**all**", pooled), "", verdict, "",
    ]
    (out / "noise_parity.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
