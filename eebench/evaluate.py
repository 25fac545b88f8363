"""Per-task success at compute budgets (``eebench eval``), stored episode by episode, resumable.

    >>> from eebench.evaluate import EvalRequest, evaluate
    >>> summary = evaluate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3", vads=["8,8,10", "4,6,3"],
    ...                                episodes=2, max_steps=30, render="fast"))   # doctest: +SKIP
    >>> summary["written"]                                                          # doctest: +SKIP
    4

(Not a doctest: it rolls out in the Meta-World simulator; tests/test_eval.py runs it.)

One loaded policy serves every budget of a run (or one per worker process). Each episode goes
through the episode pipeline (:mod:`eebench.episodes`): written to the results store as it ends; a re-run of the same
command skips what the store
already holds under the same key: the policy's weights (``ExitedPolicy.policy_id``, not the name typed),
exits, task, budget, run mode, episode, seed, look and step limit, so an interrupted evaluation
resumes where it stopped and a run under other conditions writes new episodes. The protocol is lerobot-eval's (seeds
``seed + i``, stop at first success, lerobot's step limits): see :mod:`eebench.envs.rollout`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.mode import DEFAULT_MODE


@dataclass
class EvalRequest:
    policy: str
    benchmark: str = "metaworld"
    tasks: str = "easy"
    vads: list[str] = field(default_factory=list)
    budget_map: str | None = None
    controller: str | None = None
    exits: str | None = None
    episodes: int = 10
    seed: int = 1000
    max_steps: int | None = None
    render: str = "faithful"
    image_size: int | None = None
    workers: int = 1
    batch_size: int = 1
    videos: int = 0
    videos_dir: str = "results/videos"
    device: str = "cpu"
    results: str | None = None
    mode: str = DEFAULT_MODE  # exits | truncate | no-kv-synthesis (eebench.mode)
    rename_map: dict[str, str] = field(default_factory=dict)  # observation key -> policy key (lerobot-eval's)


def _benchmark(name: str):
    """The benchmark's rollout spec (task registry, envs, processors)."""
    from eebench.envs.registry import benchmark_spec

    return benchmark_spec(name)


def validate(req: EvalRequest) -> None:
    """Everything checkable before a model or env is built: counts, seed, device, output paths, the
    run mode, the controller's spec, and the policy's cameras against the benchmark's observations."""
    from eebench import mode as modes
    from eebench.checks import check_device, check_results_path, check_seed
    from eebench.envs.observations import check_inputs

    if req.episodes < 1:
        raise EEBenchError(f"--episodes {req.episodes}: give at least 1")
    if req.workers < 1:
        raise EEBenchError(f"--workers {req.workers}: give at least 1")
    if req.batch_size < 1:
        raise EEBenchError(f"--batch-size {req.batch_size}: give at least 1")
    if req.max_steps is not None and req.max_steps < 1:
        raise EEBenchError(f"--max-steps {req.max_steps}: give at least 1")
    modes.check(req.mode)
    check_seed(req.seed)
    check_seed(req.seed + req.episodes - 1, "--seed + --episodes - 1")
    check_device(req.device)
    check_results_path(req.results)
    check_inputs(req.policy, _benchmark(req.benchmark).name, req.rename_map)


def plan_budgets(ep, refs, vads, budget_map, mode: str = DEFAULT_MODE) -> dict[str, list[Budget]]:
    """Budgets per task: ``--vad`` budgets for every task, or each task's own from a budget map of ``mode``."""
    if budget_map is not None:
        if vads:
            raise EEBenchError("give --vad or --budget-map, not both")
        from eebench.select import load_budget_map

        bmap = load_budget_map(budget_map)
        if bmap.mode != mode:
            raise EEBenchError(
                f"budget map {budget_map} was chosen in mode {bmap.mode}: run it with --mode {bmap.mode}"
            )
        return {ref.name: [ep.budget(bmap.budget_for(ref.name))] for ref in refs}
    budgets = [ep.budget(v) for v in vads] if vads else [ep.full_budget]
    budgets = list(dict.fromkeys(budgets))
    return {ref.name: budgets for ref in refs}


def evaluate(req: EvalRequest, show_progress: bool = True) -> dict:
    """Run (or resume) an evaluation; returns counts and per-budget success of this request."""
    validate(req)  # before anything heavy is imported
    if req.controller is not None:
        from eebench.controllers.eval import evaluate_controller

        return evaluate_controller(req, show_progress)
    from eebench import mode as modes
    from eebench.backends import LocalBackend, PolicyRecipe, Unit, UnitJob
    from eebench.episodes import EpisodeLog, Identity, produce, step_limits
    from eebench.store import ResultsStore

    mode = modes.check(req.mode)
    bench = _benchmark(req.benchmark)
    refs = bench.resolve_tasks(req.tasks)
    limits = step_limits(bench, refs, req.max_steps)
    look = bench.look(req.render, req.image_size)
    recipe = PolicyRecipe(req.policy, device=req.device, exits=req.exits, rename_map=tuple(req.rename_map.items()))
    # In one process the loaded policy runs the episodes; with workers each rebuilds its own and
    # this process only needs depths and exits, which the meta device gives for free.
    ep = recipe(meta=req.workers > 1)
    budgets = plan_budgets(ep, refs, req.vads, req.budget_map, mode)
    who = Identity.of(req.policy, ep, bench.name, str(look), req.seed)
    units = [Unit(ref.name, b, mode, tuple(range(req.episodes))) for ref in refs for b in budgets[ref.name]]
    job = UnitJob(recipe, bench.name, who.render, req.seed, req.max_steps, req.batch_size,
                  videos_dir=req.videos_dir if req.videos else None, video_episodes=req.videos)
    with ResultsStore.open(req.results) as store:
        done = produce(
            EpisodeLog(store, who, {r.name: r.group for r in refs}, limits), units, job,
            LocalBackend(req.workers, handle=ep if req.workers == 1 else None), device=req.device,
            extra={"tasks": [r.name for r in refs], "episodes": req.episodes, "max_steps": req.max_steps, "mode": mode,
                   "workers": req.workers, "batch_size": req.batch_size,
                   "budgets": {t: [b.as_list() for b in bs] for t, bs in budgets.items()}},
            show_progress=show_progress)
    success = {str(row["budget"]): {"episodes": row["episodes"], "success_rate": row["success_rate"]}
               for row in done.pop("success")}
    return {"request": asdict(req), "exits_id": who.exits_id, "render": who.render, "mode": mode,
            "policy_id": who.policy_id, "step_limits": limits, **done, "success": success}
