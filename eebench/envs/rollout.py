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
an episode's noise does not depend on the batch, the worker, the shard or what ran before it, and
the same blocks of episodes give the same rows bit for bit. Another batch size (or torch thread
count) changes an action only by a matmul's round-off (~1e-7), but over a long contact-rich
episode that can move it onto another trajectory: on the testbed's 300-step episodes, batch 10
and batch 1 agree in most episodes' success, not in every step count and reward
(``benchmarks/controller_batch.py`` counts them).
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
(a :class:`~eebench.policies.load.LoadedPolicy`). A budget is applied by the handle itself:
each budget's episodes run inside ``handle.use_budget(budget, mode=mode)`` (an
:class:`~eebench.policies.exited.ExitedPolicy`'s), so the policy's ordinary ``select_action``
runs at that budget in that run mode; budget ``None`` runs the policy as it is. (The examples
are skipped as doctests: they roll out in the simulators; tests/test_envs_rollout*.py run them.)

    >>> from eebench.envs.metaworld import Look
    >>> from eebench.envs.rollout import run_task
    >>> from eebench.policies.load import load_policy
    >>> policy = load_policy("smolvla-tiny")
    >>> results = run_task(policy, "reach", episodes=2, look=Look("fast", 64), max_steps=30)  # doctest: +SKIP
    >>> [(r.seed, r.steps, r.success) for r in results]                                      # doctest: +SKIP
    [(1000, 30, False), (1001, 30, False)]

LIBERO (the libero extra), episodes 0 and 1 of task 0 of libero_spatial at init states 0 and 1:

    >>> from eebench.envs.libero import look
    >>> results = run_task(load_policy("smolvla-libero-tiny"), "libero_spatial:0", 2, look=look("fast"),
    ...                    max_steps=10, benchmark="libero")  # doctest: +SKIP
    >>> [(r.group, r.seed, r.steps) for r in results]         # doctest: +SKIP
    [('libero_spatial', 1000, 10), ('libero_spatial', 1001, 10)]

Four episodes per vector env (the same rows as one at a time), at a budget in a run mode:

    >>> from eebench import Budget
    >>> from eebench.policies.exited import ExitedPolicy
    >>> results = run_task(ExitedPolicy.load("smolvla-tiny"), "reach", 8, batch_size=4, budgets=[Budget(4, 6, 3)],
    ...                    mode="truncate", look=Look("fast", 64), max_steps=30)  # doctest: +SKIP

Many tasks, budgets and worker processes (or Ray actors) are the episode pipeline's business:
:mod:`eebench.episodes` and its backends (:mod:`eebench.backends`).

Latency: ``latency_ms`` is the median wall time of the calls that ran the model (one action-chunk
inference each, for the whole batch the episode ran in), with CUDA synchronised before the clock
stops.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import statistics
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eebench.budget import Budget
from eebench.envs.look import Look
from eebench.envs.metaworld import BENCHMARK
from eebench.envs.registry import Benchmark, benchmark_spec
from eebench.errors import EEBenchError
from eebench.execution import Execution
from eebench.mode import DEFAULT_MODE, Mode

HOLD = None  # eebench.envs.realtime.HOLD: a step with no action, the benchmark's hold action runs

START_SEED = 1000  # lerobot-eval's default `--seed`; episode i of every task uses START_SEED + i
VIDEO_FPS = 80  # lerobot's MetaworldEnv and LiberoEnv metadata["render_fps"], when an env has none


