"""Import a vla-eval results file (``<benchmark>_aggregate.json``, or what ``vla_eval.api.run`` returns) into the store.

vla-eval writes per benchmark ``{"benchmark", "harness_version", "config": {"benchmark":
"<module>:<Class>", "max_steps", "params": {...}}, "tasks": [{"task", "episodes": [{"episode_id",
"metrics": {"success"}, "steps", "suite", "task_id", "episode_idx", ...}]}], "server_info"}``.
Episodes land as eebench serves them (:mod:`eebench.serve.vlaeval`): task and group from the
episode's own task fields through the benchmark's layout, episode = ``episode_id``, seed
``--seed + episode_id``, the look ``vla-eval@<size>`` and the step limit the harness ran
(``config.max_steps``, else vla-eval's per-suite default). So importing the results of a run
against ``eebench serve`` adds nothing the server had not stored already, and importing a run of
another model server files its episodes beside eebench's under the harness's scope. Episodes the
harness marked as errors (``failure_reason``: a crashed env, a lost server) are not policy
outcomes and are left out (counted).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from eebench.budget import Budget
from eebench.checks import MAX_SEED
from eebench.errors import EEBenchError
from eebench.jsonio import load_json_bounded

# vla-eval benchmark class -> eebench's benchmark (its layout in eebench.serve.vlaeval.LAYOUTS)
BENCHMARK_CLASSES = {"vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark": "libero"}


FIX = "give the <benchmark>_aggregate.json vla-eval wrote, unedited"


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def read_results(path: str | Path, seed: int = 1000) -> list[dict[str, Any]]:
    """The benchmark results in a vla-eval results file (one object, or a list of them), every
    field eebench reads checked (:func:`check_result`; ``seed``: episode 0's, so every episode's seed
    ``seed + episode_id`` is one a run can have)."""
    path = Path(path)
    if not path.is_file():
        raise EEBenchError(f"no such file: {path} (vla-eval writes <output_dir>/<benchmark>_aggregate.json)")
    doc = load_json_bounded(path, str(path), FIX)
    docs = doc if isinstance(doc, list) else [doc]
    for i, d in enumerate(docs):
        where = f"{path}: " + (f"result [{i}]: " if isinstance(doc, list) else "")
        if not (isinstance(d, dict) and isinstance(d.get("tasks"), list) and isinstance(d.get("config"), dict)):
            raise EEBenchError(f"{where}no 'tasks' list and 'config' object, so it is not a vla-eval results file: "
                               "give the <benchmark>_aggregate.json vla-eval wrote")
        check_result(d, where, seed)
    return docs


def check_result(result: dict, where: str, seed: int = 1000) -> None:
    """Refuse, in one line naming the entry and the field, whatever of a result eebench would
    store wrongly: types, ranges, steps beyond the step limit, an episode given twice."""
    benchmark_of(result)
    max_steps = result["config"].get("max_steps")
    if max_steps is not None and not (_whole(max_steps) and max_steps >= 1):
        raise EEBenchError(f"{where}config.max_steps is {max_steps!r}, not a step limit (a whole number >= 1): {FIX}")
    seen: dict[tuple[str, int], str] = {}
    for i, entry in enumerate(result["tasks"]):
        if not isinstance(entry, dict):
            raise EEBenchError(f"{where}tasks[{i}] is {entry!r}, not an object with 'episodes': {FIX}")
        episodes = entry.get("episodes")
        if episodes is None:
            continue
        if not isinstance(episodes, list):
            raise EEBenchError(f"{where}tasks[{i}].episodes is {episodes!r}, not a list of episodes: {FIX}")
        for j, ep in enumerate(episodes):
            check_episode(ep, f"{where}tasks[{i}].episodes[{j}]", result, seen, seed)


def check_episode(ep: Any, entry: str, result: dict, seen: dict[tuple[str, int], str], seed: int) -> None:
    """One episode's fields (``seen``: the (task, episode id)s of the entries before it)."""
    if not isinstance(ep, dict):
        raise EEBenchError(f"{entry} is {ep!r}, not an episode object: {FIX}")
    episode_id = ep.get("episode_id")
    if not (_whole(episode_id) and 0 <= episode_id <= MAX_SEED - seed):
        got = "missing" if "episode_id" not in ep else f"{episode_id!r}"
        raise EEBenchError(f"{entry}.episode_id is {got}, not an episode number (a whole number 0..{MAX_SEED - seed}, "
                           f"so that its seed --seed + episode_id is at most {MAX_SEED}): {FIX}")
    if ep.get("failure_reason"):  # left out, so nothing else of it is read
        return
    metrics = ep.get("metrics")
    if not isinstance(metrics, dict):
        raise EEBenchError(f"{entry}.metrics is {'missing' if metrics is None else repr(metrics)}, "
                           f"not an object with 'success': {FIX}")
    if not isinstance(metrics.get("success"), bool):
        got = "missing" if "success" not in metrics else repr(metrics["success"])
        raise EEBenchError(f"{entry}.metrics.success is {got}, not true or false: {FIX}")
    try:
        task, group = task_of(result, ep)
    except EEBenchError as err:
        raise EEBenchError(f"{entry}: {err}") from None
    limit = step_limit_of(result, group)
    steps = ep.get("steps")
    if steps is not None and not (_whole(steps) and 0 <= steps <= limit):
        raise EEBenchError(f"{entry}.steps is {steps!r}, not a step count within the step limit "
                           f"(a whole number 0..{limit}): {FIX}")
    key = (task, episode_id)
    if key in seen:
        raise EEBenchError(f"{entry}.episode_id {episode_id} of task {task} is given twice ({seen[key]} too): "
                           "each episode is stored once; remove one of them")
    seen[key] = entry


