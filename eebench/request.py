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
    execution: str = "sync"  # sync | async | rtc (eebench.execution)
    latency: str | None = None  # ms:X | table:FILE | profile[:REF] (async and rtc)
    latency_scale: float = 1.0
    control_hz: float | None = None  # None: the benchmark's control rate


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
    check_execution_request(req.execution, req.latency, req.latency_scale, req.control_hz, req.policy)
    bench = _benchmark(req.benchmark)
    check_inputs(req.policy, bench.name, req.rename_map)
    for text in req.vads:  # the syntax here; the depths against the policy once it is loaded
        if min(Budget.parse(text).as_list()) < 1:
            raise EEBenchError(f"--vad {text}: V, A and D must each be at least 1")
    if req.budget_map is not None:
        check_budget_map(req.budget_map, req.vads, req.policy, bench, bench.resolve_tasks(req.tasks), req.mode)


def check_execution_request(execution: str, latency: str | None, scale: float, control_hz: float | None,
                            policy: str) -> None:
    """The execution options, before anything loads: the mode, a latency model only beside
    ``async``/``rtc`` and always there (its syntax, a table file's content), the scale and rate
    positive, and ``rtc`` only for a policy family lerobot's real-time chunking supports."""
    from eebench import execution as ex

    mode = ex.check_execution(execution)
    ex.check_scale(scale)
    if control_hz is not None:
        ex.check_control_hz(control_hz)
    if mode == ex.SYNC:
        given = [o for o, v in (("--latency", latency), ("--control-hz", control_hz)) if v is not None]
        if scale != 1.0:
            given.append("--latency-scale")
        if given:
            raise EEBenchError(f"{', '.join(given)} set(s) the delay of --execution async or rtc; the default "
                               "--execution sync has none: add --execution async (or rtc), or leave them out")
        return
    if latency is None:
        raise EEBenchError(f"--execution {mode} needs --latency: ms:X (fixed), table:FILE (per budget) or "
                           "profile (the store's measured latencies)")
    ex.parse_latency(latency)
    if mode == "rtc":
        family = policy_family(policy)
        if family is not None and family not in ex.RTC_FAMILIES:
            raise EEBenchError(f"--execution rtc: lerobot's real-time chunking does not support {family} policies "
                               f"({', '.join(ex.RTC_FAMILIES)} only); use --execution async")


def policy_family(source: str) -> str | None:
    """The lerobot policy type of a preset or checkpoint directory without building it; None for a hub id."""
    import json
    from pathlib import Path

    from eebench.policies.presets import PRESETS

    if source in PRESETS:
        return PRESETS[source].family
    try:
        return str(json.loads((Path(source).expanduser() / "config.json").read_text())["type"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def resolve_execution(req: EvalRequest, policy, bench, budgets, store=None):
    """The run's :class:`~eebench.execution.Execution`: ``f`` (``--control-hz``, else the
    benchmark's rate), ``s`` (the policy's ``n_action_steps``) and the latency model, a
    ``profile`` one read from ``store``; every budget of ``budgets`` must have a latency.
    ``policy`` is the (meta-loaded will do) :class:`~eebench.policies.exited.ExitedPolicy`."""
    from eebench import execution as ex

    mode = ex.check_execution(req.execution)
    if mode == ex.SYNC:
        return ex.Execution()
    if mode == "rtc" and not policy.policy.supports_rtc():
        raise EEBenchError(f"--execution rtc: lerobot's {type(policy.policy).__name__} does not support real-time "
                           "chunking; use --execution async")
    model = ex.parse_latency(req.latency)
    if model.kind == "profile":
        model = profile_latency(model, store, policy, req, budgets)
    model.check_budgets(budgets)
    return ex.Execution(mode, model, ex.check_scale(req.latency_scale),
                        ex.check_control_hz(req.control_hz or bench.control_hz),
                        int(policy.policy.config.n_action_steps))


BUSY_SPREAD = 2.0
"""A profile whose p90 is over this many times its p10 was measured on a busy machine (warned)."""


def profile_latency(model, store, policy, req: EvalRequest, budgets):
    """``--latency profile[:REF]`` resolved from the store's profile records of this policy
    (weights), exits, mode and ``--device``: each budget's median per chunk, or with ``REF`` its
    ratio to the full budget's median measured in the same profile run (so a machine's load
    cancels), times ``REF`` ms. One line naming the ``eebench profile`` command when absent."""
    import dataclasses
    import logging

    from eebench.store import NO_EXITS

    full = policy.full_budget
    wanted = list(dict.fromkeys([*budgets, *([full] if model.reference_ms is not None else [])]))
    prof = store.profiles(policy_id=policy.policy_id(), device=req.device, mode=req.mode)
    prof = prof[prof["exits_id"].isin({policy.exits_id(), NO_EXITS}) & prof["latency_median_ms"].notna()]
    rows = {}
    ranked = prof.assign(_own=(prof["exits_id"] == policy.exits_id()).astype(int)).sort_values(["_own", "id"])
    for r in ranked.itertuples(index=False):
        rows[(int(r.V), int(r.A), int(r.D))] = r  # own exits win, then the newest
    missing = [b for b in wanted if tuple(b.as_list()) not in rows]
    if missing:
        vads = " ".join(f"--vad {','.join(str(x) for x in b.as_list())}" for b in missing)
        raise EEBenchError(f"--latency profile: the store has no {req.device} latency of {len(missing)} budget(s) "
                           f"of {req.policy} in mode {req.mode}: run `eebench profile --policy {req.policy} {vads} "
                           f"--device {req.device} --mode {req.mode}` first (same --results), or give --latency ms:X")
    table, busy = {}, []
    for b in budgets:
        r = rows[tuple(b.as_list())]
        ms = float(r.latency_median_ms)
        if model.reference_ms is not None:
            same_run = prof[(prof["run_id"] == r.run_id) & (prof["V"] == full.V) & (prof["A"] == full.A)
                            & (prof["D"] == full.D)]
            reference = (float(same_run.iloc[-1]["latency_median_ms"]) if len(same_run)
                         else float(rows[tuple(full.as_list())].latency_median_ms))  # else the newest full budget's
            ms = ms / reference * model.reference_ms
        table[",".join(str(x) for x in b.as_list())] = ms
        if r.latency_p10_ms and r.latency_p90_ms and r.latency_p90_ms > BUSY_SPREAD * r.latency_p10_ms:
            busy.append(str(b))
    if busy:
        logging.getLogger(__name__).warning(
            "--latency profile: the profile of %s spreads over %.0fx between p10 and p90: the machine was busy when "
            "it was measured (profile:REF takes ratios to the full budget, which a steady load cancels)",
            ", ".join(busy), BUSY_SPREAD)
    return dataclasses.replace(model, table=table, device=req.device)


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
