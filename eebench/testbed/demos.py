"""Scripted-expert demonstrations on Meta-World, written as a local LeRobotDataset.

Meta-World's scripted experts (``metaworld.policies``, one per task; lerobot's
``TASK_POLICY_MAPPING``) read the raw 39-d state; what gets recorded is lerobot's Meta-World
observation layout, exactly what a lerobot policy is trained and evaluated on:
``observation.image`` (corner2 camera, flipped like lerobot), ``observation.state`` (the 4-d
``agent_pos``), ``action`` (4-d, clipped to [-1, 1]) and the task sentence. Only successful
episodes are kept (an episode ends at its first success, as in evaluation). Seeds count up from
0 per task and stay below 1000, so they never overlap evaluation seeds (1000 + i).

    >>> from eebench.testbed.demos import collect_demos
    >>> info = collect_demos("reach,push", 2, out="results/testbed/demos", workers=2)  # doctest: +SKIP
    >>> info["episodes"], info["look"]                                                                  # doctest: +SKIP
    (4, 'fast@64')

(Not a doctest: the scripted experts run in the Meta-World simulator; tests/test_testbed_demos.py runs it.)

Layout of ``out``: a LeRobotDataset (``meta/``, ``data/``; images stored as PNG in parquet) plus
``eebench.json`` (render mode, image size, tasks, seeds used, expert success counts) so that
evaluation can render the same look (:func:`dataset_look`). Each finished task is written while
later ones are still collected (in task order, so the dataset is the same). Collection is
resumable: each task's finished episodes are kept in ``<out>.parts/<task>.npz`` until the dataset
is written, and the dataset itself is written to ``<out>.tmp`` and renamed, so ``out`` only ever
holds a complete one.
Running again with the same arguments on a complete dataset is a no-op.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eebench.envs.metaworld import BENCHMARK, Look, TaskRef, cached_env, check_frame, resolve_tasks
from eebench.errors import EEBenchError

log = logging.getLogger(__name__)

DEFAULT_OUT = "results/testbed/demos"
MAX_SEED = 999  # evaluation seeds start at 1000
FPS = 80  # lerobot's MetaworldEnv metadata["render_fps"] (what lerobot-eval recordings use)
SIDE_CAR = "eebench.json"


def features(image_size: int) -> dict:
    """LeRobotDataset features in lerobot's Meta-World layout."""
    return {
        "observation.image": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["hand_x", "hand_y", "hand_z", "gripper"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]},
    }


@dataclass
class Demo:
    """One successful expert episode: T observations and the T actions taken from them."""

    task: str
    seed: int
    images: Any  # (T, H, W, 3) uint8
    states: Any  # (T, 4) float32
    actions: Any  # (T, 4) float32


def expert_episode(env: Any, seed: int, max_steps: int | None = None) -> tuple[bool, Demo]:
    """Run the task's scripted expert for one episode; success ends it (lerobot-eval's rule)."""
    import numpy as np

    obs, _ = env.reset(seed=seed)
    check_frame(obs["pixels"], env.task)
    images, states, actions = [], [], []
    limit = int(max_steps or env._max_episode_steps)
    success = False
    for _ in range(limit):
        action = env.expert_action()  # from the raw 39-d state behind `obs`
        images.append(obs["pixels"])
        states.append(np.asarray(obs["agent_pos"], dtype=np.float32))
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("is_success"):
            success = True
            break
        if terminated or truncated:
            break
    demo = Demo(env.task, seed, np.stack(images), np.stack(states), np.stack(actions))
    return success, demo


