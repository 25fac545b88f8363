"""Per-task success at compute budgets (``eebench eval``), stored episode by episode, resumable.

    >>> from eebench.evaluate import EvalRequest, evaluate
    >>> summary = evaluate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3", vads=["8,8,10", "4,6,3"],
    ...                                episodes=2, max_steps=30, render="fast"))   # doctest: +SKIP
    >>> summary["written"]                                                          # doctest: +SKIP
    4

One loaded policy serves every budget of a run (or one per worker process). Each episode is
written to the results store as it ends; a re-run of the same command skips what the store
already holds under the same key: the policy's weights (``ExitedPolicy.policy_id``, not the name typed),
exits, task, budget, run mode, episode, seed, look and step limit, so an interrupted evaluation
resumes where it stopped and a run under other conditions writes new episodes. The protocol is lerobot-eval's (seeds
``seed + i``, stop at first success, lerobot's step limits): see :mod:`eebench.envs.rollout`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from eebench.budget import Budget
from eebench.envs.rollout import PolicySpec
from eebench.errors import EEBenchError
from eebench.mode import DEFAULT_MODE

LOADER = "eebench.policies.exited:load_exited"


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


@dataclass(frozen=True)
class RenamedPolicySpec(PolicySpec):
    """A worker's policy recipe that also sets the preprocessor's rename map (``--rename-map``)."""

    rename_map: tuple[tuple[str, str], ...] = ()

    def __call__(self):
        from eebench.envs.observations import apply_rename_map

        handle = super().__call__()
        apply_rename_map(handle.preprocessor, dict(self.rename_map))
        return handle


def plan_budgets(ep, refs, vads, budget_map, mode: str = DEFAULT_MODE) -> dict[str, list[Budget]]:
    """Budgets per task: ``--vad`` budgets for every task, or each task's own from a budget map of ``mode``."""
    if budget_map is not None:
        if vads:
            raise EEBenchError("give --vad or --budget-map, not both")
        from eebench.select import load_budget_map

        bmap = load_budget_map(budget_map)
        if bmap.mode != mode:
            raise EEBenchError(f"budget map {budget_map} was chosen in mode {bmap.mode}: run it with --mode {bmap.mode}")
        return {ref.name: [ep.budget(bmap.budget_for(ref.name))] for ref in refs}
    budgets = [ep.budget(v) for v in vads] if vads else [ep.full_budget]
    budgets = list(dict.fromkeys(budgets))
    return {ref.name: budgets for ref in refs}


def step_limits(bench, refs, max_steps: int | None) -> dict[str, int]:
    """Each task's effective step limit: ``--max-steps``, else the benchmark's own (checked against it)."""
    if max_steps is not None and max_steps < 1:
        raise EEBenchError(f"--max-steps {max_steps}: give at least 1")
    out = {}
    for ref in refs:
        limit = bench.episode_limit(ref.group, ref.name)
        if max_steps is not None and max_steps > limit:
            raise EEBenchError(f"--max-steps {max_steps} exceeds {bench.title}'s episode limit {limit} for {ref.name}")
        out[ref.name] = max_steps or limit
    return out


