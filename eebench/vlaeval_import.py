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

import json
from pathlib import Path
from typing import Any

from eebench.budget import Budget
from eebench.errors import EEBenchError

# vla-eval benchmark class -> eebench's benchmark (its layout in eebench.serve.vlaeval.LAYOUTS)
BENCHMARK_CLASSES = {"vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark": "libero"}


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """The benchmark results in a vla-eval results file (one object, or a list of them)."""
    path = Path(path)
    if not path.is_file():
        raise EEBenchError(f"no such file: {path} (vla-eval writes <output_dir>/<benchmark>_aggregate.json)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise EEBenchError(f"{path} is not JSON ({err}): give the <benchmark>_aggregate.json vla-eval wrote") from None
    docs = doc if isinstance(doc, list) else [doc]
    for d in docs:
        if not (isinstance(d, dict) and isinstance(d.get("tasks"), list) and isinstance(d.get("config"), dict)):
            raise EEBenchError(f"{path} has no 'tasks' and 'config', so it is not a vla-eval results file: "
                               "give the <benchmark>_aggregate.json vla-eval wrote")
    return docs


def benchmark_of(result: dict) -> str:
    cls = str(result["config"].get("benchmark", ""))
    if cls not in BENCHMARK_CLASSES:
        raise EEBenchError(
            f"vla-eval benchmark {cls or result.get('benchmark')!r} has no eebench layout "
            f"(eebench reads {', '.join(BENCHMARK_CLASSES)})"
        )
    return BENCHMARK_CLASSES[cls]


def episodes_from_results(
    result: dict, policy: str, budget: Budget, exits_id: str, seed: int, policy_id: str
) -> tuple[list, int]:
    """(EpisodeRecords, errored episodes left out) of one benchmark result."""
    from eebench.serve.vlaeval import HARNESS, layout_for
    from eebench.store import EpisodeRecord

    benchmark = benchmark_of(result)
    layout = layout_for(benchmark)
    max_steps = result["config"].get("max_steps")
    records, errored = [], 0
    for entry in result["tasks"]:
        for ep in entry.get("episodes") or []:
            if ep.get("failure_reason"):
                errored += 1
                continue
            task, group = layout.task(ep)
            metrics = ep.get("metrics") or {}
            episode = int(ep["episode_id"])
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
                    success=bool(metrics.get("success")),
                    steps=ep.get("steps"),
                    render=f"{HARNESS}@{layout.image_size}",
                    step_limit=int(max_steps or layout.step_limit(group)),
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

    docs = read_results(path)
    if revision is None and policy in PRESETS:  # a preset's identity is its fingerprint, as when it is served
        revision = PRESETS[policy].fingerprint()
    policy_id = policy_identity(policy, revision)
    records, errored = [], 0
    for doc in docs:
        recs, errs = episodes_from_results(doc, policy, budget, exits_id, seed, policy_id)
        records += recs
        errored += errs
    first = docs[0]
    run = store.start_run(
        "import",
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
    with store.finishing(run):
        added = store.add_episodes(run, records)
    return run, added, len(records), errored
