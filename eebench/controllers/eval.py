"""``eebench eval --controller SPEC``: a controller through the same rollout and episode pipeline
(:mod:`eebench.episodes`); ``--batch-size B`` steps B episodes of a task together, each choosing
its own budgets, their runs batched (:mod:`eebench.controllers.lockstep`).

    $ eebench eval --policy smolvla-tiny --tasks reach-v3 --controller adaptive-steps \\
          --episodes 1 --max-steps 20 --render fast

Each episode row names the controller (its canonical spec, every parameter included) and keeps
the budgets it ran (``budget_counts``), its chunks and the controller's own time per chunk; its
V, A, D are empty (NULL: it ran no one budget). A re-run skips episodes already stored for the
same controller spec. A fitted controller (``router``) runs only episodes whose seed it did not
read when it was fitted (its calibration fold); the others are left out and counted in
``calibration_fold_skipped``.
"""

from __future__ import annotations

from dataclasses import asdict

from eebench.errors import EEBenchError


def evaluate_controller(req, show_progress: bool = True, backend=None) -> dict:
    """An evaluation (:class:`~eebench.request.EvalRequest`) that names a controller, run or resumed
    (``backend``: as :func:`eebench.evaluate.evaluate` takes it)."""
    from eebench import mode as modes
    from eebench.backends import LocalBackend, PolicyRecipe, Unit, UnitJob
    from eebench.controllers import FitSource, parse_controller
    from eebench.controllers.runtime import ControlledHandle, ControlledRecipe
    from eebench.envs.registry import benchmark_spec
    from eebench.episodes import EpisodeLog, Identity, produce, step_limits
    from eebench.request import validate
    from eebench.store import ResultsStore

    validate(req)  # the request's own checks, before anything heavy is imported
    if req.execution != "sync":
        raise EEBenchError(f"--execution {req.execution} runs fixed budgets (--vad, --budget-map) only: a "
                           "controller's chunks are priced per chunk, which eebench does not do yet; run "
                           "--controller under --execution sync")
    if req.vads or req.budget_map:
        raise EEBenchError(
            "give --controller, or --vad / --budget-map, not both (static budgets: --controller static:V,A,D)"
        )
    controller = parse_controller(req.controller)  # a bad spec fails before a model is built
    if controller.fitted:  # and a missing calibration store too
        ResultsStore.open(req.results, create=False).close()
    mode = modes.check(req.mode)
    bench = benchmark_spec(req.benchmark)
    refs = bench.resolve_tasks(req.tasks)
    limits = step_limits(bench, refs, req.max_steps)
    look = bench.look(req.render, req.image_size)
    recipe = PolicyRecipe(req.policy, device=req.device, exits=req.exits, rename_map=tuple(req.rename_map.items()))
    ep = recipe(meta=req.workers > 1)  # with workers, this process only binds the controller to the depths
    who = Identity.of(req.policy, ep, bench.name, str(look), req.seed)
    one_limit = next(iter(set(limits.values()))) if len(set(limits.values())) == 1 else None
    controller = controller.bind(ep, FitSource(req.results, bench.name, req.policy, who.exits_id, who.render, mode,
                                               one_limit))
    if hasattr(controller, "check_tasks"):
        controller.check_tasks([r.name for r in refs])
    spec = controller.spec
    episodes = range(req.episodes)
    held_back = []
    if controller.fitted:  # never score a fitted controller on an episode it read
        held_back = [i for i in episodes if req.seed + i in controller.seeds_read]
        episodes = [i for i in episodes if req.seed + i not in controller.seeds_read]
        if not episodes:
            raise EEBenchError(f"{spec} was fitted on the episodes of seeds {sorted(controller.seeds_read)}: "
                               "give more --episodes (or another --seed) so some are new to it")
    units = [Unit(r.name, None, mode, tuple(episodes), controller=spec) for r in refs]
    # With workers each process rebuilds the policy and runs its copy of the bound controller.
    job = UnitJob(ControlledRecipe(recipe, controller, mode) if req.workers > 1 else recipe, bench.name, who.render,
                  req.seed, req.max_steps, batch_size=req.batch_size, videos_dir=req.videos_dir if req.videos else None,
                  video_episodes=req.videos)
    handle = ControlledHandle(ep, controller, mode=mode) if req.workers == 1 else None
    with ResultsStore.open(req.results) as store:
        done = produce(
            EpisodeLog(store, who, {r.name: r.group for r in refs}, limits), units, job,
            backend or LocalBackend(req.workers, handle=handle), device=req.device,
            extra={"tasks": [r.name for r in refs], "episodes": req.episodes, "max_steps": req.max_steps, "mode": mode,
                   "workers": req.workers, "controller": spec, "controller_params": controller.params()},
            what=spec, show_progress=show_progress)
    [row] = done.pop("success")
    return {"request": asdict(req), "controller": spec, "controller_params": controller.params(),
            "exits_id": who.exits_id, "render": who.render, "mode": mode, "policy_id": who.policy_id,
            "step_limits": limits, **done, "calibration_fold_skipped": len(held_back) * len(refs),
            "success": {spec: {"episodes": row["episodes"], "success_rate": row["success_rate"]}}}
