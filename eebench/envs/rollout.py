"""Closed-loop episodes with lerobot-eval's protocol, one record per episode.

The loop is lerobot-eval's ``rollout`` over a gymnasium vector env of ``batch_size`` envs
(lerobot-eval's ``eval.batch_size``; default 1), built from lerobot's own parts:
``preprocess_observation`` -> task sentences -> env preprocessor -> policy preprocessor -> the
policy's action (one call per step for the whole batch, under ``torch.inference_mode``) ->
policy postprocessor -> env postprocessor -> ``env.step``. Protocol (as ``eval_policy``): episode
``i`` of a task is seeded ``1000 + i`` (and, on LIBERO, starts from init state ``i``);
``policy.reset()`` before each batch; an episode ends at its first success (lerobot's Meta-World
and LIBERO envs terminate on success) or at the step limit (Meta-World 500, LIBERO's per-suite
limit, or ``max_steps``); success = any step succeeded; reward = sum over the steps taken.

Noise: a flow-matching policy's noise for episode ``i`` comes from a generator seeded by that
episode's seed (:class:`EpisodeNoise`, passed as ``predict_action_chunk(batch, noise=...)``), so
an episode's outcome does not depend on the batch, the worker, the shard or what ran before it.
(lerobot-eval draws it from the global stream after one ``set_seed``; per episode the two differ,
in distribution they agree: ``benchmarks/noise_parity.py``.) The tests check the loop against
lerobot's own ``rollout``/``eval_policy`` driven with the same per-episode noise
(:func:`lerobot_sampling_noise`), action by action, on both benchmarks, and batch 4 against batch 1.

Several Meta-World envs in one process (a batch) each make their own GL context current before
they render (:mod:`eebench.envs.metaworld`); each batch slot is its own cached env.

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

Four episodes per vector env (the same rows as one at a time):

    >>> results = run_task(PolicySpec("smolvla-tiny"), "reach", 8, batch_size=4, look=Look("fast", 64), max_steps=30)  # doctest: +SKIP

Latency: ``latency_ms`` is the median wall time of the calls that ran the model (one action-chunk
inference each, for the whole batch the episode ran in), with CUDA synchronised before the clock
stops.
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


class EpisodeNoise:
    """The flow-matching noise of a batch of episodes: row ``j`` comes from a generator seeded by
    episode ``j``'s seed, so an episode's noise (and its outcome) does not depend on which other
    episodes share its batch, on the worker or backend that runs it, or on anything run before.

        >>> noise = EpisodeNoise([1000, 1001], (2, 3))
        >>> alone = EpisodeNoise([1001], (2, 3))
        >>> import torch; torch.equal(noise.draw()[1], alone.draw()[0])
        True
    """

    def __init__(self, seeds: Sequence[int], shape: Sequence[int], device: Any = "cpu"):
        import torch

        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        self.shape, self.device = tuple(shape), device

    @classmethod
    def for_policy(cls, policy: Any, seeds: Sequence[int]) -> EpisodeNoise | None:
        """Noise shaped (chunk_size, max_action_dim) for a lerobot flow-matching policy; None for
        any other policy (it samples, or does not, on its own)."""
        cfg = getattr(policy, "config", None)
        if not (hasattr(cfg, "chunk_size") and hasattr(cfg, "max_action_dim")):
            return None
        try:
            device = next(policy.parameters()).device
        except (StopIteration, AttributeError):
            device = "cpu"
        return cls(seeds, (cfg.chunk_size, cfg.max_action_dim), device)

    def draw(self) -> Any:
        """The next (batch, *shape) float32 noise: one draw from each episode's generator."""
        import torch

        rows = [torch.randn(self.shape, generator=g, dtype=torch.float32) for g in self.generators]
        return torch.stack(rows).to(self.device)


@contextlib.contextmanager
def lerobot_sampling_noise(policy: Any, noise: EpisodeNoise):
    """Make a stock lerobot policy's own sampling (``policy.model.sample_noise``) draw from
    ``noise``, so lerobot's ``rollout``/``eval_policy`` can be compared episode by episode with
    eebench's rollout on the same per-episode noise (parity tests and benchmarks)."""
    model = policy.model
    model.sample_noise = lambda shape, device: noise.draw().to(device)
    try:
        yield policy
    finally:
        del model.sample_noise