# --- records -------------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    """One evaluated episode. ``render`` is the look label (``fast@64``, ``faithful@480``).

    ``budget`` is the budget the handle ran, or None for the policy as it is.
    ``latency_ms`` is the median per action-chunk inference (None if the model never ran).
    ``report`` is what the handle reported about the episode beyond the rollout's own measures
    (a controller's chunks and budgets: ``ControlledHandle.episode_reports()``); the rollout only
    carries it.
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
    budget: Budget | None = None
    video: str | None = None
    report: dict | None = None
    actions: Any = field(default=None, repr=False, compare=False)  # (steps, action_dim) float32 when recorded
    frames: list | None = field(default=None, repr=False, compare=False)  # HxWx3 uint8 per observation

    def row(self, policy: str, exits_id: str | None = None, benchmark: str = BENCHMARK) -> dict:
        """The results-store row: policy, exits_id, benchmark, group, task, V, A, D, episode, seed,
        success, steps, reward, latency_ms, render."""
        V, A, D = self.budget.as_list() if self.budget is not None else (None, None, None)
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
        """A copy without frames (cheap to send between processes; actions, when recorded, are small)."""
        return dataclasses.replace(self, frames=None)


def at_budget(handle: Any, budget: Budget | None, mode: Mode = DEFAULT_MODE) -> AbstractContextManager:
    """``handle.use_budget(budget, mode=mode)``; budget None: the policy as it is."""
    if budget is None:
        return contextlib.nullcontext()
    use = getattr(handle, "use_budget", None)
    if use is None:
        raise EEBenchError(
            f"budget {budget} requested but the policy handle {type(handle).__name__} has no use_budget()"
        )
    return use(budget, mode=mode)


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

    def draw(self, rows: Sequence[int] | None = None) -> Any:
        """The next (batch, *shape) float32 noise: one draw from each episode's generator (of the
        episodes ``rows`` only: the others, ended, draw nothing)."""
        import torch

        generators = self.generators if rows is None else [self.generators[j] for j in rows]
        draws = [torch.randn(self.shape, generator=g, dtype=torch.float32) for g in generators]
        return torch.stack(draws).to(self.device)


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

    def __call__(self, batch: dict, rows: Sequence[int] | None = None, n: int | None = None) -> Any:
        """The next action of every episode; when the model runs, ``batch`` holds the rows ``rows``
        of the ``n`` episodes (the running ones), and the others' actions are zeros."""
        if not self.chunked:
            return self.policy.select_action(batch)
        if not self.queue:
            chunk = self.policy.predict_action_chunk(batch, noise=self.noise.draw(rows))
            chunk = chunk[:, : self.policy.config.n_action_steps]
            if rows is not None and len(rows) != n:
                whole = chunk.new_zeros((n, *chunk.shape[1:]))
                whole[list(rows)] = chunk
                chunk = whole
            self.queue.extend(chunk.transpose(0, 1))
        return self.queue.popleft()


@dataclass(frozen=True)
class RealtimeSpec:
    """A unit's execution under ``async``/``rtc`` as the rollout needs it: every chunk's delay
    ``delay`` (control steps) after the first, and whether lerobot's guidance is on (``rtc``, with
    ``max_guidance_weight`` ``guidance_weight``: the budget's D)."""

    delay: int
    rtc: bool = False
    guidance_weight: float = 10.0


def _actions(policy: Any, noise: EpisodeNoise | None, realtime: RealtimeSpec | None):
    """The rollout's action source: the synchronous queue, or :class:`~eebench.envs.realtime.RealtimeActions`."""
    if realtime is None:
        return _ChunkedActions(policy, noise)
    if noise is None or not hasattr(policy, "predict_action_chunk"):
        raise EEBenchError(f"--execution async/rtc needs a flow-matching chunk policy (SmolVLA, pi0, pi0.5), "
                           f"not {type(policy).__name__}")
    from eebench.envs.realtime import RealtimeActions

    return RealtimeActions(policy, noise, realtime.delay, rtc=realtime.rtc)


def _guidance(policy: Any, realtime: RealtimeSpec | None) -> AbstractContextManager:
    if realtime is None or not realtime.rtc:
        return contextlib.nullcontext()
    from eebench.envs.realtime import realtime_chunking

    return realtime_chunking(policy, realtime.guidance_weight, int(policy.config.n_action_steps))


def _row(observation: Any, j: int) -> Any:
    """Sub-env ``j``'s part of a vector-env observation, still shaped as a batch of one."""
    return _rows(observation, slice(j, j + 1))


def _rows(observation: Any, rows: Any) -> Any:
    """The sub-envs ``rows`` (a slice or index list) of a vector-env observation, as a batch."""
    if isinstance(observation, Mapping):
        return {k: _rows(v, rows) for k, v in observation.items()}
    return observation[rows]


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
    realtime: RealtimeSpec | None = None,
) -> list[dict]:
    """Episodes ``seeds`` stepped together through one gymnasium vector env, as lerobot-eval's
    ``rollout`` steps ``eval.batch_size`` of them: one policy call per step for the whole batch.

    ``envs`` are distinct single lerobot envs of one task of ``benchmark`` (from its
    ``env_for(ref, look, episode, slot=j)``), each set to its episode's start state. Each is wrapped
    in lerobot's ``FreezeAfterEpisodeEnd``, so an episode that ended stops costing simulator time
    while the others run on, and a chunked policy (lerobot's flow-matching ones, a controller's
    handle) runs only the running episodes' rows (lerobot-eval runs every row to the end). An
    episode's steps, reward and success stop at its own first termination (lerobot-eval's done
    mask); the policy's noise comes from :class:`EpisodeNoise`.

    Returns one ``{"success", "steps", "reward", "latencies_ms", "actions", "frames", "report"}`` per
    seed; ``latencies_ms`` are the batch's chunk inferences while that episode ran; ``report`` is
    what the handle reports of each episode (``handle.episode_reports()``: a controller's budgets),
    None for a handle that reports nothing. A handle with ``end_episode(j)`` is told when row
    ``j``'s episode ends (the batch runs on; a controller stops choosing and counting for it).

    ``realtime``: the world moves during inference (:mod:`eebench.envs.realtime`: each chunk after
    the first is ``realtime.delay`` steps late, the robot executing the previous chunk's next
    actions meanwhile; ``realtime.rtc``: with lerobot's real-time chunking guidance); each
    episode's ``report`` then holds its ``chunk_delays`` and ``stale_chunks``. None: ``sync``.
    """
    import gymnasium as gym
    from lerobot.envs.utils import FreezeAfterEpisodeEnd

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

    policy.reset()
    act = _actions(policy, EpisodeNoise.for_policy(policy, seeds), realtime)
    # Envs that can skip rendering (Meta-World's ``render_next``) render only the observations the
    # policy reads: those of the steps where it runs the model (and every one of a recorded episode).
    lazy = [act.chunked and hasattr(env, "render_next") and not frames_for[j] for j, env in enumerate(envs)]
    try:
        with _guidance(policy, realtime):
            return _step_episodes(vec, envs, handle, act, spec, env_pre, env_post, seeds, limit, lazy, frames_for,
                                  record_actions, on_step, cuda)
    finally:
        for env in envs:
            if hasattr(env, "render_next"):
                env.render_next = True  # the env may be reused (cached) by code that reads every frame


