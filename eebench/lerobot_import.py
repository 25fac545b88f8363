"""Import a stock ``lerobot-eval`` ``eval_info.json`` into the store, beside eebench's own episodes.

``lerobot-eval`` writes ``{"per_task": [{"task_group", "task_id", "metrics": {"successes": [bool],
"sum_rewards": [float], "max_rewards": [float], ...}}], "per_group": {...}, "overall": {...}}``:
no task names, no seeds, no steps, no latency. Names are recovered the way lerobot assigned the ids:

* **Meta-World** (``lerobot/envs/metaworld.py``): ``task_group`` is a difficulty group of
  ``DIFFICULTY_TO_TASKS`` in lerobot's ``metaworld_config.json`` and ``task_id`` the index in
  that group's list; a ``task_group`` that is not a group is a single task (id 0), whose
  difficulty is looked up in the same table.
* **LIBERO** (``lerobot/envs/libero.py``): ``task_group`` is the suite and ``task_id`` the
  suite's task index; names come from the ``libero`` package when it is installed, otherwise
  ``"<suite>:<task_id>"``.

Episode *i* of a task was seeded ``seed + i`` (lerobot restarts at ``--seed`` for every task;
its default is 1000). The budget is whatever the policy ran at, given by the caller (stock
lerobot always runs the full policy, e.g. ``16,16,10`` for SmolVLA).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eebench.budget import Budget
from eebench.envs.registry import BENCHMARKS
from eebench.errors import EEBenchError, unknown
from eebench.store import NO_EXITS, EpisodeRecord, ResultsStore, policy_identity

LEROBOT_DEFAULT_SEED = 1000


def metaworld_groups() -> dict[str, list[str]]:
    """lerobot's Meta-World ``DIFFICULTY_TO_TASKS`` (the registry's, read from lerobot's JSON without importing lerobot)."""
    from eebench.envs.metaworld import GROUPS

    return GROUPS


def libero_task_name(suite: str, task_id: int) -> str:
    """The LIBERO task name lerobot used for ``(suite, task_id)``, or ``"<suite>:<id>"`` without libero."""
    try:
        from libero.libero import benchmark  # optional; only present where LIBERO is installed
    except ImportError:
        return f"{suite}:{task_id}"
    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise unknown("LIBERO suite", suite, suites)
    return suites[suite]().get_task(task_id).name


def resolve_task(benchmark: str, task_group: str, task_id: int) -> tuple[str, str]:
    """``(group, task)`` for a lerobot ``(task_group, task_id)`` pair.

    >>> resolve_task("metaworld", "easy", 0)
    ('easy', 'button-press-v3')
    >>> resolve_task("metaworld", "stick-push-v3", 0)
    ('very_hard', 'stick-push-v3')
    """
    if benchmark == "metaworld":
        groups = metaworld_groups()
        if task_group in groups:
            tasks = groups[task_group]
            if not 0 <= task_id < len(tasks):
                raise EEBenchError(f"Meta-World group {task_group!r} has task ids 0..{len(tasks) - 1}, not {task_id}")
            return task_group, tasks[task_id]
        for group, tasks in groups.items():
            if task_group in tasks:
                return group, task_group
        all_tasks = [t for ts in groups.values() for t in ts]
        raise unknown("Meta-World task group", task_group, [*groups, *all_tasks])
    if benchmark == "libero":
        return task_group, libero_task_name(task_group, task_id)
    raise unknown("benchmark", benchmark, BENCHMARKS)


def guess_benchmark(info: dict[str, Any]) -> str:
    """``metaworld`` or ``libero`` from the task groups of an eval_info document."""
    groups = {str(t.get("task_group")) for t in info.get("per_task", [])}
    if groups and all(g.startswith("libero") for g in groups):
        return "libero"
    mw = metaworld_groups()
    names = set(mw) | {t for ts in mw.values() for t in ts}
    if groups and groups <= names:
        return "metaworld"
    raise EEBenchError(f"cannot tell the benchmark of task groups {sorted(groups)}; pass --benchmark metaworld|libero")