class _ChunkedActions:
    """lerobot's ``select_action`` for a flow-matching policy, with the noise passed in: run
    ``predict_action_chunk(batch, noise=...)`` when the queue is empty and hand out its first
    ``n_action_steps`` actions one step at a time (what smolvla's and pi0.5's ``select_action``
    do; pi0.5's takes no ``noise``). Policies without that interface use their own ``select_action``."""

    def __init__(self, policy: Any, noise: EpisodeNoise | None):
        from collections import deque

        self.policy, self.noise, self.queue = policy, noise, deque()
        self.chunked = noise is not None and hasattr(policy, "predict_action_chunk")

    def runs_model(self) -> bool:
        return len(self.queue) == 0 if self.chunked else _queue_empty(self.policy)

    def __call__(self, batch: dict) -> Any:
        if not self.chunked:
            return self.policy.select_action(batch)
        if not self.queue:
            chunk = self.policy.predict_action_chunk(batch, noise=self.noise.draw())
            self.queue.extend(chunk[:, : self.policy.config.n_action_steps].transpose(0, 1))
        return self.queue.popleft()


def _row(observation: Any, j: int) -> Any:
    """Sub-env ``j``'s part of a vector-env observation, still shaped as a batch of one."""
    if isinstance(observation, Mapping):
        return {k: _row(v, j) for k, v in observation.items()}
    return observation[j : j + 1]


def _step_successes(info: dict, n: int) -> list[bool]:
    # lerobot-eval's reading of a vector env's info: final_info["is_success"] where an env
    # finished this step (gymnasium's SAME_STEP autoreset), else info["is_success"].
    import numpy as np

    final = info.get("final_info")
    if isinstance(final, dict) and "is_success" in final:
        return [bool(x) for x in np.asarray(final["is_success"]).reshape(-1)]
    if "is_success" in info:
        return [bool(x) for x in np.asarray(info["is_success"]).reshape(-1)]
    return [False] * n


def run_episodes(
    envs: Sequence[Any],
    handle: Any,
    *,
    seeds: Sequence[int],
    max_steps: int | None = None,
    record_frames: bool | Sequence[bool] = False,
    record_actions: bool = False,
    on_step: Callable[[int], None] | None = None,
    benchmark: str = BENCHMARK,
) -> list[dict]:
    """Episodes ``seeds`` stepped together through one gymnasium vector env, as lerobot-eval's
    ``rollout`` steps ``eval.batch_size`` of them: one policy call per step for the whole batch.

    ``envs`` are distinct single lerobot envs of one task of ``benchmark`` (from its
    ``env_for(ref, look, episode, slot=j)``), each set to its episode's start state. Each is wrapped
    in lerobot's ``FreezeAfterEpisodeEnd``, so an episode that ended stops costing simulator time
    while the others run on. An episode's steps, reward and success stop at its own first
    termination (lerobot-eval's done mask); the policy's noise comes from :class:`EpisodeNoise`.

    Returns one ``{"success", "steps", "reward", "latencies_ms", "actions", "frames"}`` per seed;
    ``latencies_ms`` are the batch's chunk inferences while that episode ran.
    """
    import gymnasium as gym
    import numpy as np
    import torch
    from lerobot.envs import preprocess_observation
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION, FreezeAfterEpisodeEnd
    from lerobot.utils.constants import ACTION

    spec = benchmark if isinstance(benchmark, Benchmark) else benchmark_spec(benchmark)
    n = len(envs)
    if len(seeds) != n:
        raise ValueError(f"{n} envs but {len(seeds)} seeds")
    frames_for = [bool(record_frames)] * n if isinstance(record_frames, bool) else [bool(x) for x in record_frames]
    policy = handle.policy
    env_pre, env_post = spec.processors(getattr(policy, "config", None))
    try:
        cuda = next(policy.parameters()).device.type == "cuda"
    except (StopIteration, AttributeError):
        cuda = False
    vec = gym.vector.SyncVectorEnv([lambda env=env: FreezeAfterEpisodeEnd(env) for env in envs])
    limit = int(max_steps or spec.step_limit(envs[0]))
    descriptions = [env.task_description for env in envs]

    policy.reset()
    act = _ChunkedActions(policy, EpisodeNoise.for_policy(policy, seeds))
    observation, _ = vec.reset(seed=[int(s) for s in seeds], options={NEW_ROLLOUT_OPTION: True})
    frames: list[list | None] = [None] * n
    for j in range(n):
        first = spec.frame(_row(observation, j))
        spec.check_frame(first, envs[j].task)
        if frames_for[j]:
            frames[j] = [first.copy()]
    actions: list[list] = [[] for _ in range(n)]
    latencies: list[tuple[int, float]] = []  # (step, ms) of each chunk inference
    success, reward, steps = [False] * n, [0.0] * n, [0] * n
    done = np.zeros(n, dtype=bool)
    policy.eval()
    step = 0
    while not done.all() and step < limit:
        batch = preprocess_observation(observation)
        batch["task"] = list(descriptions)
        batch = handle.preprocessor(env_pre(batch))
        runs_model = act.runs_model()
        t0 = time.perf_counter()
        with torch.inference_mode():
            action = act(batch)
        if cuda:
            torch.cuda.synchronize()
        if runs_model:
            latencies.append((step, (time.perf_counter() - t0) * 1000.0))
        action = env_post({ACTION: handle.postprocessor(action)})[ACTION]
        action_np = action.to("cpu").numpy()
        observation, rew, terminated, truncated, info = vec.step(action_np)
        step += 1
        ok = _step_successes(info, n)
        ended = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        for j in np.flatnonzero(~done):
            steps[j] = step
            reward[j] += float(np.asarray(rew).reshape(-1)[j])
            success[j] = success[j] or ok[j]
            if record_actions:
                actions[j].append(action_np[j].astype(np.float32))
            if frames_for[j]:
                frames[j].append(spec.frame(_row(observation, j)).copy())
        done |= ended
        if on_step is not None:
            on_step(step)
    return [
        {
            "success": success[j],
            "steps": steps[j],
            "reward": reward[j],
            "latencies_ms": [ms for s, ms in latencies if s < steps[j]],  # inferences while it ran
            "actions": np.stack(actions[j]) if record_actions and actions[j] else None,
            "frames": frames[j],
        }
        for j in range(n)
    ]