def _step_episodes(vec, envs, handle, act, spec, env_pre, env_post, seeds, limit, lazy, frames_for, record_actions,
                   on_step, cuda) -> list[dict]:
    import numpy as np
    import torch
    from lerobot.envs import preprocess_observation
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION
    from lerobot.utils.constants import ACTION

    policy, n = handle.policy, len(envs)
    end_episode = getattr(handle, "end_episode", None)  # told when a row's episode ends (a controller's handle)
    descriptions = [env.task_description for env in envs]
    for env in envs:
        if hasattr(env, "render_next"):
            env.render_next = True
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
    # lerobot's real-time chunking guidance differentiates: it cannot run under inference_mode
    grad_mode = torch.no_grad if getattr(act, "needs_grad", False) else torch.inference_mode
    last_action = None  # what the robot executed last (a hold action keeps its absolute channels)
    step = 0
    while not done.all() and step < limit:
        runs_model = act.runs_model()
        rows = None
        if runs_model or not act.chunked:
            stale = [envs[j].task for j in range(n) if lazy[j] and not done[j] and envs[j].stale]
            if runs_model and stale:  # never: the model reads only what was rendered for it
                raise RuntimeError(f"the policy would read an unrendered frame of {stale} at step {step}")
            # A chunked policy runs only the episodes still running: an ended one's env is frozen
            # and ignores its actions, so computing its rows would be wasted work.
            rows = [int(j) for j in np.flatnonzero(~done)] if act.chunked else list(range(n))
            seen = observation if len(rows) == n else _rows(observation, rows)
            batch = preprocess_observation(seen)
            batch["task"] = [descriptions[j] for j in rows]
            batch = handle.preprocessor(env_pre(batch))
        else:  # the action comes from the queue: the observation is not read
            batch = None
        t0 = time.perf_counter()
        with grad_mode():
            action = act(batch, rows, n)
        if cuda:
            torch.cuda.synchronize()
        if runs_model:
            latencies.append((step, (time.perf_counter() - t0) * 1000.0))
        if action is HOLD:  # async: the previous chunk ran out while this one is computed
            action_np = spec.hold_action(last_action)
        else:
            action = env_post({ACTION: handle.postprocessor(action)})[ACTION]
            action_np = action.to("cpu").numpy()
        last_action = action_np
        reads_next = act.runs_model()  # whether the next step runs the model on the observation this one returns
        for env, skip in zip(envs, lazy):
            if skip:
                env.render_next = reads_next
        observation, rew, terminated, truncated, info = vec.step(action_np)
        step += 1
        ok = _step_successes(info, n)
        ended = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        if end_episode is not None:
            for j in np.flatnonzero(ended & ~done):
                end_episode(int(j))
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
    reports = handle.episode_reports() if hasattr(handle, "episode_reports") else [None] * n
    if hasattr(act, "report"):  # the chunks' delays
        reports = [{**(reports[j] or {}), **act.report(steps[j])} for j in range(n)]
    return [
        {
            "success": success[j],
            "steps": steps[j],
            "reward": reward[j],
            "latencies_ms": [ms for s, ms in latencies if s < steps[j]],  # inferences while it ran
            "actions": np.stack(actions[j]) if record_actions and actions[j] else None,
            "frames": frames[j],
            "report": reports[j],
        }
        for j in range(n)
    ]


