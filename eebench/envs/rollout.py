"""Closed-loop episodes with lerobot-eval's protocol, one record per episode.

The loop is lerobot-eval's ``rollout`` for a batch of one env, built from lerobot's own parts:
``preprocess_observation`` -> task sentence -> env preprocessor -> policy preprocessor ->
``policy.select_action`` (under ``torch.inference_mode``) -> policy postprocessor -> env
postprocessor -> ``env.step``. Protocol (as ``eval_policy``): episode ``i`` of a task is seeded
``1000 + i`` (and, on LIBERO, starts from init state ``i``); ``policy.reset()`` before each
episode; an episode ends at its first success (lerobot's Meta-World and LIBERO envs terminate on
success) or at the step limit (Meta-World 500, LIBERO's per-suite limit, or ``max_steps``);
success = any step succeeded; reward = sum over the steps taken. The tests check this against
lerobot's own ``rollout``/``eval_policy`` action by action, on both benchmarks.

What differs between benchmarks (tasks, envs and start states, env processors, step limit, the
picture for videos) comes from one :class:`~eebench.envs.registry.Benchmark` per benchmark, named
by ``benchmark=`` ("metaworld", the default, or "libero").

Any lerobot policy works: pass anything with ``.policy``, ``.preprocessor``, ``.postprocessor``
(a :class:`~eebench.policies.load.LoadedPolicy`). Budgets are applied by the caller's context
manager around the episodes, e.g. ``budget_context=lambda handle, b: exited.use_budget(b)``;
the policy's ordinary ``select_action`` then runs at that budget.

    >>> from eebench.envs.metaworld import Look
    >>> from eebench.envs.rollout import PolicySpec, run_task
    >>> results = run_task(PolicySpec("smolvla-tiny"), "reach", episodes=2, look=Look("fast", 64), max_steps=30)  # doctest: +SKIP
    >>> [(r.seed, r.steps, r.success) for r in results]                                                       # doctest: +SKIP
    [(1000, 30, False), (1001, 30, False)]

LIBERO (the libero extra), episodes 0 and 1 of task 0 of libero_spatial at init states 0 and 1:

    >>> from eebench.envs.libero import look
    >>> results = run_task(PolicySpec("smolvla-libero-tiny"), "libero_spatial:0", 2, look=look("fast"), max_steps=10, benchmark="libero")  # doctest: +SKIP
    >>> [(r.group, r.seed, r.steps) for r in results]                                                                                      # doctest: +SKIP
    [('libero_spatial', 1000, 10), ('libero_spatial', 1001, 10)]

Several tasks in ``W`` worker processes (each rebuilds the policy from a picklable factory):

    >>> results = run_tasks(PolicySpec("smolvla-tiny"), "reach,push", episodes=2, workers=2, max_steps=30)  # doctest: +SKIP

Latency: ``latency_ms`` is the median wall time of the ``select_action`` calls that ran the
model (those that found the policy's action queue empty), i.e. one action-chunk inference each,
with CUDA synchronised before the clock stops.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
import os
import statistics
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eebench.envs.look import Look
from eebench.envs.metaworld import BENCHMARK
from eebench.envs.registry import Benchmark, benchmark_spec
from eebench.errors import EEBenchError

START_SEED = 1000  # lerobot-eval's default `--seed`; episode i of every task uses START_SEED + i
VIDEO_FPS = 80  # lerobot's MetaworldEnv and LiberoEnv metadata["render_fps"], when an env has none


# --- records -------------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    """One evaluated episode. ``render`` is the look label (``fast@64``, ``faithful@480``).

    ``budget`` is the (V, A, D) the caller's context applied, or None for the policy as it is.
    ``latency_ms`` is the median per action-chunk inference (None if the model never ran).
    """

    task: str
    group: str
    episode: int
    seed: int
    success: bool
    steps: int
    reward: float
    latency_ms: float | None
    render: str
    chunk_calls: int = 0
    wall_s: float = 0.0
    budget: tuple[int, int, int] | None = None
    video: str | None = None
    actions: Any = field(default=None, repr=False, compare=False)  # (steps, action_dim) float32 when recorded
    frames: list | None = field(default=None, repr=False, compare=False)  # HxWx3 uint8 per observation

    def row(self, policy: str, exits_id: str | None = None, benchmark: str = BENCHMARK) -> dict:
        """The results-store row: policy, exits_id, benchmark, group, task, V, A, D, episode, seed,
        success, steps, reward, latency_ms, render."""
        V, A, D = self.budget if self.budget is not None else (None, None, None)
        return {
            "policy": policy,
            "exits_id": exits_id,
            "benchmark": benchmark,
            "group": self.group,
            "task": self.task,
            "V": V,
            "A": A,
            "D": D,
            "episode": self.episode,
            "seed": self.seed,
            "success": bool(self.success),
            "steps": int(self.steps),
            "reward": float(self.reward),
            "latency_ms": self.latency_ms,
            "render": self.render,
        }

    def light(self) -> EpisodeResult:
        """A copy without frames/actions (cheap to send between processes)."""
        return dataclasses.replace(self, frames=None, actions=None)


def _budget_tuple(budget: Any) -> tuple[int, int, int] | None:
    if budget is None:
        return None
    if all(hasattr(budget, k) for k in ("V", "A", "D")):
        return (int(budget.V), int(budget.A), int(budget.D))
    v, a, d = budget
    return (int(v), int(a), int(d))


# --- policies in worker processes ----------------------------------------------------------------


@dataclass(frozen=True)
class PolicySpec:
    """A picklable recipe that rebuilds a policy in any process: ``PolicySpec(...)()`` -> handle.

    ``source`` is what :func:`eebench.policies.load.load_policy` takes (preset, directory, hub id).
    ``loader`` (``"module:function"``, called as ``fn(source=, device=, exits=)``) lets another
    module build the handle instead, e.g. an exit-enabled policy from ``exits``; the handle needs
    ``.policy``, ``.preprocessor``, ``.postprocessor`` and, for budgets, ``.use_budget(budget)``.

        >>> PolicySpec("smolvla-tiny").label
        'smolvla-tiny'
    """

    source: str
    device: str = "cpu"
    exits: str | None = None
    loader: str | None = None

    @property
    def label(self) -> str:
        return self.source if self.exits is None else f"{self.source}+{self.exits}"

    def __call__(self) -> Any:
        if self.loader is not None:
            module, _, name = self.loader.partition(":")
            fn = getattr(importlib.import_module(module), name)
            return fn(source=self.source, device=self.device, exits=self.exits)
        if self.exits is not None:
            raise EEBenchError(
                f"PolicySpec({self.source!r}, exits={self.exits!r}) needs a loader ('module:function') that attaches exits"
            )
        from eebench.policies.load import load_policy

        return load_policy(self.source, device=self.device)


def default_budget_context(handle: Any, budget: Any) -> AbstractContextManager:
    """``handle.use_budget(budget)``; no budget: the policy as it is."""
    return mode_budget_context(handle, budget)


def mode_budget_context(handle: Any, budget: Any, mode: str = "exits") -> AbstractContextManager:
    """``handle.use_budget(budget)`` run in ``mode`` (:mod:`eebench.mode`); no budget: the policy as it is.

    Module-level, so ``functools.partial(mode_budget_context, mode=...)`` pickles for workers.
    """
    from eebench import mode as modes

    if budget is None:
        return contextlib.nullcontext()
    use = getattr(handle, "use_budget", None)
    if use is None:
        raise EEBenchError(f"budget {budget} requested but the policy handle {type(handle).__name__} has no use_budget()")
    if mode == modes.DEFAULT_MODE:
        return use(budget)
    return use(budget, kv_synthesis=modes.kv_synthesis(mode), truncate=modes.truncate(mode))


# --- one episode ---------------------------------------------------------------------------------


def _queue_empty(policy: Any) -> bool:
    """Will this ``select_action`` call run the model? (lerobot policies keep an action queue.)"""
    queues = getattr(policy, "_queues", None)
    if isinstance(queues, dict) and "action" in queues:
        return len(queues["action"]) == 0
    queue = getattr(policy, "_action_queue", None)
    if queue is not None:
        return len(queue) == 0
    return True  # no queue: every call is an inference


def _step_success(info: dict) -> bool:
    # lerobot's MetaworldEnv sets info["is_success"] on every step; a SyncVectorEnv of one stacks it.
    import numpy as np

    final = info.get("final_info")
    if isinstance(final, dict) and "is_success" in final:
        return bool(np.asarray(final["is_success"]).reshape(-1)[0])
    return bool(np.asarray(info.get("is_success", [False])).reshape(-1)[0])


def run_episode(
    env: Any,
    handle: Any,
    *,
    seed: int,
    max_steps: int | None = None,
    record_frames: bool = False,
    record_actions: bool = False,
    seed_torch: bool = True,
    on_step: Callable[[int], None] | None = None,
    benchmark: str = BENCHMARK,
) -> dict:
    """One episode of lerobot-eval's rollout on a (single, unwrapped) lerobot env of ``benchmark``.

    ``env`` comes from the benchmark's ``env_for(ref, look, episode)``
    (:mod:`eebench.envs.registry`), which also fixes the episode's start state where the seed
    does not (LIBERO's init states).

    Returns ``{"success", "steps", "reward", "latencies_ms", "actions", "frames"}``.
    ``seed_torch`` calls lerobot's ``set_seed(seed)`` first, so the policy's flow-matching noise
    is reproducible per episode whatever the task order or process layout.
    """
    import gymnasium as gym
    import numpy as np
    import torch
    from lerobot.envs import preprocess_observation
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION
    from lerobot.utils.constants import ACTION
    from lerobot.utils.random_utils import set_seed

    spec = benchmark if isinstance(benchmark, Benchmark) else benchmark_spec(benchmark)
    policy = handle.policy
    env_pre, env_post = spec.processors(getattr(policy, "config", None))
    try:
        cuda = next(policy.parameters()).device.type == "cuda"
    except StopIteration:
        cuda = False
    vec = gym.vector.SyncVectorEnv([lambda: env])  # lerobot-eval drives a batch; the batch here is one
    limit = int(max_steps or spec.step_limit(env))

    policy.reset()
    if seed_torch:
        set_seed(seed)
    observation, _ = vec.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})
    first = spec.frame(observation)
    spec.check_frame(first, env.task)
    frames = [first.copy()] if record_frames else None
    actions, latencies = [], []
    success, reward, steps = False, 0.0, 0
    policy.eval()
    while steps < limit:
        batch = preprocess_observation(observation)
        batch["task"] = [env.task_description]
        batch = handle.preprocessor(env_pre(batch))
        runs_model = _queue_empty(policy)
        t0 = time.perf_counter()
        with torch.inference_mode():
            action = policy.select_action(batch)
        if cuda:
            torch.cuda.synchronize()
        if runs_model:
            latencies.append((time.perf_counter() - t0) * 1000.0)
        action = env_post({ACTION: handle.postprocessor(action)})[ACTION]
        action_np = action.to("cpu").numpy()
        observation, rew, terminated, truncated, info = vec.step(action_np)
        steps += 1
        reward += float(np.asarray(rew).reshape(-1)[0])
        success = success or _step_success(info)
        if record_actions:
            actions.append(action_np[0].astype(np.float32))
        if record_frames:
            frames.append(spec.frame(observation).copy())
        if on_step is not None:
            on_step(steps)
        if bool(terminated[0]) or bool(truncated[0]):
            break
    return {
        "success": success,
        "steps": steps,
        "reward": reward,
        "latencies_ms": latencies,
        "actions": np.stack(actions) if record_actions and actions else None,
        "frames": frames,
    }


# --- one task ------------------------------------------------------------------------------------


def run_task(
    policy: Any,
    task: str | Any,
    episodes: int,
    *,
    look: Look | None = None,
    start_seed: int = START_SEED,
    max_steps: int | None = None,
    budgets: Sequence[Any] | Mapping[str, Sequence[Any]] = (None,),
    budget_context: Callable[[Any, Any], AbstractContextManager] | None = None,
    videos_dir: str | Path | None = None,
    video_episodes: int = 0,
    record_actions: bool = False,
    keep_frames: bool = False,
    progress: Callable[[EpisodeResult], None] | None = None,
    skip: Collection[tuple] = (),
    benchmark: str = BENCHMARK,
) -> list[EpisodeResult]:
    """Run ``episodes`` episodes of one task for each budget; seeds ``start_seed + i``.

    ``benchmark`` names the benchmark (:func:`eebench.envs.registry.benchmark_spec`: metaworld,
    libero); ``task`` is a task spec of it naming one task, or one of its task refs. ``look``
    defaults to the benchmark's faithful look (Meta-World 480 px, LIBERO 256 px). Episode ``i``
    starts where lerobot-eval's would: seed ``start_seed + i`` and, on LIBERO, init state ``i``.

    ``policy`` is a handle (``.policy/.preprocessor/.postprocessor``) or a zero-argument factory
    returning one (e.g. :class:`PolicySpec`). Each budget's episodes run inside
    ``budget_context(handle, budget)`` (default: ``handle.use_budget(budget)``; ``None`` = as is).
    ``budgets`` may map task names to their own budgets (a per-task budget map).
    ``skip`` holds ``(task, (V, A, D) or None, episode)`` already done (resume); they are not run.
    The first ``video_episodes`` episodes per (task, budget) are saved as mp4 under ``videos_dir``.
    ``progress`` is called with each finished episode.
    """
    spec = benchmark_spec(benchmark)
    handle = policy() if callable(policy) and not hasattr(policy, "policy") else policy
    ref = spec.resolve_tasks(task)[0] if isinstance(task, str) else task
    if episodes < 1:
        raise EEBenchError(f"--episodes {episodes}: give at least 1")
    if max_steps is not None and max_steps < 1:
        raise EEBenchError(f"--max-steps {max_steps}: give at least 1")
    look = look if look is not None else spec.default_look()
    env = spec.env_for(ref, look, 0)
    limit = spec.step_limit(env)
    if limit != spec.episode_limit(ref.group, ref.name):  # the store keys episodes by the latter
        raise RuntimeError(f"{spec.title} {ref.name}: the env's step limit {limit} is not the registry's "
                           f"{spec.episode_limit(ref.group, ref.name)}; lerobot's limits moved, update eebench.envs")
    if max_steps is not None and max_steps > limit:
        raise EEBenchError(f"--max-steps {max_steps} exceeds {spec.title}'s episode limit {limit} for {ref.name}")
    fps = int(getattr(env, "metadata", {}).get("render_fps", VIDEO_FPS))
    ctx = budget_context or default_budget_context
    if isinstance(budgets, Mapping):
        budgets = budgets.get(ref.name, ())
    results: list[EpisodeResult] = []
    for budget in budgets:
        todo = [i for i in range(episodes) if (ref.name, _budget_tuple(budget), i) not in skip]
        if not todo:
            continue
        with ctx(handle, budget):
            for i in todo:
                seed = start_seed + i
                want_video = videos_dir is not None and i < video_episodes
                t0 = time.perf_counter()
                ep = run_episode(
                    spec.env_for(ref, look, i),
                    handle,
                    seed=seed,
                    max_steps=max_steps,
                    record_frames=want_video or keep_frames,
                    record_actions=record_actions,
                    benchmark=spec,
                )
                lat = ep["latencies_ms"]
                result = EpisodeResult(
                    task=ref.name,
                    group=ref.group,
                    episode=i,
                    seed=seed,
                    success=bool(ep["success"]),
                    steps=ep["steps"],
                    reward=ep["reward"],
                    latency_ms=statistics.median(lat) if lat else None,
                    render=str(look),
                    chunk_calls=len(lat),
                    wall_s=time.perf_counter() - t0,
                    budget=_budget_tuple(budget),
                    actions=ep["actions"],
                    frames=ep["frames"] if keep_frames else None,
                )
                if want_video:
                    result.video = str(write_mp4(_video_path(videos_dir, ref.name, result), ep["frames"], fps))
                results.append(result)
                if progress is not None:
                    progress(result)
    return results


def _video_path(videos_dir: str | Path, task: str, r: EpisodeResult) -> Path:
    b = "asis" if r.budget is None else "vad{}-{}-{}".format(*r.budget)
    return Path(videos_dir) / task / b / f"episode_{r.episode:03d}_seed{r.seed}.mp4"


def write_mp4(path: str | Path, frames: Sequence, fps: int = VIDEO_FPS) -> Path:
    """Write RGB frames as mp4: lerobot's ``write_video`` (PyAV, libx264) when PyAV is installed,
    else OpenCV's bundled ffmpeg (mp4v). (imageio has no ffmpeg plugin here.)"""
    import numpy as np

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if importlib.util.find_spec("av") is not None:
        from lerobot.utils.io_utils import write_video

        write_video(str(path), list(frames), fps)
        return path
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise EEBenchError(f"cannot write video {path}: OpenCV has no mp4 encoder; pip install av")
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(np.asarray(frame)[..., ::-1]))  # OpenCV wants BGR
    finally:
        writer.release()
    return path


