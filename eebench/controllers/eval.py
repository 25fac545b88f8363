"""``eebench eval --controller SPEC``: a controller through the same rollout, episode by episode.

    $ eebench eval --policy smolvla-tiny --tasks reach-v3 --controller adaptive-steps \\
          --episodes 1 --max-steps 20 --render fast

Each episode row names the controller (its canonical spec, every parameter included) and keeps
the budgets it ran (``budget_counts``), its chunks and the controller's own time per chunk; its
V, A, D are 0. A re-run skips episodes already stored for the same controller spec. A fitted
controller (``router``) runs only episodes whose seed it did not read when it was fitted (its
calibration fold); the others are left out and counted in ``calibration_fold_skipped``.
"""

from __future__ import annotations

from dataclasses import asdict

from eebench.budget import Budget
from eebench.errors import EEBenchError


def evaluate_controller(req, show_progress: bool = True) -> dict:
    from eebench.controllers import FitSource, parse_controller
    from eebench.controllers.runtime import TOKEN_BUDGET, ControlledHandle, ControllerToken, budget_context
    from eebench.envs.progress import EpisodeBar
    from eebench.envs.rollout import run_tasks
    from eebench import mode as modes
    from eebench.evaluate import _benchmark, step_limits
    from eebench.store import EpisodeRecord, ResultsStore

    if req.vads or req.budget_map:
        raise EEBenchError("give --controller, or --vad / --budget-map, not both (static budgets: --controller static:V,A,D)")
    if req.workers != 1:
        raise EEBenchError("--controller runs in one process: drop --workers (or give --workers 1)")
    if req.batch_size != 1:  # a controller chooses per episode and chunk: one episode at a time
        raise EEBenchError("--controller steps one episode at a time: drop --batch-size (or give --batch-size 1)")
    controller = parse_controller(req.controller)  # a bad spec fails before a model is built
    if controller.fitted:  # and a missing calibration store too
        ResultsStore.open(req.results, create=False).close()
    mode = modes.check(req.mode)
    bench = _benchmark(req.benchmark)
    refs = bench.resolve_tasks(req.tasks)
    limits = step_limits(bench, refs, req.max_steps)
    look = bench.look(req.render, req.image_size)
    render = str(look)

    from eebench.policies.exited import ExitedPolicy

    from eebench.envs.observations import apply_rename_map

    ep = ExitedPolicy.load(req.policy, exits=req.exits, device=req.device)
    apply_rename_map(ep.loaded.preprocessor, req.rename_map)
    exits_id = ep.exits_id()
    key = {"mode": mode, "policy_id": ep.policy_id()}
    one_limit = next(iter(set(limits.values()))) if len(set(limits.values())) == 1 else None
    controller = controller.bind(ep, FitSource(req.results, bench.name, req.policy, exits_id, render, mode, one_limit))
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

    store = ResultsStore.open(req.results)
    token_budget = Budget(*TOKEN_BUDGET)
    skip, todo = set(held_back and [(r.name, TOKEN_BUDGET, i) for r in refs for i in held_back]), {}
    for ref in refs:
        done = store.finished_episodes(req.policy, exits_id, bench.name, ref.name, token_budget, render=render,
                                       group=ref.group, step_limit=limits[ref.name], controller=spec, **key)
        todo[ref.name] = 0
        for i in episodes:
            if (i, req.seed + i) in done:
                skip.add((ref.name, TOKEN_BUDGET, i))
            else:
                todo[ref.name] += 1
    summary = {"request": asdict(req), "controller": spec, "controller_params": controller.params(),
               "exits_id": exits_id, "render": render, "mode": mode, "policy_id": key["policy_id"],
               "step_limits": limits, "written": 0, "skipped": len(skip) - len(held_back) * len(refs),
               "calibration_fold_skipped": len(held_back) * len(refs), "store": str(store.path)}
    if sum(todo.values()):
        run = store.start_run(
            "eval", policy=req.policy, policy_revision=ep.loaded.revision, exits_id=exits_id,
            exits_hash=exits_id.removeprefix("exits:") if exits_id.startswith("exits:") else None, device=req.device,
            extra={"benchmark": bench.name, "tasks": [r.name for r in refs], "episodes": req.episodes, "seed": req.seed,
                   "max_steps": req.max_steps, "step_limits": limits, "mode": mode, "policy_id": key["policy_id"],
                   "render": render, "controller": spec,
                   "controller_params": controller.params()},
        )
        handle = ControlledHandle(ep, controller, kv_synthesis=modes.kv_synthesis(mode), truncate=modes.truncate(mode))
        active = [r.name for r in refs if todo[r.name]]
        with EpisodeBar(active, todo, disable=not show_progress) as bar:
            def on_episode(result) -> None:
                stats = handle.episode_stats
                record = EpisodeRecord(
                    policy=req.policy, exits_id=exits_id, benchmark=bench.name, group=result.group, task=result.task,
                    budget=token_budget, episode=result.episode, seed=result.seed, success=result.success,
                    steps=result.steps, reward=result.reward, latency_ms=result.latency_ms, render=result.render,
                    step_limit=limits[result.task], **key, controller=spec, budget_counts=stats.budget_counts(), chunk_budgets=stats.chunk_budgets(), chunks=stats.chunks,
                    controller_overhead_ms=stats.overhead_ms_per_chunk, budget_work=stats.budget_work(),
                )
                summary["written"] += store.add_episode(run, record)
                bar(result)

            with store.finishing(run, kept=lambda: f"{summary['written']} new episodes of {spec} (run {run}) kept in "
                                                   f"{store.path}",
                                 resume="run the same command again: it skips the episodes already in"):
                run_tasks(handle, [r for r in refs if todo[r.name]], req.episodes, progress=on_episode,
                          benchmark=bench.name, look=look, start_seed=req.seed, max_steps=req.max_steps,
                          budgets={r.name: [ControllerToken(r.name)] for r in refs}, budget_context=budget_context,
                          skip=frozenset(skip), videos_dir=req.videos_dir if req.videos else None,
                          video_episodes=req.videos)
    rows = store.episodes(benchmark=bench.name, exits_id=exits_id, render=render, controller=spec, **key)
    rows = rows[rows["task"].isin([r.name for r in refs]) & rows["episode"].isin(list(episodes))
                & (rows["step_limit"] == rows["task"].map(limits))]
    summary["success"] = {spec: {"episodes": len(rows), "success_rate": float(rows["success"].mean()) if len(rows) else None}}
    return summary
