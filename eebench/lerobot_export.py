"""Write stored episodes as lerobot-eval's ``eval_info.json``, one file per budget.

The shape is lerobot 0.6's ``eval_policy_all``: ``{"per_task": [{"task_group", "task_id",
"metrics": {"sum_rewards", "max_rewards", "successes", "video_paths"}}], "per_group": {G:
{"avg_sum_reward", "avg_max_reward", "pc_success", "n_episodes", "video_paths",
"predicted_video_paths"}}, "overall": {..., "eval_s", "eval_ep_s"}}``, ``pc_success`` in percent.
Task ids are lerobot's, as each benchmark module numbers them (its ``export_task``, the inverse
of the ``import_task`` that ``results import`` uses). Each task's episodes are listed in
episode order, so lerobot's "episode i used seed + i" holds for episodes stored that way, and
``eebench results import`` of the file gives back the same successes. What eebench does not
record is written as lerobot writes a missing number, NaN: the per-episode maximum reward, the
reward sum of an imported episode that had none, and the wall times.

    >>> import pandas as pd
    >>> rows = pd.DataFrame({"group": ["easy"] * 3, "task": ["button-press-v3", "reach-v3", "reach-v3"],
    ...                      "episode": [0, 1, 0], "success": [True, False, True], "reward": [1.0, 2.0, 3.0]})
    >>> info = eval_info(rows, "metaworld")
    >>> [(t["task_group"], t["task_id"], t["metrics"]["successes"]) for t in info["per_task"]]
    [('easy', 0, [True]), ('easy', 23, [True, False])]
    >>> round(info["overall"]["pc_success"], 1), info["per_group"]["easy"]["n_episodes"]
    (66.7, 3)
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eebench.errors import EEBenchError

if TYPE_CHECKING:
    import pandas as pd

EVAL_INFO = "eval_info.json"
NAN = float("nan")


def _mean(values: list[float]) -> float:
    known = [v for v in values if v is not None and not math.isnan(v)]
    return sum(known) / len(known) if known else NAN


def _aggregate(sum_rewards: list, successes: list) -> dict[str, Any]:
    return {
        "avg_sum_reward": _mean(sum_rewards),
        "avg_max_reward": NAN,
        "pc_success": 100.0 * sum(successes) / len(successes) if successes else NAN,
        "n_episodes": len(successes),
        "video_paths": [],
        "predicted_video_paths": [],
    }


def eval_info(episodes: pd.DataFrame, benchmark: str) -> dict[str, Any]:
    """The eval_info document of one budget's episodes (columns group, task, episode, success, reward)."""
    from eebench.envs.registry import benchmark_spec

    spec = benchmark_spec(benchmark)
    per_task, groups, overall_r, overall_s = [], {}, [], []
    for (group, task), rows in episodes.sort_values(["group", "task", "episode"]).groupby(
        ["group", "task"], sort=False
    ):
        rewards = [NAN if r is None or (isinstance(r, float) and math.isnan(r)) else float(r) for r in rows["reward"]]
        successes = [bool(s) for s in rows["success"]]
        task_group, task_id = spec.export_task(str(group), str(task))
        per_task.append(
            {
                "task_group": task_group,
                "task_id": task_id,
                "metrics": {
                    "sum_rewards": rewards,
                    "max_rewards": [NAN] * len(successes),
                    "successes": successes,
                    "video_paths": [],
                },
            }
        )
        acc = groups.setdefault(str(group), ([], []))
        acc[0].extend(rewards)
        acc[1].extend(successes)
        overall_r.extend(rewards)
        overall_s.extend(successes)
    per_task.sort(key=lambda t: (t["task_group"], t["task_id"]))
    overall = _aggregate(overall_r, overall_s) | {"eval_s": NAN, "eval_ep_s": NAN}
    return {"per_task": per_task, "per_group": {g: _aggregate(*acc) for g, acc in groups.items()}, "overall": overall}


def export_scope(scope, out_dir: str | Path) -> list[Path]:
    """``<out_dir>/<V>-<A>-<D>/eval_info.json`` for every fixed budget of a scope (controller rows are left out)."""
    from eebench.store import STATIC_CONTROLLER

    df = scope.episodes
    if "controller" in df:
        df = df[df["controller"] == STATIC_CONTROLLER]
    if df.empty:
        raise EEBenchError(
            f"no fixed-budget episodes of {scope.benchmark} to export (lerobot-eval runs one budget per file): "
            f"evaluate one first (`eebench eval -b {scope.benchmark} --vad V,A,D`)"
        )
    out, written = Path(out_dir), []
    for (v, a, d), rows in df.groupby(["V", "A", "D"]):
        path = out / f"{v}-{a}-{d}" / EVAL_INFO
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(eval_info(rows, scope.benchmark), indent=2))
        tmp.replace(path)
        written.append(path)
    return written