def collect_task(
    ref: TaskRef,
    episodes: int,
    look: Look,
    *,
    parts_dir: Path | None = None,
    max_steps: int | None = None,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Collect ``episodes`` successful expert episodes for one task (seeds 0, 1, ... <= 999).

    Returns ``{"task", "demos": [Demo], "tried": n, "seeds": [...]}``; with ``parts_dir`` the result
    is saved as ``<task>.npz`` (and loaded from there on a rerun).
    """
    part = parts_dir / f"{ref.name}.npz" if parts_dir is not None else None
    if part is not None and part.exists():
        loaded = load_part(part)
        if len(loaded["demos"]) >= episodes:
            if progress is not None:
                progress(
                    {
                        "task": ref.name,
                        "done": episodes,
                        "steps": sum(len(d.actions) for d in loaded["demos"][:episodes]),
                        "cached": True,
                    }
                )
            return loaded | {"demos": loaded["demos"][:episodes]}
    import warnings

    # Meta-World's experts warn "Constant(s) may be too high" on import-time constants; it would
    # interleave with the progress bar and says nothing about the demos (actions are clipped).
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    env = cached_env(ref.name, look)
    demos, tried = [], 0
    for seed in range(MAX_SEED + 1):
        if len(demos) >= episodes:
            break
        ok, demo = expert_episode(env, seed, max_steps)
        tried += 1
        if ok:
            demos.append(demo)
        if progress is not None:
            progress({"task": ref.name, "ok": ok, "steps": len(demo.actions)})
    if len(demos) < episodes:
        raise EEBenchError(
            f"the scripted expert solved only {len(demos)} of {tried} episodes of {ref.name} (seeds 0..{MAX_SEED}); "
            f"ask for fewer --episodes-per-task"
        )
    result = {"task": ref.name, "demos": demos, "tried": tried, "seeds": [d.seed for d in demos]}
    if part is not None:
        save_part(part, demos, tried)
    return result


def save_part(part: Path, demos: list[Demo], tried: int) -> None:
    """A task's finished demos (and how many episodes the expert tried) as ``part`` (an ``.npz``), atomically."""
    import numpy as np

    part.parent.mkdir(parents=True, exist_ok=True)
    tmp = part.with_suffix(".tmp.npz")
    arrays = {"tried": np.array(tried), "seeds": np.array([d.seed for d in demos])}
    for i, d in enumerate(demos):
        arrays[f"images_{i}"], arrays[f"states_{i}"], arrays[f"actions_{i}"] = d.images, d.states, d.actions
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, part)


def load_part(path: Path) -> dict:
    import numpy as np

    with np.load(path) as z:
        seeds = [int(s) for s in z["seeds"]]
        task = path.name.removesuffix(".npz")
        demos = [Demo(task, s, z[f"images_{i}"], z[f"states_{i}"], z[f"actions_{i}"]) for i, s in enumerate(seeds)]
        return {"task": task, "demos": demos, "tried": int(z["tried"]), "seeds": seeds}


# --- worker processes ----------------------------------------------------------------------------

_EVENTS: dict = {}


def _init_worker(queue: Any) -> None:
    _EVENTS["queue"] = queue


def _collect_in_worker(ref: TaskRef, episodes: int, look: Look, parts_dir: Path, max_steps: int | None) -> dict:
    queue = _EVENTS.get("queue")
    result = collect_task(
        ref, episodes, look, parts_dir=parts_dir, max_steps=max_steps, progress=queue.put if queue else None
    )
    return {k: v for k, v in result.items() if k != "demos"}  # demos travel through the .npz, not the pipe


# --- the whole collection ------------------------------------------------------------------------


def _sidecar(tasks: list[TaskRef], episodes: int, look: Look, max_steps: int | None) -> dict:
    return {
        "kind": "eebench-testbed-demos",
        "benchmark": BENCHMARK,
        "render": look.mode,
        "image_size": look.image_size,
        "look": str(look),
        "tasks": [t.name for t in tasks],
        "groups": {t.name: t.group for t in tasks},
        "episodes_per_task": episodes,
        "max_steps": max_steps,
        "expert": "metaworld.policies (lerobot TASK_POLICY_MAPPING)",
        "fps": FPS,
    }


def _same_request(a: dict, b: dict) -> bool:
    keys = ("benchmark", "render", "image_size", "tasks", "episodes_per_task", "max_steps")
    return all(a.get(k) == b.get(k) for k in keys)


def dataset_look(root: str | Path) -> Look:
    """The look a demos dataset was rendered with (from its ``eebench.json``)."""
    meta = json.loads((Path(root) / SIDE_CAR).read_text())
    return Look(meta["render"], meta["image_size"])