def evaluate(req: EvalRequest, show_progress: bool = True) -> dict:
    """Run (or resume) an evaluation; returns counts and per-budget success of this request."""
    validate(req)  # before anything heavy is imported
    import functools

    from eebench import mode as modes
    from eebench.envs.observations import apply_rename_map
    from eebench.envs.progress import EpisodeBar
    from eebench.envs.rollout import mode_budget_context, run_tasks
    from eebench.policies.exited import ExitedPolicy
    from eebench.store import EpisodeRecord, ResultsStore

    mode = modes.check(req.mode)
    if req.controller is not None:
        from eebench.controllers.eval import evaluate_controller

        return evaluate_controller(req, show_progress)
    bench = _benchmark(req.benchmark)
    refs = bench.resolve_tasks(req.tasks)
    limits = step_limits(bench, refs, req.max_steps)
    look = bench.look(req.render, req.image_size)
    # In one process the loaded policy runs the episodes; with workers each rebuilds its own and
    # this process only needs depths and exits, which the meta device gives for free.
    ep = ExitedPolicy.load(req.policy, exits=req.exits, device=req.device, meta=req.workers > 1)
    apply_rename_map(ep.loaded.preprocessor, req.rename_map)
    budgets = plan_budgets(ep, refs, req.vads, req.budget_map, mode)
    exits_id = ep.exits_id()
    render = str(look)
    pid = ep.policy_id()
    key = {"mode": mode, "policy_id": pid}

    store = ResultsStore.open(req.results)
    skip, todo = set(), {}
    for ref in refs:
        todo[ref.name] = 0
        for b in budgets[ref.name]:
            done = store.finished_episodes(req.policy, exits_id, bench.name, ref.name, b, render=render, group=ref.group,
                                           step_limit=limits[ref.name], **key)
            for i in range(req.episodes):
                if (i, req.seed + i) in done:
                    skip.add((ref.name, tuple(b.as_list()), i))
                else:
                    todo[ref.name] += 1
    summary = {"request": asdict(req), "exits_id": exits_id, "render": render, "mode": mode, "policy_id": pid,
               "step_limits": limits, "written": 0, "skipped": len(skip), "store": str(store.path)}
    if not sum(todo.values()):
        return summary | {"success": _success(store, req, bench.name, exits_id, render, budgets, limits, key)}

    run = store.start_run(
        "eval", policy=req.policy, policy_revision=ep.loaded.revision, exits_id=exits_id,
        exits_hash=exits_id.removeprefix("exits:") if exits_id.startswith("exits:") else None, device=req.device,
        extra={"benchmark": bench.name, "tasks": [r.name for r in refs], "episodes": req.episodes, "seed": req.seed,
               "max_steps": req.max_steps, "step_limits": limits, "mode": mode, "policy_id": pid,
               "render": render, "workers": req.workers, "batch_size": req.batch_size,
               "budgets": {t: [b.as_list() for b in bs] for t, bs in budgets.items()}},
    )
    active = [r.name for r in refs if todo[r.name]]
    with EpisodeBar(active, todo, disable=not show_progress) as bar:
        def on_episode(result) -> None:
            record = EpisodeRecord(
                policy=req.policy, exits_id=exits_id, benchmark=bench.name, group=result.group, task=result.task,
                budget=Budget(*result.budget), episode=result.episode, seed=result.seed, success=result.success,
                steps=result.steps, reward=result.reward, latency_ms=result.latency_ms, render=result.render,
                step_limit=limits[result.task], **key,
            )
            summary["written"] += store.add_episode(run, record)
            if result.video:
                summary.setdefault("videos", []).append(str(result.video))
            bar(result)

        handle = ep if req.workers == 1 else RenamedPolicySpec(req.policy, device=req.device, exits=req.exits,
                                                               loader=LOADER, rename_map=tuple(req.rename_map.items()))
        with store.finishing(run, kept=lambda: f"{summary['written']} new episodes of run {run} kept in {store.path}",
                             resume="run the same command again: it skips the episodes already in"):
            run_tasks(
                handle, [r for r in refs if todo[r.name]], req.episodes, workers=req.workers, progress=on_episode,
                benchmark=bench.name, look=look, start_seed=req.seed, max_steps=req.max_steps, budgets=budgets,
                skip=frozenset(skip), batch_size=req.batch_size, videos_dir=req.videos_dir if req.videos else None,
                video_episodes=req.videos, budget_context=functools.partial(mode_budget_context, mode=mode),
            )
    return summary | {"success": _success(store, req, bench.name, exits_id, render, budgets, limits, key)}


def _success(store, req: EvalRequest, benchmark: str, exits_id: str, render: str, budgets, limits, key) -> dict:
    """Success rate per budget over this request's tasks and episodes (what the store now holds)."""
    df = store.episodes(benchmark=benchmark, exits_id=exits_id, render=render, **key)
    if df.empty:
        return {}
    df = df[df["task"].isin(list(budgets)) & (df["episode"] < req.episodes) & (df["seed"] == req.seed + df["episode"])
            & (df["step_limit"] == df["task"].map(limits))]
    asked = {(t, tuple(b.as_list())) for t, bs in budgets.items() for b in bs}  # only the budgets asked for
    df = df[[(t, (v, a, d)) in asked for t, v, a, d in zip(df["task"], df["V"], df["A"], df["D"])]]
    out = {}
    for (v, a, d), rows in df.groupby(["V", "A", "D"]):
        out[f"({v},{a},{d})"] = {"episodes": len(rows), "success_rate": float(rows["success"].mean())}
    return out