# --- one task ------------------------------------------------------------------------------------


def run_task(
    handle: Any,
    task: str | Any,
    episodes: int,
    *,
    look: Look | None = None,
    start_seed: int = START_SEED,
    max_steps: int | None = None,
    budgets: Sequence[Budget | None] = (None,),
    mode: Mode = DEFAULT_MODE,
    videos_dir: str | Path | None = None,
    video_episodes: int = 0,
    record_actions: bool = False,
    keep_frames: bool = False,
    progress: Callable[[EpisodeResult], None] | None = None,
    benchmark: str = BENCHMARK,
    batch_size: int = 1,
    episode_ids: Collection[int] | None = None,
    execution: Execution | None = None,
) -> list[EpisodeResult]:
    """Run ``episodes`` episodes of one task for each budget; seeds ``start_seed + i``.

    ``benchmark`` names the benchmark (:func:`eebench.envs.registry.benchmark_spec`: metaworld,
    libero); ``task`` is a task spec of it naming one task, or one of its task refs. ``look``
    defaults to the benchmark's faithful look (Meta-World 480 px, LIBERO 256 px). Episode ``i``
    starts where lerobot-eval's would: seed ``start_seed + i`` and, on LIBERO, init state ``i``.

    ``handle`` is a policy handle (``.policy/.preprocessor/.postprocessor``). Each budget's episodes run
    inside ``handle.use_budget(budget, mode=mode)`` (:func:`at_budget`; ``None`` = as is).
    The first ``video_episodes`` episodes per (task, budget) are saved as mp4 under ``videos_dir``.
    ``progress`` is called with each finished episode.
    ``batch_size`` episodes of a budget step together through one vector env
    (:func:`run_episodes`, lerobot-eval's ``eval.batch_size``); the rows agree at any size up to
    round-off (see the module docstring).
    ``episode_ids`` runs only those episode indices (a sweep unit's block) instead of ``range(episodes)``;
    ``wall_s`` is the block's wall time shared evenly by its episodes.
    ``execution`` (:class:`~eebench.execution.Execution`; None: ``sync``): under ``async``/``rtc``
    each budget's chunks after the first are ``execution.delay(budget)`` control steps late
    (:mod:`eebench.envs.realtime`); each result's ``report`` holds its chunks' delays.
    """
    spec = benchmark_spec(benchmark)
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
        raise EEBenchError(f"--max-steps {max_steps} exceeds {spec.title}'s episode limit {limit} for {ref.name}: "
                           f"give at most {limit}, or leave --max-steps out")
    fps = int(getattr(env, "metadata", {}).get("render_fps", VIDEO_FPS))
    results: list[EpisodeResult] = []
    todo = list(range(episodes)) if episode_ids is None else sorted(set(episode_ids))
    for budget in budgets:
        with at_budget(handle, budget, mode):
            # Blocks of batch_size episodes in episode order; an episode's outcome depends only on
            # its own seed (EpisodeNoise), so how the episodes are blocked changes no more than round-off.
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
                    realtime=realtime_spec(execution, budget, handle),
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
                        budget=budget,
                        actions=ep["actions"],
                        frames=ep["frames"] if keep_frames else None,
                        report=ep["report"],
                    )
                    if video:
                        result.video = str(write_mp4(_video_path(videos_dir, ref.name, result), ep["frames"], fps))
                    results.append(result)
                    if progress is not None:
                        progress(result)
    return results


def realtime_spec(execution: Execution | None, budget: Budget | None, handle: Any) -> RealtimeSpec | None:
    """What the rollout needs of ``execution`` at ``budget`` (None under ``sync``): the delay and,
    under ``rtc``, the guidance weight (the budget's D; the policy's own D for budget None)."""
    if execution is None or not execution.realtime:
        return None
    if budget is None:
        full = getattr(handle, "full_budget", None)
        if full is None:
            raise EEBenchError("--execution async/rtc needs a budget to price its chunks: run the policy through "
                               "ExitedPolicy (its full budget), or give a budget")
        budget = full
    return RealtimeSpec(execution.delay(budget), rtc=execution.rtc, guidance_weight=float(budget.D))


def _video_path(videos_dir: str | Path, task: str, r: EpisodeResult) -> Path:
    b = "asis" if r.budget is None else "vad{}-{}-{}".format(*r.budget.as_list())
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
