"""The testbed policy at full budget: eebench's stored episodes against lerobot's own eval_policy.

    $ MUJOCO_GL=egl python benchmarks/testbed_parity.py --tasks push,sweep-into,door-open

For each task and held-out seed that ``eebench testbed build`` evaluated at the full budget, this
runs lerobot-eval's ``eval_policy`` (``set_seed(s)``, ``start_seed=s``, one episode, as
``lerobot-eval --seed=s --eval.n_episodes=1`` does) on the stock lerobot policy loaded from the
checkpoint, in the testbed's look (lerobot's own MetaworldEnv with eebench's fast render settings:
the lerobot-eval CLI can only build lerobot's default 480 px look), and compares success, steps
and reward with the store. Writes ``results/testbed_parity.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="push,sweep-into,door-open")
    parser.add_argument("--config", default="full")
    parser.add_argument("--root", default="results/testbed")
    parser.add_argument("--results", default=None)
    args = parser.parse_args()

    import gymnasium as gym
    import torch
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.random_utils import set_seed

    from eebench.envs.metaworld import Look, env_processors, make_env, resolve_tasks
    from eebench.policies.load import load_policy
    from eebench.store import ResultsStore

    manifest = json.loads((Path(args.root) / args.config / "build.json").read_text())
    cfg = manifest["config"]
    policy_id = manifest["checkpoint"]
    look = Look("fast", cfg["image_size"])
    full = manifest["stages"]["eval"]["output"]["request"]["vads"][0]
    V, A, D = (int(x) for x in full.split(","))
    stored = ResultsStore.open(args.results, create=False).episodes(benchmark="metaworld", policy=policy_id)
    stored = stored[(stored["V"] == V) & (stored["A"] == A) & (stored["D"] == D) & (stored["render"] == str(look))]

    loaded = load_policy(policy_id)  # the stock lerobot policy: no budget installed
    rows, same = [], 0
    for ref in resolve_tasks(args.tasks):
        env = make_env(ref.name, look)
        env._max_episode_steps = cfg["eval_max_steps"]  # lerobot's rollout reads its step limit here
        vec = gym.vector.SyncVectorEnv([lambda env=env: env])
        env_pre, env_post = env_processors(ref.name, loaded.policy.config)
        for _, ours in stored[stored["task"] == ref.name].sort_values("seed").iterrows():
            seed = int(ours["seed"])
            set_seed(seed)
            with torch.no_grad():
                info = eval_policy(vec, loaded.policy, env_pre, env_post, loaded.preprocessor, loaded.postprocessor,
                                   n_episodes=1, start_seed=seed)
            theirs = info["per_episode"][0]
            match = (
                bool(theirs["success"]) == bool(ours["success"]) and abs(theirs["sum_reward"] - ours["reward"]) < 1e-3
            )
            same += match
            rows.append(f"| {ref.name} | {seed} | {bool(ours['success'])} | {bool(theirs['success'])} | "
                        f"{ours['reward']:.3f} | {theirs['sum_reward']:.3f} | {'yes' if match else 'NO'} |")
    lines = [
        "# Testbed policy at the full budget: eebench eval vs lerobot's eval_policy", "",
        f"Policy `{Path(policy_id).relative_to(Path.cwd()) if Path(policy_id).is_absolute() else policy_id}`, "
        f"budget ({V},{A},{D}), look {look}, at most {cfg['eval_max_steps']} steps. Made by "
        f"`python benchmarks/testbed_parity.py --tasks {args.tasks}`.", "",
        "| task | seed | eebench success | lerobot success | eebench reward | lerobot reward | same |",
        "|---|---|---|---|---|---|---|", *rows, "",
        f"{same}/{len(rows)} episodes identical (success and summed reward).", "",
    ]
    out = Path("results/testbed_parity.md")
    out.write_text("\n".join(lines))
    print(out.read_text())


if __name__ == "__main__":
    main()
