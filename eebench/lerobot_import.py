"""Import a stock ``lerobot-eval`` ``eval_info.json`` into the store, beside eebench's own episodes.

``lerobot-eval`` writes ``{"per_task": [{"task_group", "task_id", "metrics": {"successes": [bool],
"sum_rewards": [float], "max_rewards": [float], ...}}], "per_group": {...}, "overall": {...}}``:
no task names, no seeds, no steps, no latency. Each benchmark module recovers names the way
lerobot assigned the ids (its ``import_task``; :class:`~eebench.envs.registry.Benchmark`):

* **Meta-World** (:func:`eebench.envs.metaworld.import_task`): ``task_group`` is a difficulty
  group of ``DIFFICULTY_TO_TASKS`` and ``task_id`` the index in its list, or a single task.
* **LIBERO** (:func:`eebench.envs.libero.import_task`): ``task_group`` is the suite and
  ``task_id`` the suite's task index; names come from the ``libero`` package when it is
  installed, otherwise ``"<suite>:<task_id>"``.

Episode *i* of a task was seeded ``seed + i`` (lerobot restarts at ``--seed`` for every task;
its default is 1000). The budget is whatever the policy ran at, given by the caller (stock
lerobot always runs the full policy, e.g. ``16,16,10`` for SmolVLA).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eebench.budget import Budget
from eebench.checks import MAX_SEED
from eebench.envs.registry import BENCHMARKS, benchmark_spec
from eebench.errors import EEBenchError, unknown
from eebench.jsonio import load_json_bounded
from eebench.store import NO_EXITS, EpisodeRecord, ResultsStore, policy_identity

LEROBOT_DEFAULT_SEED = 1000


def resolve_task(benchmark: str, task_group: str, task_id: int) -> tuple[str, str]:
    """``(group, task)`` for a lerobot ``(task_group, task_id)`` pair, as the benchmark's module maps it.

    >>> resolve_task("metaworld", "easy", 0)
    ('easy', 'button-press-v3')
    >>> resolve_task("metaworld", "stick-push-v3", 0)
    ('very_hard', 'stick-push-v3')
    """
    return benchmark_spec(benchmark).import_task(task_group, task_id)


def guess_benchmark(info: dict[str, Any]) -> str:
    """The one benchmark that claims every task group of an eval_info document."""
    groups = {str(t.get("task_group")) for t in info.get("per_task", [])}
    claimed = [b for b in BENCHMARKS if groups and all(benchmark_spec(b).claims_group(g) for g in groups)]
    if len(claimed) != 1:
        raise EEBenchError(f"cannot tell the benchmark of task groups {sorted(groups)}; "
                           f"pass --benchmark {'|'.join(BENCHMARKS)}")
    return claimed[0]


FIX = "give the eval_info.json lerobot-eval wrote, unedited"


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def read_eval_info(path: str | Path) -> dict[str, Any]:
    """Load a lerobot ``eval_info.json`` and check every field eebench reads (:func:`check_entry`)."""
    path = Path(path)
    if not path.is_file():
        raise EEBenchError(f"no such file: {path} (lerobot-eval writes <output_dir>/eval_info.json)")
    info = load_json_bounded(path, str(path), "give the eval_info.json lerobot-eval wrote")
    per_task = info.get("per_task") if isinstance(info, dict) else None
    if not isinstance(per_task, list) or not per_task:
        raise EEBenchError(f"{path} has no 'per_task' list, so it is not a lerobot-eval eval_info.json: "
                           "give the eval_info.json lerobot-eval wrote")
    seen: dict[tuple[str, int], int] = {}
    for i, entry in enumerate(per_task):
        check_entry(entry, f"{path}: per_task[{i}]")
        key = (entry["task_group"], entry["task_id"])
        if key in seen:
            raise EEBenchError(f"{path}: per_task[{i}] is task {key[1]} of {key[0]!r} again (per_task[{seen[key]}] "
                               "too): each episode is stored once; remove one of them")
        seen[key] = i
    return info


def check_entry(entry: Any, where: str) -> None:
    """One ``per_task`` entry: its task named, a success per episode, a reward (or none) per success."""
    if not (isinstance(entry, dict) and "task_group" in entry and "task_id" in entry
            and isinstance(entry.get("metrics"), dict) and isinstance(entry["metrics"].get("successes"), list)):
        raise EEBenchError(f"{where}: per_task entries need task_group, task_id and metrics.successes: {FIX}")
    if not isinstance(entry["task_group"], str):
        raise EEBenchError(f"{where}.task_group is {entry['task_group']!r}, not a task group's name: {FIX}")
    if not (_whole(entry["task_id"]) and entry["task_id"] >= 0):
        raise EEBenchError(f"{where}.task_id is {entry['task_id']!r}, not a task index (a whole number >= 0): {FIX}")
    metrics = entry["metrics"]
    successes = metrics["successes"]
    for k, success in enumerate(successes):
        if not isinstance(success, bool):
            raise EEBenchError(f"{where}.metrics.successes[{k}] is {success!r}, not true or false: {FIX}")
    for name in ("sum_rewards", "max_rewards"):
        rewards = metrics.get(name)
        if rewards is None:
            continue
        if not isinstance(rewards, list) or len(rewards) != len(successes):
            got = f"{len(rewards)} values" if isinstance(rewards, list) else repr(rewards)
            raise EEBenchError(f"{where}.metrics.{name} is {got} for {len(successes)} successes: lerobot-eval "
                               f"writes one per episode; {FIX}")
        for k, reward in enumerate(rewards):
            if reward is not None and not (isinstance(reward, (int, float)) and not isinstance(reward, bool)
                                           and not math.isinf(reward)):  # NaN: not known (eebench's export)
                raise EEBenchError(f"{where}.metrics.{name}[{k}] is {reward!r}, not a finite number: {FIX}")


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
    records, seen = [], {}
    for n, entry in enumerate(info["per_task"]):
        try:
            group, task = resolve_task(benchmark, str(entry["task_group"]), int(entry["task_id"]))
        except EEBenchError as err:
            raise EEBenchError(f"per_task[{n}]: {err}") from None
        if task in seen:
            raise EEBenchError(f"per_task[{n}] is task {task} again (per_task[{seen[task]}] too): each episode is "
                               "stored once; remove one of them")
        seen[task] = n
        metrics = entry["metrics"]
        if seed + len(metrics["successes"]) - 1 > MAX_SEED:
            raise EEBenchError(f"per_task[{n}] has {len(metrics['successes'])} episodes: seeds from --seed {seed} "
                               f"would pass {MAX_SEED}; give a smaller --seed")
        rewards = [None if r is None or math.isnan(r) else float(r) for r in metrics.get("sum_rewards") or []]
        for i, success in enumerate(metrics["successes"]):
            records.append(
                EpisodeRecord(
                    policy=policy, exits_id=exits_id, benchmark=benchmark, group=group, task=task, budget=budget,
                    episode=i, seed=seed + i, success=bool(success),
                    reward=rewards[i] if i < len(rewards) else None,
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
    try:
        records = episodes_from_eval_info(info, benchmark, policy, budget, exits_id, seed, render, policy_revision)
    except EEBenchError as err:
        raise EEBenchError(f"{path}: {err}") from None
    run = dict(policy=policy, policy_revision=policy_revision, exits_id=exits_id,
               extra={"source": str(Path(path).resolve()), "benchmark": benchmark, "budget": budget.as_list(),
                      "seed": seed,
                      "overall": {k: v for k, v in info.get("overall", {}).items() if not isinstance(v, list)}})
    return ImportBatch(records, run)


def store_import(store: ResultsStore, batch: ImportBatch) -> tuple[int, int, int]:
    """Store a prepared import as a run of kind ``import``; returns (run id, new episodes, episodes in file)."""
    run, added = store.import_run(batch.records, **batch.run)  # one transaction: a failed import kept nothing
    return run, added, len(batch.records)


def import_eval_info(store: ResultsStore, path: str | Path, *args: Any, **kwargs: Any) -> tuple[int, int, int]:
    """Store a lerobot eval as a run of kind ``import`` (:func:`prepare_import`'s arguments after
    ``store``); returns (run id, new episodes, episodes in file)."""
    return store_import(store, prepare_import(path, *args, **kwargs))