def run_episode(env: Any, handle: Any, *, seed: int, **kwargs: Any) -> dict:
    """One episode of lerobot-eval's rollout: :func:`run_episodes` with a batch of one env."""
    record_frames = kwargs.pop("record_frames", False)
    return run_episodes([env], handle, seeds=[seed], record_frames=[record_frames], **kwargs)[0]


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
    batch_size: int = 1,
    episode_ids: Collection[int] | None = None,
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
    ``batch_size`` episodes of a budget step together through one vector env
    (:func:`run_episodes`, lerobot-eval's ``eval.batch_size``); the rows are the same at any size.
    ``episode_ids`` runs only those episode indices (a sweep unit's block) instead of ``range(episodes)``;
    ``wall_s`` is the block's wall time shared evenly by its episodes.
    """
    spec = benchmark_spec(benchmark)
    handle = policy() if callable(policy) and not hasattr(policy, "policy") else policy
    ref = spec.resolve_tasks(task)[0] if isinstance(task, str) else task
    if episodes < 1:
        raise EEBenchError(f"--episodes {episodes}: give at least 1")
    if max_steps is not None and max_steps < 1:
        raise EEBenchError(f"--max-steps {max_steps}: give at least 1")
    if batch_size < 1:
        raise EEBenchError(f"--batch-size {batch_size}: give at least 1")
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
    wanted = range(episodes) if episode_ids is None else sorted(set(episode_ids))
    for budget in budgets:
        todo = [i for i in wanted if (ref.name, _budget_tuple(budget), i) not in skip]
        if not todo:
            continue
        with ctx(handle, budget):
            # Blocks of batch_size episodes in episode order; an episode's outcome depends only on
            # its own seed (EpisodeNoise), so how the episodes are blocked changes nothing stored.
            for block in (todo[k : k + batch_size] for k in range(0, len(todo), batch_size)):
                want_video = [videos_dir is not None and i < video_episodes for i in block]
                t0 = time.perf_counter()
                eps = run_episodes(
                    [spec.env_for(ref, look, i, slot=j) for j, i in enumerate(block)],
                    handle,
                    seeds=[start_seed + i for i in block],
                    max_steps=max_steps,
                    record_frames=[w or keep_frames for w in want_video],
                    record_actions=record_actions,
                    benchmark=spec,
                )
                wall = (time.perf_counter() - t0) / len(block)
                for i, ep, video in zip(block, eps, want_video, strict=True):
                    lat = ep["latencies_ms"]
                    result = EpisodeResult(
                        task=ref.name,
                        group=ref.group,
                        episode=i,
                        seed=start_seed + i,
                        success=bool(ep["success"]),
                        steps=ep["steps"],
                        reward=ep["reward"],
                        latency_ms=statistics.median(lat) if lat else None,
                        render=str(look),
                        chunk_calls=len(lat),
                        wall_s=wall,
                        budget=_budget_tuple(budget),
                        actions=ep["actions"],
                        frames=ep["frames"] if keep_frames else None,
                    )
                    if video:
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