def collect_demos(
    tasks: str | list[TaskRef],
    episodes_per_task: int,
    *,
    out: str | Path = DEFAULT_OUT,
    look: Look = Look("fast", 64),
    workers: int | None = None,
    max_steps: int | None = None,
    repo_id: str = "eebench/metaworld-demos",
    overwrite: bool = False,
    show_progress: bool = True,
) -> dict:
    """Collect expert demos for ``tasks`` and write a LeRobotDataset at ``out``; returns its sidecar.

    ``workers`` processes (default: min(tasks, CPU cores)), one task at a time each. An existing
    complete dataset made with the same arguments is kept (``"skipped": True``); a different one
    is refused unless ``overwrite``.
    """
    refs = resolve_tasks(tasks) if isinstance(tasks, str) else list(tasks)
    if episodes_per_task < 1:
        raise EEBenchError(f"--episodes-per-task {episodes_per_task}: give at least 1")
    out = Path(out)
    want = _sidecar(refs, episodes_per_task, look, max_steps)
    if out.exists():
        side = out / SIDE_CAR
        have = json.loads(side.read_text()) if side.exists() else None
        if have is not None and have.get("complete") and _same_request(have, want) and not overwrite:
            log.info("%s: complete demos dataset with these settings already exists (%d episodes); nothing to do",
                     out, have["episodes"])
            return have | {"skipped": True}
        if not overwrite:
            what = "a different demos dataset" if have else "something that is not an eebench demos dataset"
            raise EEBenchError(f"{out} already holds {what}; pass --overwrite to replace it or choose another --out")
        shutil.rmtree(out)
    parts = out.with_name(out.name + ".parts")
    t0 = time.perf_counter()
    info, collected = _collect_all(refs, episodes_per_task, look, parts, out, want, repo_id, workers, max_steps,
                                   show_progress)
    info["collect_s"] = round(collected - t0, 2)
    info["write_s"] = round(time.perf_counter() - collected, 2)  # the writing left after the last task's collection
    (out / SIDE_CAR).write_text(json.dumps(info, indent=2) + "\n")
    shutil.rmtree(parts, ignore_errors=True)
    return info


def _collect_all(refs, episodes, look, parts, out, sidecar, repo_id, workers, max_steps,
                 show_progress) -> tuple[dict, float]:
    """Collect every task's demos, writing each finished task into the dataset (in task order) while
    later ones are still collected (the main process is otherwise idle, and so is a core once only
    the last task runs); returns the dataset's sidecar and the ``perf_counter`` time collection ended."""
    from eebench.envs.progress import episode_progress

    workers = max(1, min(workers or (os.cpu_count() or 1), len(refs)))
    bar = episode_progress(disable=not show_progress, transient=False)
    overall = bar.add_task("all tasks", total=episodes * len(refs), steps=0, note="")
    rows = {r.name: bar.add_task(r.name, total=episodes, steps=0, note="", start=False) for r in refs}
    tried: dict[str, int] = {r.name: 0 for r in refs}
    ok: dict[str, int] = {r.name: 0 for r in refs}

    def on_event(ev: dict) -> None:
        name = ev["task"]
        bar.start_task(rows[name])
        steps = bar.tasks[rows[name]].fields["steps"] + ev.get("steps", 0)
        if ev.get("cached"):
            ok[name] = tried[name] = ev["done"]
            note = "cached"
        else:
            tried[name] += 1
            ok[name] += bool(ev["ok"])
            note = f"expert {ok[name]}/{tried[name]}"
        bar.update(rows[name], completed=ok[name], steps=steps, note=note)
        bar.update(overall, completed=sum(ok.values()), steps=bar.tasks[overall].fields["steps"] + ev.get("steps", 0))

    summaries: dict[str, dict] = {}
    with bar:
        writer = _DatasetWriter(refs, parts, out, sidecar, repo_id, bar)
        try:
            if workers == 1:
                for ref in refs:
                    r = collect_task(ref, episodes, look, parts_dir=parts, max_steps=max_steps, progress=on_event)
                    summaries[ref.name] = {k: v for k, v in r.items() if k != "demos"}
                    writer.write_ready(set(summaries))
            else:
                _collect_parallel(refs, episodes, look, parts, workers, max_steps, on_event, summaries, writer)
        except BaseException:
            writer.close()
            raise
        info = writer.finish(summaries)
        return info, writer.collected_at