def read_eval_info(path: str | Path) -> dict[str, Any]:
    """Load and check the structure of a lerobot ``eval_info.json``."""
    path = Path(path)
    if not path.is_file():
        raise EEBenchError(f"no such file: {path} (lerobot-eval writes <output_dir>/eval_info.json)")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise EEBenchError(f"{path} is not JSON ({err}): give the eval_info.json lerobot-eval wrote") from None
    per_task = info.get("per_task") if isinstance(info, dict) else None
    if not isinstance(per_task, list) or not per_task:
        raise EEBenchError(f"{path} has no 'per_task' list: is it a lerobot-eval eval_info.json?")
    for entry in per_task:
        if not (isinstance(entry, dict) and "task_group" in entry and "task_id" in entry
                and isinstance(entry.get("metrics", {}).get("successes"), list)):
            raise EEBenchError(f"{path}: per_task entries need task_group, task_id and metrics.successes")
    return info


def episodes_from_eval_info(
    info: dict[str, Any],
    benchmark: str,
    policy: str,
    budget: Budget,
    exits_id: str = NO_EXITS,
    seed: int = LEROBOT_DEFAULT_SEED,
    render: str | None = None,
    policy_revision: str | None = None,
) -> list[EpisodeRecord]:
    """One :class:`EpisodeRecord` per episode of every task in the document.

    lerobot-eval runs the stock policy (mode ``exits`` at the full budget is the same computation)
    to the benchmark's own step limit; ``render`` None is the stock look (``faithful@<size>``).
    """
    records = []
    for entry in info["per_task"]:
        group, task = resolve_task(benchmark, str(entry["task_group"]), int(entry["task_id"]))
        metrics = entry["metrics"]
        rewards = metrics.get("sum_rewards") or []
        for i, success in enumerate(metrics["successes"]):
            records.append(
                EpisodeRecord(
                    policy=policy, exits_id=exits_id, benchmark=benchmark, group=group, task=task, budget=budget,
                    episode=i, seed=seed + i, success=bool(success),
                    reward=float(rewards[i]) if i < len(rewards) and rewards[i] is not None else None,
                    render=render, policy_id=policy_identity(policy, policy_revision),
                )
            )
    return records


@dataclass(frozen=True)
class ImportBatch:
    """A lerobot eval read and checked, ready to store (:func:`store_import`)."""

    records: list[EpisodeRecord]
    run: dict[str, Any]  # ResultsStore.start_run's keyword arguments


def prepare_import(
    path: str | Path,
    policy: str,
    budget: Budget,
    benchmark: str | None = None,
    exits_id: str = NO_EXITS,
    seed: int = LEROBOT_DEFAULT_SEED,
    render: str | None = None,
    policy_revision: str | None = None,
) -> ImportBatch:
    """Read and check ``path``'s episodes without touching a store (a malformed file writes nothing)."""
    info = read_eval_info(path)
    benchmark = benchmark or guess_benchmark(info)
    if benchmark not in BENCHMARKS:
        raise unknown("benchmark", benchmark, BENCHMARKS)
    records = episodes_from_eval_info(info, benchmark, policy, budget, exits_id, seed, render, policy_revision)
    run = dict(policy=policy, policy_revision=policy_revision, exits_id=exits_id,
               extra={"source": str(Path(path).resolve()), "benchmark": benchmark, "budget": budget.as_list(),
                      "seed": seed, "overall": {k: v for k, v in info.get("overall", {}).items() if not isinstance(v, list)}})
    return ImportBatch(records, run)


def store_import(store: ResultsStore, batch: ImportBatch) -> tuple[int, int, int]:
    """Store a prepared import as a run of kind ``import``; returns (run id, new episodes, episodes in file)."""
    run = store.start_run("import", **batch.run)
    with store.finishing(run):  # one transaction: an interrupted import kept nothing, so no `kept` line
        added = store.add_episodes(run, batch.records)
    return run, added, len(batch.records)


def import_eval_info(store: ResultsStore, path: str | Path, *args: Any, **kwargs: Any) -> tuple[int, int, int]:
    """Store a lerobot eval as a run of kind ``import`` (:func:`prepare_import`'s arguments after
    ``store``); returns (run id, new episodes, episodes in file)."""
    return store_import(store, prepare_import(path, *args, **kwargs))
