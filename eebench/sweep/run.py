"""Plan and run a sweep: the driver. It loads only the policy's depths to plan, hands the pending
units to a backend, and is the single writer of every finished episode to the results store.

    >>> import os, tempfile
    >>> from eebench.sweep.run import SweepRequest, plan_sweep, run_sweep
    >>> from eebench.sweep.spec import builtin
    >>> results = os.path.join(tempfile.mkdtemp(), "s.sqlite")
    >>> req = SweepRequest(builtin("smoke").replace(policy="smolvla-tiny"), results=results)
    >>> plan_sweep(req).summary()["to_run"]
    8
    >>> run_sweep(req)["written"]            # doctest: +SKIP
    8

(The run is not a doctest: it rolls out 8 episodes in the Meta-World simulator.)

A re-run of the same request skips what the store holds (same policy weights, exits, task,
budget, mode, execution condition, episode, seed, look and step limit), so an interrupted sweep
resumes where it stopped; shards of one sweep (``shard="K/N"``) write disjoint episodes, and
``eebench results merge`` joins their stores.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

from eebench.backends import PolicyRecipe, Unit
from eebench.errors import EEBenchError
from eebench.execution import Execution
from eebench.sweep.spec import SweepSpec, paper_exit_depths
from eebench.sweep.units import expected_steps, plan_units, seconds_per_step, shard, sweep_budgets


@dataclass
class SweepRequest:
    """A spec plus how to run it (nothing here changes a stored result)."""

    spec: SweepSpec
    """The experiment."""
    backend: Literal["local", "ray"] = "local"
    """Where units run: this machine's processes, or a Ray cluster."""
    workers: int = 1
    """Local worker processes, or Ray actors."""
    batch_size: int = 1
    """Episodes of one task and budget stepped together through one vector env."""
    block: int = 10
    """Episodes per unit (rounded up to a multiple of ``batch_size``)."""
    shard: str | None = None
    """``K/N``: run only the K-th of N interleaved shares of the units (job arrays)."""
    address: str | None = None
    """Ray cluster address (``auto``, ``HOST:PORT``); None: start a local instance."""
    gpus_per_worker: float = 0.0
    """GPUs per Ray actor (fractions share a GPU)."""
    cpus_per_worker: float = 1.0
    """CPUs per Ray actor (and its torch threads)."""
    device: str = "cpu"
    """Device the workers run the policy on."""
    results: str | None = None
    """Results store; default results/eebench.sqlite."""
    threads: int | None = None
    """Torch threads per worker; None: cores / workers locally, cpus_per_worker on Ray."""


@dataclass
class Plan:
    request: SweepRequest
    policy: PolicyRecipe
    identity: Any  # eebench.episodes.Identity
    refs: list
    budgets: list
    limits: dict[str, int]
    units: list[Unit]
    pending: list[Unit]
    stored: int
    vlm_exits: list[int] = field(default_factory=list)
    expert_exits: list[int] = field(default_factory=list)
    seconds_per_step: float | None = None
    estimate_s: float | None = None
    execution: Execution = Execution()

    def summary(self) -> dict:
        spec = self.request.spec
        rows = Counter()
        todo = Counter()
        for u in self.units:
            rows[(u.budget, u.mode)] += len(u.episodes)
        for u in self.pending:
            todo[(u.budget, u.mode)] += len(u.episodes)
        who = self.identity
        return {
            "spec": spec.name,
            "policy": spec.policy,
            "policy_id": who.policy_id,
            "exits_id": who.exits_id,
            "benchmark": spec.benchmark,
            "render": who.render,
            "step_limits": self.limits,
            "tasks": len(self.refs),
            "vlm_exits": self.vlm_exits,
            "expert_exits": self.expert_exits,
            "budgets": [b.as_list() for b in self.budgets],
            "modes": list(spec.modes),
            "execution": self.execution.as_dict(),
            "units": len(self.units),
            "episodes": sum(len(u.episodes) for u in self.units),
            "stored": self.stored,
            "to_run": sum(len(u.episodes) for u in self.pending),
            "pending_units": len(self.pending),
            "shard": self.request.shard,
            "seconds_per_step": self.seconds_per_step,
            "estimate_s": self.estimate_s,
            "by_budget": [
                {"budget": b.as_list(), "mode": m, "episodes": n, "to_run": todo[(b, m)]} for (b, m), n in rows.items()
            ],
            "unit_labels": [u.label for u in self.pending],
        }


def _exit_depths(spec: SweepSpec, ep) -> tuple[list[int], list[int]]:
    if spec.exit_depths == "attached":
        return list(ep.vlm_exits), list(ep.expert_exits)
    if spec.exit_depths == "paper":
        family = ep.adapter.family
        return paper_exit_depths(family, ep.backbone_depth), paper_exit_depths(family, ep.expert_depth)
    return list(spec.exit_depths), list(spec.exit_depths)