def _collect_parallel(refs, episodes, look, parts, workers, max_steps, on_event, summaries, writer) -> None:
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor

    # spawn: each worker gets its own fresh GL (EGL) context; one process handles one task at a time.
    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    events = manager.Queue()
    try:
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(events,)) as pool:
            futures = {pool.submit(_collect_in_worker, r, episodes, look, parts, max_steps): r for r in refs}

            def drain(block: bool) -> None:
                while True:
                    try:
                        on_event(events.get(timeout=0.2) if block else events.get_nowait())
                        block = False
                    except queue_mod.Empty:
                        return

            while not all(f.done() for f in futures):
                drain(block=True)
                collected = {ref.name for f, ref in futures.items() if f.done() and f.exception() is None}
                writer.write_ready(collected, between=lambda: drain(block=False))
            drain(block=False)
            for f, ref in futures.items():
                summaries[ref.name] = f.result()  # re-raises a worker's EEBenchError here
    finally:
        manager.shutdown()


class _DatasetWriter:
    """The LeRobotDataset at ``<out>.tmp``, written task by task in the requested order from the
    tasks' ``.npz`` parts, and renamed to ``out`` only once complete."""

    def __init__(self, refs, parts: Path, out: Path, sidecar: dict, repo_id: str, bar) -> None:
        import datasets
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from eebench.lerobot_reader import video_backend

        self.refs, self.parts, self.out, self.sidecar, self.bar = refs, parts, out, sidecar, bar
        self.tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.ds = LeRobotDataset.create(
            repo_id=repo_id,
            fps=FPS,
            features=features(sidecar["image_size"]),
            root=self.tmp,
            robot_type="sawyer",
            use_videos=False,  # 64 px frames: PNG in parquet is small, and needs no video codec to read
            video_backend=video_backend(),
        )
        # lerobot's save_episode runs a datasets `Map` with its own tqdm bar per episode; ours says it all.
        datasets.disable_progress_bars()
        self.job = bar.add_task("writing dataset", total=sidecar["episodes_per_task"] * len(refs), steps=0,
                                note=str(out), start=False)
        self.written = 0  # tasks written, a prefix of refs
        self.frames = 0
        self.seeds: dict[str, list[int]] = {}
        self.closed = False
        self.collected_at: float | None = None

    def write_ready(self, collected: set[str], between: Callable[[], None] | None = None) -> None:
        """Write the next tasks in order whose demos are all collected; ``between`` runs after each episode."""
        if self.collected_at is None and len(collected) == len(self.refs):
            self.collected_at = time.perf_counter()  # what is left from here on is writing alone
        while self.written < len(self.refs) and self.refs[self.written].name in collected:
            ref = self.refs[self.written]
            self.bar.start_task(self.job)
            demos = load_part(self.parts / f"{ref.name}.npz")["demos"][: self.sidecar["episodes_per_task"]]
            self.seeds[ref.name] = [d.seed for d in demos]
            for d in demos:
                for t in range(len(d.actions)):
                    self.ds.add_frame(
                        {
                            "observation.image": d.images[t],
                            "observation.state": d.states[t],
                            "action": d.actions[t],
                            "task": ref.description,
                        }
                    )
                self.ds.save_episode()
                self.frames += len(d.actions)
                self.bar.update(self.job, advance=1, steps=self.frames)
                if between is not None:
                    between()
            self.written += 1

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.ds.finalize()
            import datasets

            datasets.enable_progress_bars()

    def finish(self, summaries: dict) -> dict:
        """Write what is left, finalise, and move the complete dataset to ``out``; returns its sidecar."""
        try:
            self.write_ready(set(summaries))
        finally:
            self.close()
        info = self.sidecar | {
            "complete": True,
            "episodes": sum(len(s) for s in self.seeds.values()),
            "frames": self.frames,
            "seeds": self.seeds,
            "expert_tried": {name: summaries[name]["tried"] for name in self.seeds},
        }
        (self.tmp / SIDE_CAR).write_text(json.dumps(info, indent=2) + "\n")
        os.replace(self.tmp, self.out)
        return info
