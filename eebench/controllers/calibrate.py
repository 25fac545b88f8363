"""Thresholds from data that are not test episodes: a target mean cost per chunk on a dataset's frames.

``eebench controllers calibrate SPEC --dataset ROOT --target-cost F`` chooses the threshold of a
per-chunk controller (``adaptive-steps``, ``consistency-exit``) so that its mean cost per chunk
over frames of a lerobot dataset is at most the fraction F of the full budget's and as close to
it as the frames allow, as DeeR-VLA solves its exit thresholds on demonstration data for a target
average compute. The frames are the dataset's held-out part (the last 10% of its episodes, as
``eebench distil`` holds them out, ``--frames`` of them evenly spaced), so the thresholds never
look at an evaluation episode; the chosen threshold, F and the dataset's identity
(name@hash/frames) go into the controller's spec, which every episode it runs then stores.

How: each frame is one chunk (the policy's preprocessor on the frame, one noise draw seeded by
the frame's index); every run the controller could make for it is computed once through the
chunk cache, which gives, for every threshold, what the controller executes and what its runs
computed (their cost by phase, priced by one FLOP count per budget on a calibration frame). The mean
cost is a step function of the threshold, decreasing; its steps are the frames' own RMS
differences, so the answer is exact for these frames.

    >>> from eebench.controllers.calibrate import choose_threshold
    >>> choose_threshold([0.0, 0.1, 0.2, 0.3], lambda t: 1.0 - t, 0.75)   # cost(0.3) = 0.7 <= 0.75
    (0.3, 0.7)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from eebench.budget import Budget
from eebench.errors import EEBenchError


def choose_threshold(candidates: Iterable[float], cost: Callable[[float], float], target: float) -> tuple[float, float]:
    """The smallest candidate whose cost is at most ``target`` (cost decreasing in the threshold);
    when none is, the smallest that reaches the floor (the lowest cost any threshold gives).

        >>> choose_threshold([0.0, 0.1, 0.2, 0.3], lambda t: max(0.8, 1.0 - t), 0.5)
        (0.2, 0.8)
    """
    costs = {t: cost(t) for t in sorted(set(candidates))}
    met = [t for t, c in costs.items() if c <= target]
    if not met:
        floor = min(costs.values())
        met = [t for t, c in costs.items() if c == floor]
    return met[0], costs[met[0]]


def dataset_identity(root: Path, frames: list[int]) -> str:
    """name@hash/frames: the dataset's metadata (``meta/``) by content, and the frames used, hashed.

    Content, not bytes: a JSON file counts as its parsed value dumped with sorted keys, a parquet
    file as its table (columns sorted by name, values and types, without the writer's schema
    metadata), anything else by its bytes; so identical data has one id however its writer ordered
    keys (lerobot's ``meta/stats.json`` follows Python's hash randomisation) or stamped its files.

        >>> import json, tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp()) / "demos"; (root / "meta").mkdir(parents=True)
        >>> _ = (root / "meta" / "stats.json").write_text(json.dumps({"b": 1, "a": [2]}))
        >>> first = dataset_identity(root, [0, 5])
        >>> _ = (root / "meta" / "stats.json").write_text(json.dumps({"a": [2], "b": 1}, indent=4))
        >>> dataset_identity(root, [0, 5]) == first, first.startswith("demos@"), first.endswith("/2")
        (True, True, True)
    """
    h = hashlib.sha256()
    for path in sorted((root / "meta").rglob("*")):
        if path.is_file():
            h.update(path.relative_to(root).as_posix().encode())
            h.update(_canonical_content(path))
    h.update(json.dumps(frames).encode())
    return f"{root.name}@{h.hexdigest()[:12]}/{len(frames)}"


def _canonical_content(path: Path) -> bytes:
    """A metadata file's content in a canonical form (see :func:`dataset_identity`), prefixed by what it is."""
    raw = path.read_bytes()
    if path.suffix == ".json":
        try:
            return b"json:" + json.dumps(json.loads(raw), sort_keys=True, separators=(",", ":")).encode()
        except (ValueError, UnicodeDecodeError, RecursionError):
            pass
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(path)
        except (pa.ArrowException, OSError):
            table = None
        if table is not None:
            table = table.select(sorted(table.column_names)).replace_schema_metadata(None).combine_chunks()
            table = pa.Table.from_arrays(table.columns, schema=pa.schema([f.remove_metadata() for f in table.schema]))
            sink = pa.BufferOutputStream()
            with pa.ipc.new_stream(sink, table.schema) as writer:
                writer.write_table(table)
            return b"table:" + sink.getvalue().to_pybytes()
    return b"bytes:" + raw


