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

from dataclasses import asdict

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.mode import DEFAULT_MODE
from eebench.request import EvalRequest, validate  # noqa: F401 (the request is part of this API)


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


def plan_execution(req: EvalRequest, recipe, refs, bench):
    """The run's :class:`~eebench.execution.Execution`, checked on the meta device (depths, the
    executed horizon, every budget's latency; a ``profile`` latency read from the store) before
    any weights load."""
    from eebench.execution import Execution
    from eebench.request import resolve_execution
    from eebench.store import ResultsStore

    if req.execution == "sync":
        return Execution()
    meta = recipe(meta=True)
    planned = plan_budgets(meta, refs, req.vads, req.budget_map, req.mode)
    budgets = list(dict.fromkeys(b for bs in planned.values() for b in bs))
    if not (req.latency or "").startswith("profile"):
        return resolve_execution(req, meta, bench, budgets)
    with ResultsStore.open(req.results, create=False) as store:
        return resolve_execution(req, meta, bench, budgets, store)


def evaluate(req: EvalRequest, show_progress: bool = True, backend=None) -> dict:
    """Run (or resume) an evaluation; returns counts and per-budget success of this request.

    ``backend``: where the episodes run (a kept :class:`~eebench.backends.LocalBackend` of
    ``req.workers`` workers serves several calls); None: a pool of ``req.workers`` for this call."""
    if req.controller is not None:
        raise ValueError("evaluate() runs budgets: a request naming a controller goes to "
                         "eebench.controllers.eval.evaluate_controller")
    validate(req)  # before anything heavy is imported
    from eebench import mode as modes
    from eebench.backends import LocalBackend, PolicyRecipe, Unit, UnitJob
    from eebench.envs.registry import benchmark_spec
    from eebench.episodes import EpisodeLog, Identity, produce, step_limits
    from eebench.store import ResultsStore

    mode = modes.check(req.mode)
    bench = benchmark_spec(req.benchmark)
    refs = bench.resolve_tasks(req.tasks)
    limits = step_limits(bench, refs, req.max_steps)
    look = bench.look(req.render, req.image_size)
    recipe = PolicyRecipe(req.policy, device=req.device, exits=req.exits, rename_map=tuple(req.rename_map.items()))
    execution = plan_execution(req, recipe, refs, bench)  # before any weights load
    # In one process the loaded policy runs the episodes; with workers each rebuilds its own and
    # this process only needs depths and exits, which the meta device gives for free.
    ep = recipe(meta=req.workers > 1)
    budgets = plan_budgets(ep, refs, req.vads, req.budget_map, mode)
    who = Identity.of(req.policy, ep, bench.name, str(look), req.seed)
    units = [Unit(ref.name, b, mode, tuple(range(req.episodes))) for ref in refs for b in budgets[ref.name]]
    with ResultsStore.open(req.results) as store:
        job = UnitJob(recipe, bench.name, who.render, req.seed, req.max_steps, req.batch_size,
                      videos_dir=req.videos_dir if req.videos else None, video_episodes=req.videos,
                      execution=execution)
        done = produce(
            EpisodeLog(store, who, {r.name: r.group for r in refs}, limits, execution), units, job,
            backend or LocalBackend(req.workers, handle=ep if req.workers == 1 else None), device=req.device,
            extra={"tasks": [r.name for r in refs], "episodes": req.episodes, "max_steps": req.max_steps, "mode": mode,
                   "workers": req.workers, "batch_size": req.batch_size,
                   "budgets": {t: [b.as_list() for b in bs] for t, bs in budgets.items()}},
            show_progress=show_progress)
    success = {str(row["budget"]): {"episodes": row["episodes"], "success_rate": row["success_rate"]}
               for row in done.pop("success")}
    return {"request": asdict(req), "exits_id": who.exits_id, "render": who.render, "mode": mode,
            "execution": execution.as_dict(), "policy_id": who.policy_id, "step_limits": limits, **done,
            "success": success}