# --- many tasks, W processes ---------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(threads: int, queue: Any) -> None:
    import torch

    torch.set_num_threads(threads)
    _WORKER["queue"] = queue


def _worker_task(policy: Any, ref: Any, kwargs: dict) -> list[EpisodeResult]:
    # One policy per worker process, built on first use and reused for its later tasks.
    key = repr(policy)
    if _WORKER.get("key") != key:
        _WORKER["handle"], _WORKER["key"] = policy(), key
    queue = _WORKER.get("queue")
    progress = (lambda r: queue.put(r.light())) if queue is not None else None
    results = run_task(_WORKER["handle"], ref, progress=progress, **kwargs)
    return [dataclasses.replace(r, frames=None) for r in results]  # frames are big; videos are on disk


def run_tasks(
    policy: Callable[[], Any] | Any,
    tasks: str | Iterable[Any],
    episodes: int,
    *,
    workers: int = 1,
    threads: int | None = None,
    progress: Callable[[EpisodeResult], None] | None = None,
    benchmark: str = BENCHMARK,
    **task_kwargs: Any,
) -> list[EpisodeResult]:
    """Run :func:`run_task` for every task in ``tasks`` (a ``--tasks`` spec of ``benchmark`` or its task refs).

    ``workers=1`` runs here (``policy`` may be a live handle). ``workers>1`` starts W spawned
    processes, each rebuilding the policy once from ``policy``, which must then be a picklable
    factory (:class:`PolicySpec`; so must ``budget_context`` be, e.g. a module-level function).
    Each worker uses ``threads`` torch threads (default: CPU cores // W). Results come back in
    task order; ``progress`` sees each episode as it finishes. Other keywords go to run_task.
    """
    refs = benchmark_spec(benchmark).resolve_tasks(tasks) if isinstance(tasks, str) else list(tasks)
    task_kwargs["benchmark"] = benchmark
    if workers < 1:
        raise EEBenchError(f"--workers {workers}: give at least 1")
    workers = min(workers, len(refs))
    if workers == 1:
        handle = policy() if callable(policy) and not hasattr(policy, "policy") else policy
        out: list[EpisodeResult] = []
        for ref in refs:
            out += run_task(handle, ref, episodes, progress=progress, **task_kwargs)
        return out
    if hasattr(policy, "policy"):
        raise EEBenchError("workers > 1 needs a picklable policy factory (PolicySpec), not a live policy")
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor

    # spawn, not fork: a forked child would inherit torch threads and a GL context it cannot use.
    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    events = manager.Queue()
    n_threads = threads or max(1, (os.cpu_count() or 1) // workers)
    try:
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(n_threads, events)) as pool:
            futures = [pool.submit(_worker_task, policy, ref, dict(task_kwargs, episodes=episodes)) for ref in refs]
            pending = set(futures)
            while pending:
                try:
                    event = events.get(timeout=0.2)
                    if progress is not None:
                        progress(event)
                except queue_mod.Empty:
                    pass
                pending = {f for f in pending if not f.done()}
                for f in futures:
                    if f.done() and f.exception() is not None:
                        for g in futures:
                            g.cancel()
                        raise f.exception()
            while True:  # events that arrived after the last future finished
                try:
                    event = events.get_nowait()
                except queue_mod.Empty:
                    break
                if progress is not None:
                    progress(event)
            return [r for f in futures for r in f.result()]
    finally:
        manager.shutdown()
