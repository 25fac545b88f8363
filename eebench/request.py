"""What an evaluation asks for (``eebench eval``), and every check of it that needs no model or env.

    >>> from eebench.request import EvalRequest, validate
    >>> validate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3", vads=["8,8,10"]))
    >>> validate(EvalRequest(policy="smolvla-tiny", episodes=0))
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: --episodes 0: give at least 1

Both producers read it: :func:`eebench.evaluate.evaluate` (budgets, a budget map) and
:func:`eebench.controllers.eval.evaluate_controller` (a controller, whose spec it checks itself).
It sits below them, so neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    run mode, and the policy's cameras against the benchmark's observations."""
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
    bench = _benchmark(req.benchmark)
    check_inputs(req.policy, bench.name, req.rename_map)
    for text in req.vads:  # the syntax here; the depths against the policy once it is loaded
        if min(Budget.parse(text).as_list()) < 1:
            raise EEBenchError(f"--vad {text}: V, A and D must each be at least 1")
    if req.budget_map is not None:
        check_budget_map(req.budget_map, req.vads, req.policy, bench, bench.resolve_tasks(req.tasks), req.mode)


def check_budget_map(path: str, vads, policy: str, bench, refs, mode: str):
    """A budget map that fits this run: no --vad beside it, chosen for this policy, benchmark and
    mode, a budget for every task; returns it."""
    from eebench.select import load_budget_map

    if vads:
        raise EEBenchError("give --vad or --budget-map, not both")
    bmap = load_budget_map(path)
    if bmap.mode != mode:
        raise EEBenchError(f"budget map {path} was chosen in mode {bmap.mode}: run it with --mode {bmap.mode}")
    if bmap.benchmark != bench.name:
        raise EEBenchError(f"budget map {path} was chosen on {bmap.benchmark}, not {bench.name}: "
                           f"run it with --benchmark {bmap.benchmark}, or write one for {bench.name} with "
                           f"`eebench best {bench.name} --out FILE`")
    if not _same_policy(bmap.policy, policy):
        raise EEBenchError(f"budget map {path} was chosen for policy {bmap.policy}, not {policy}: run it with "
                           f"--policy {bmap.policy}, or write one for {policy} with `eebench best {bench.name} "
                           f"--policy {policy} --out FILE`")
    for ref in refs:
        bmap.budget_for(ref.name)
    return bmap


def _same_policy(a: str, b: str) -> bool:
    """The same name, or two spellings of one checkpoint directory."""
    from pathlib import Path

    if a == b:
        return True
    pa, pb = Path(a).expanduser(), Path(b).expanduser()
    return pa.exists() and pb.exists() and pa.resolve() == pb.resolve()