def layout_of(result: dict):
    from eebench.serve.vlaeval import layout_for

    return layout_for(benchmark_of(result))


# the task fields vla-eval's episodes carry (a LIBERO task: its suite and index in it)
TASK_FIELDS = ("suite", "task_id")


@functools.cache
def _task(benchmark: str, fields: tuple) -> tuple[str, str]:
    from eebench.serve.vlaeval import layout_for

    return layout_for(benchmark).task(dict(zip(TASK_FIELDS, fields)))


def task_of(result: dict, ep: dict) -> tuple[str, str]:
    """``(task, group)`` of an episode, through the benchmark's layout (resolved once per task: a
    file holds thousands of episodes of a few tasks)."""
    fields = tuple(ep.get(k) for k in TASK_FIELDS)
    if not all(isinstance(f, (str, int, type(None))) for f in fields):
        return layout_of(result).task(ep)  # refused there, in the layout's words
    return _task(benchmark_of(result), fields)


@functools.cache
def _default_step_limit(benchmark: str, group: str) -> int:
    from eebench.serve.vlaeval import layout_for

    return int(layout_for(benchmark).step_limit(group))


def step_limit_of(result: dict, group: str) -> int:
    """The step limit the harness ran: ``config.max_steps``, else vla-eval's default for the group."""
    return int(result["config"].get("max_steps") or _default_step_limit(benchmark_of(result), group))


def benchmark_of(result: dict) -> str:
    cls = result["config"].get("benchmark", "")
    if not isinstance(cls, str) or cls not in BENCHMARK_CLASSES:
        raise EEBenchError(
            f"vla-eval benchmark {cls or result.get('benchmark')!r} has no eebench layout "
            f"(eebench reads {', '.join(BENCHMARK_CLASSES)})"
        )
    return BENCHMARK_CLASSES[cls]


def episodes_from_results(
    result: dict, policy: str, budget: Budget, exits_id: str, seed: int, policy_id: str
) -> tuple[list, int]:
    """(EpisodeRecords, errored episodes left out) of one benchmark result (checked by :func:`read_results`)."""
    from eebench.serve.vlaeval import HARNESS
    from eebench.store import EpisodeRecord

    benchmark = benchmark_of(result)
    layout = layout_of(result)
    records, errored = [], 0
    for entry in result["tasks"]:
        for ep in entry.get("episodes") or []:
            if ep.get("failure_reason"):
                errored += 1
                continue
            task, group = task_of(result, ep)
            episode = ep["episode_id"]
            records.append(
                EpisodeRecord(
                    policy=policy,
                    exits_id=exits_id,
                    benchmark=benchmark,
                    group=group,
                    task=task,
                    budget=budget,
                    episode=episode,
                    seed=seed + episode,
                    success=ep["metrics"]["success"],
                    steps=ep.get("steps"),
                    render=f"{HARNESS}@{layout.image_size}",
                    step_limit=step_limit_of(result, group),
                    policy_id=policy_id,
                )
            )
    return records, errored


def import_results(
    store,
    path: str | Path,
    policy: str,
    budget: Budget,
    exits_id: str = "none",
    seed: int = 1000,
    revision: str | None = None,
) -> tuple[int, int, int, int]:
    """Store a vla-eval results file as one run of kind ``import``; (run id, new, in file, errored left out)."""
    from eebench.policies.presets import PRESETS
    from eebench.store import policy_identity

    docs = read_results(path, seed)
    if revision is None and policy in PRESETS:  # a preset's identity is its fingerprint, as when it is served
        revision = PRESETS[policy].fingerprint()
    policy_id = policy_identity(policy, revision)
    records, errored = [], 0
    for doc in docs:
        recs, errs = episodes_from_results(doc, policy, budget, exits_id, seed, policy_id)
        records += recs
        errored += errs
    first = docs[0]
    run, added = store.import_run(  # one transaction: a failed import kept nothing
        records,
        policy=policy,
        policy_revision=revision,
        exits_id=exits_id,
        extra={
            "source": str(Path(path).resolve()),
            "format": "vla-eval",
            "harness": "vla-eval",
            "harness_version": first.get("harness_version"),
            "benchmark": benchmark_of(first),
            "budget": budget.as_list(),
            "seed": seed,
            "vla_eval_config": first.get("config"),
            "model_server": (first.get("server_info") or {}).get("model_server"),
            "errored_left_out": errored,
        },
    )
    return run, added, len(records), errored