@dataclass(frozen=True)
class FrameRuns:
    """One frame's chunk: every ladder level's actions and the work (per phase) of running the levels in order."""

    actions: dict  # budget -> actions
    work: dict  # budget -> {phase: units computed when run in ladder order}


def calibrate(spec: str, dataset: str, target: float, frames: int = 64, policy: str = "smolvla-tiny",
              exits: str | None = None, device: str = "cpu", mode: str = "exits", show_progress: bool = True) -> dict:
    """The calibrated controller (its spec) and what was measured; see the module docstring."""
    return calibrate_targets(spec, dataset, [target], frames, policy, exits, device, mode, show_progress)[0]


def calibrate_targets(spec: str, dataset: str, targets: list[float], frames: int = 64, policy: str = "smolvla-tiny",
                      exits: str | None = None, device: str = "cpu", mode: str = "exits",
                      show_progress: bool = True) -> list[dict]:
    """:func:`calibrate` at several target costs from one pass over the frames (one document each)."""
    from eebench import mode as modes
    from eebench.checks import check_device
    from eebench.controllers import parse_controller
    from eebench.controllers.base import AgreementLadder, _parse_params

    for target in targets:
        if not 0 < target <= 1:
            raise EEBenchError(f"--target-cost {target} must be a fraction of the full budget's cost in (0, 1]")
    if frames < 1:
        raise EEBenchError(f"--frames {frames} must be >= 1")
    controller = parse_controller(spec)  # before any model is built
    if not isinstance(controller, AgreementLadder):
        raise EEBenchError(
            f"{controller.name!r} has no threshold to calibrate: give adaptive-steps or consistency-exit"
        )
    chosen_here = sorted({"threshold", "target", "dataset"} & set(_parse_params(type(controller),
                                                                                spec.partition(":")[2])))
    if chosen_here:  # calibration sets them: one given would be replaced without a word
        raise EEBenchError(
            f"controller spec {spec!r} gives {', '.join(chosen_here)}, which calibrate chooses (--target-cost, "
            f"--dataset): drop {' and '.join(f'{k}=' for k in chosen_here)} from the spec, or run the spec as it is "
            f"(`eebench eval --controller {spec}`)"
        )
    check_device(device)
    root = Path(dataset).expanduser()
    if not (root / "meta" / "info.json").is_file():
        raise EEBenchError(f"--dataset {dataset} is not a local LeRobotDataset directory (no meta/info.json): "
                           "give one, e.g. the folder `eebench testbed demos` wrote")
    mode = modes.check(mode)
    import torch

    from eebench.distil.data import collate, open_dataset, split_frames
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load(policy, exits=exits, device=device)
    controller = controller.bind(ep)
    data = open_dataset(str(root), ep.policy.config)
    held = split_frames(data, frames).val
    full = ep.full_budget
    device_of = next(ep.policy.parameters()).device
    # priced on the inputs `eebench profile` counts (its sample batch), as `eebench controllers`
    # prices the episodes: a frame's own (shorter) instruction made the full budget 0.23 GFLOPs on
    # the testbed against the profile's 0.38, and the targets then meant other fractions there
    prices = _prices(ep, controller, ep.sample_batch(1, lang_tokens=ep.default_lang_tokens), mode)
    per_frame = []
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    columns = (TextColumn("calibrate {task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not show_progress or not console.is_terminal) as bar:
        task = bar.add_task(controller.name, total=len(held))
        for index in held:
            batch = ep.loaded.preprocessor(collate(data, [index]))
            noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(int(index)))
            per_frame.append(_frame_runs(ep, controller, batch, noise.to(device_of), mode))
            bar.advance(task)

    def mean_cost(t: float) -> float:
        bound = replace(controller, threshold=t)
        return sum(_replay(bound, f, prices) for f in per_frame) / len(per_frame) / prices[full]["total"]

    candidates = {0.0} | {d for f in per_frame for d in _differences(controller, f)}
    identity = dataset_identity(root, held)
    docs = []
    for target in targets:
        threshold, achieved = choose_threshold(candidates, mean_cost, target)
        chosen = replace(controller, threshold=float(threshold), target=target, dataset=identity)
        docs.append({"spec": chosen.spec, "controller": controller.name, "threshold": chosen.threshold,
                     "target_cost": target, "achieved_cost": achieved, "frames": len(held), "dataset": identity,
                     "dataset_root": str(root), "policy": policy, "exits": exits, "mode": mode,
                     "full_budget": full.as_list(), "full_gflops": prices[full]["total"],
                     "cost_floor": mean_cost(max(candidates)), "cost_ceiling": mean_cost(0.0)})
    return docs


def _prices(ep, controller, batch: dict, mode: str) -> dict:
    """Per budget the controller may run (and the full one): GFLOPs per phase of a fresh run on
    ``batch`` (the profile's sample inputs), counted once in the profiler convention (``eebench profile``'s)."""
    import torch

    from eebench.controllers.cost import PhaseCost
    from eebench.profiling import flops

    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    out = {}
    for budget in {*controller.budgets(), ep.full_budget}:
        call = flops.budget_call(ep, budget, batch, noise, mode)
        with torch.no_grad():
            count = flops.count_profiler(call, steps=budget.D)
        out[budget] = {**PhaseCost.of({"profiler": count.gflops()}).gflops, "total": count.total * 1e-9}
    return out


def _frame_runs(ep, controller, batch, noise, mode: str) -> FrameRuns:
    """Every level the controller may run, in the order it runs them, through one chunk."""
    actions, work = {}, {}
    with ep.chunk(batch, noise, mode=mode) as c:
        for budget in controller.budgets():
            actions[budget] = c.run(budget)
    for run in c.runs:
        work[run.budget] = run.computed | {"_needed": run.needed}
    return FrameRuns(actions, work)


def _replay(controller, frame: FrameRuns, prices: dict) -> float:
    """GFLOPs of the frame's chunk at ``controller``'s threshold: the levels it would run, priced by phase.

    :func:`_frame_runs` ran every budget the controller may run, in the order it may run them. An
    agreement ladder runs a prefix of that order, so each level's work is what it would compute;
    the look-ahead and probe rules skip levels, but then a run shares only the prefix and the first
    velocity of its (V, A), which the runs before it in both orders computed alike.
    """
    ran: list[Budget] = []

    def run(budget):
        if budget not in ran:
            ran.append(budget)
        return frame.actions[budget]

    controller.act(None, run)
    total = 0.0
    for budget in ran:
        units = frame.work[budget]
        needed = units["_needed"]
        total += sum(prices[budget][p] * units[p] / needed[p] for p in needed if needed[p])
    return total


def _differences(controller, frame: FrameRuns) -> list[float]:
    """The RMS differences the controller compares on this frame: where its cost can change."""
    from eebench.controllers.base import rms_difference

    ladder = controller.ladder()
    if getattr(controller, "rule", "agreement") == "look-ahead":
        e = rms_difference(frame.actions[ladder[0]], frame.actions[ladder[1]])
        return [2 * e / d for d in controller.steps]
    return [rms_difference(frame.actions[b], frame.actions[a]) for a, b in zip(ladder, ladder[1:])]