def plan_sweep(req: SweepRequest, store=None) -> Plan:
    """Resolve the spec against the policy's depths (meta device: no weights), cut it into units
    and find what the store already holds. Reads the store only."""
    from eebench.checks import check_device
    from eebench.envs.observations import check_inputs
    from eebench.envs.registry import benchmark_spec
    from eebench.episodes import EpisodeLog, Identity, step_limits
    from eebench.store import ResultsStore, resolve_path

    spec = req.spec
    if not spec.policy:
        raise EEBenchError(f"sweep {spec.name!r} names no policy (give --policy, or policy = \"...\" in the spec)")
    if req.batch_size < 1:
        raise EEBenchError(f"--batch-size {req.batch_size}: give at least 1")
    if req.workers < 1:
        raise EEBenchError(f"--workers {req.workers}: give at least 1")
    check_device(req.device)  # eval's checks, before a model is built
    check_inputs(spec.policy, spec.benchmark, spec.rename_map)
    bench = benchmark_spec(spec.benchmark)
    refs = bench.resolve_tasks(spec.tasks)
    look = bench.look(spec.look, spec.image_size)
    limits = step_limits(bench, refs, spec.max_steps)
    renames = tuple(spec.rename_map.items())
    recipe = PolicyRecipe(spec.policy, device=req.device, exits=spec.exits, rename_map=renames)
    ep = recipe(meta=True)
    vlm, expert = _exit_depths(spec, ep)
    if spec.exits is not None:
        missing = sorted(set(vlm) - set(ep.vlm_exits)) + sorted(set(expert) - set(ep.expert_exits))
        if missing:
            raise EEBenchError(f"exits {spec.exits} have VLM exits {ep.vlm_exits} and expert exits {ep.expert_exits}, "
                               f"the sweep needs depths {missing} too (distil them, or exit_depths = \"attached\")")
    elif (vlm, expert) != (list(ep.vlm_exits), list(ep.expert_exits)):
        recipe = PolicyRecipe(spec.policy, device=req.device, vlm_exits=tuple(vlm), expert_exits=tuple(expert),
                              rename_map=renames)
        ep = recipe(meta=True)
    budgets = sweep_budgets(spec, ep)
    block = -(-req.block // req.batch_size) * req.batch_size
    units = shard(plan_units([r.name for r in refs], budgets, spec.modes, spec.episodes, block), req.shard)

    who = Identity.of(spec.policy, ep, bench.name, str(look), spec.seed)
    own = store is None
    if own:  # a plan only reads: a missing store holds nothing and is not created
        store = ResultsStore.open(req.results, create=False) if resolve_path(req.results).exists() else None
    try:
        execution = _execution(spec, req, ep, bench, budgets, store)
        groups = {r.name: r.group for r in refs}
        pending = units if store is None else EpisodeLog(store, who, groups, limits, execution).pending(units)
        stored = sum(len(u.episodes) for u in units) - sum(len(u.episodes) for u in pending)
        sps = None if store is None else seconds_per_step(store, spec.policy)
        estimate = None
        if sps is not None:
            steps = {r.name: expected_steps(store, bench.name, r.name, limits[r.name]) for r in refs}
            estimate = sum(len(u.episodes) * steps[u.task] for u in pending) * sps / req.workers
    finally:
        if own and store is not None:
            store.close()
    return Plan(req, recipe, who, refs, budgets, limits, units, pending, stored, vlm, expert, sps, estimate, execution)


def _execution(spec: SweepSpec, req: SweepRequest, ep, bench, budgets, store) -> Execution:
    """The spec's execution condition, resolved as ``eval`` resolves its options (a ``profile``
    latency from ``store``, in the spec's one mode)."""
    from eebench.request import EvalRequest, resolve_execution

    if spec.execution == "sync":
        return Execution()
    if str(spec.latency).startswith("profile") and store is None:
        raise EEBenchError(f"latency = \"{spec.latency}\": no results store at {req.results or 'the default path'} "
                           f"to read profiles from: run `eebench profile --policy {spec.policy}` first")
    asked = EvalRequest(policy=spec.policy, benchmark=spec.benchmark, execution=spec.execution, latency=spec.latency,
                        latency_scale=spec.latency_scale, control_hz=spec.control_hz, device=req.device,
                        mode=spec.modes[0])
    return resolve_execution(asked, ep, bench, budgets, store)


def run_sweep(req: SweepRequest, show_progress: bool = True, backend=None, on_written=None) -> dict:
    """Run (or resume) a sweep; returns its plan summary with ``written`` and success per budget.

    ``backend`` overrides the one the request names (tests pass a backend they can reach into);
    ``on_written(unit, result)`` is called after each episode is stored."""
    from eebench.backends import UnitJob, make_backend
    from eebench.episodes import EpisodeLog, produce
    from eebench.store import ResultsStore

    spec = req.spec
    plan = plan_sweep(req)  # before the store is opened for writing: a refused plan writes nothing
    with ResultsStore.open(req.results) as store:
        if plan.pending:
            backend = backend or make_backend(
                req.backend,
                workers=req.workers,
                address=req.address,
                gpus_per_worker=req.gpus_per_worker,
                cpus_per_worker=req.cpus_per_worker,
            )
        job = UnitJob(
            plan.policy, spec.benchmark, plan.identity.render, spec.seed, spec.max_steps, req.batch_size, req.threads,
            execution=plan.execution,
        )
        log = EpisodeLog(store, plan.identity, {r.name: r.group for r in plan.refs}, plan.limits, plan.execution)
        done = produce(
            log,
            plan.units,
            job,
            backend,
            device=req.device,
            extra={
                "sweep": spec.as_dict(),
                "backend": req.backend,
                "workers": req.workers,
                "batch_size": req.batch_size,
                "shard": req.shard,
                "modes": list(spec.modes),
                "vlm_exits": plan.vlm_exits,
                "expert_exits": plan.expert_exits,
                "budgets": [b.as_list() for b in plan.budgets],
            },
            what=f"sweep {spec.name}",
            show_progress=show_progress,
            on_written=on_written,
        )
    success = [
        {
            "budget": row["budget"].as_list(),
            "mode": row["mode"],
            "episodes": row["episodes"],
            "success_rate": row["success_rate"],
        }
        for row in done.pop("success")
        if row["episodes"]
    ]
    return plan.summary() | {"backend": req.backend} | done | {"success": success}
