"""Where episodes run: this process, local worker processes, or a Ray cluster.

Every producer of episodes (``eval``, ``eval --controller``, ``sweep``; :mod:`eebench.episodes`)
cuts its work into :class:`Unit` s (one task, one budget or controller, one run mode, a block of
episode indices) and hands them, with the :class:`UnitJob` they share (the :class:`PolicyRecipe`
each worker rebuilds its policy from, the benchmark, the look, seeds and limits), to a backend.
Every backend calls ``on_episode(unit, result)`` in the driver process for each finished
episode: the driver is the only writer to the results store and draws the one progress view.
Rows do not depend on the backend: each episode's outcome depends on its own seed only.

    >>> from eebench.backends import BACKENDS, Unit, make_backend
    >>> sorted(BACKENDS)
    ['local', 'ray']
    >>> make_backend("rey")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: unknown sweep backend 'rey' (did you mean 'ray'?); choose from: local, ray
    >>> from eebench import Budget
    >>> Unit("reach-v3", Budget(8, 8, 10), "exits", (0, 1, 2)).without([1]).label
    'reach-v3 (8,8,10) exits ep 0-2'

Local (:class:`LocalBackend`): ``workers=1`` runs every unit here on one loaded policy;
``workers>1`` spawns processes that each rebuild the policy once and report every episode as it
ends; ``keep_workers`` keeps those processes, their loaded policy and their envs, for the backend's
next runs (``testbed build`` makes about ten evaluation calls on one pool). Ray (the ``ray``
extra): long-lived actors each load the policy once and take units one at a time; a unit whose
actor dies goes back in the queue for another actor (a replacement actor is started), up to
``max_retries`` times. ``address=None`` starts a local instance;
``"auto"`` or ``"HOST:PORT"`` joins a running cluster (``ray start --head`` on the head node).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from eebench.budget import Budget
from eebench.errors import EEBenchError, unknown
from eebench.execution import Execution
from eebench.mode import Mode
from eebench.store import STATIC_CONTROLLER

OnEpisode = Callable[["Unit", Any], None]

# Environment a Ray worker needs to behave as this process does (offscreen GL, offline hub). A
# MUJOCO_GL this process lacks is left to each worker: its env module picks egl there when that
# machine has no display (eebench.envs.gl).
_WORKER_ENV = ("MUJOCO_GL", "HF_HUB_OFFLINE", "HF_HOME", "HF_LEROBOT_HOME", "PYOPENGL_PLATFORM")
# On a local instance the workers also see this process's checkout and thread settings.
_LOCAL_WORKER_ENV = ("PYTHONPATH", "OMP_NUM_THREADS")


# --- what a worker runs -----------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyRecipe:
    """The picklable recipe every worker rebuilds the exit-enabled policy from, once:
    ``PolicyRecipe(...)()`` is an :class:`~eebench.policies.exited.ExitedPolicy`.

        >>> PolicyRecipe("smolvla-tiny", rename_map=(("observation.image", "observation.images.image"),)).source
        'smolvla-tiny'
    """

    source: str
    """What :meth:`ExitedPolicy.load` takes: a preset, a checkpoint directory or a hub id."""
    device: str = "cpu"
    """Device the policy runs on."""
    exits: str | None = None
    """An exits checkpoint directory; None: fresh (untrained) exits."""
    vlm_exits: tuple[int, ...] | None = None
    """Depths of fresh VLM exits (without ``exits``); None: the policy's own."""
    expert_exits: tuple[int, ...] | None = None
    """Depths of fresh expert exits (without ``exits``); None: the policy's own."""
    rename_map: tuple[tuple[str, str], ...] = ()
    """Observation key -> policy key pairs for the preprocessor (lerobot-eval's ``rename_map``)."""

    def __call__(self, meta: bool = False):
        """The policy; ``meta``: depths and exits only, no weights (planning in the driver)."""
        from eebench.envs.observations import apply_rename_map
        from eebench.policies.exited import ExitedPolicy

        ep = ExitedPolicy.load(
            self.source, exits=self.exits, device=self.device, meta=meta,
            vlm_exits=None if self.exits else self.vlm_exits, expert_exits=None if self.exits else self.expert_exits,
        )
        apply_rename_map(ep.loaded.preprocessor, dict(self.rename_map))
        return ep


@dataclass(frozen=True, order=True)
class Unit:
    """One task at one budget (or under one controller) and run mode, for the episode indices
    ``episodes``: the grain a backend hands to a worker, and the key of what the store holds."""

    task: str
    budget: Budget | None
    """The fixed budget; None when a controller chooses each chunk's."""
    mode: Mode
    episodes: tuple[int, ...]
    controller: str = STATIC_CONTROLLER
    """The controller's canonical spec; ``static`` for a fixed budget."""

    @property
    def label(self) -> str:
        first, last = self.episodes[0], self.episodes[-1]
        span = f"{first}" if first == last else f"{first}-{last}"
        what = self.controller if self.budget is None else str(self.budget)
        return f"{self.task} {what} {self.mode} ep {span}"

    def without(self, done: Iterable[int]) -> Unit | None:
        """This unit less the episodes in ``done``; None when nothing is left."""
        done = set(done)
        left = tuple(i for i in self.episodes if i not in done)
        return Unit(self.task, self.budget, self.mode, left, self.controller) if left else None


@dataclass(frozen=True)
class UnitJob:
    """What every unit of one run shares."""

    policy: PolicyRecipe
    """The policy's recipe, or one that wraps it (a controller's: ``.policy`` the PolicyRecipe,
    ``.on(policy)`` the handle on it)."""
    benchmark: str
    look: str
    """The look's label, e.g. ``fast@64``."""
    seed: int
    """Seed of episode 0 (episode ``i`` has ``seed + i``)."""
    max_steps: int | None
    batch_size: int = 1
    threads: int | None = None
    """Torch threads per worker (None: leave as is)."""
    videos_dir: str | None = None
    """Where the first ``video_episodes`` episodes of each (task, budget) are saved as mp4."""
    video_episodes: int = 0
    record_actions: bool = False
    """Keep each episode's actions in its result (parity checks)."""
    execution: Execution = Execution()
    """How chunks meet the world (:mod:`eebench.execution`): ``sync``, or ``async``/``rtc`` with delays."""


def run_unit(handle: Any, job: UnitJob, unit: Unit, progress: Callable[[Any], None] | None = None) -> list:
    """Run one unit's episodes on a loaded policy; returns their :class:`EpisodeResult` (without frames).

    A controller's unit runs on its :class:`~eebench.controllers.runtime.ControlledHandle`: the
    handle is told the task, and each episode's result carries the handle's report of it (the rollout's)."""
    from eebench.envs.look import Look
    from eebench.envs.registry import benchmark_spec
    from eebench.envs.rollout import run_task

    spec = benchmark_spec(job.benchmark)
    ref = next(r for r in spec.resolve_tasks(unit.task) if r.name == unit.task)
    if unit.controller != STATIC_CONTROLLER:
        handle.task = unit.task  # what the controller is told it runs (ChunkContext.task)
    results = run_task(
        handle, ref, max(unit.episodes) + 1, episode_ids=unit.episodes, budgets=[unit.budget], mode=unit.mode,
        look=Look.from_label(job.look), start_seed=job.seed, max_steps=job.max_steps, batch_size=job.batch_size,
        benchmark=job.benchmark, progress=progress, videos_dir=job.videos_dir, video_episodes=job.video_episodes,
        record_actions=job.record_actions, execution=job.execution,
    )
    return [r.light() for r in results]


# --- this process and local worker processes ------------------------------------------------------

_WORKER: dict = {}


def _init_worker(threads: int | None, events: Any = None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)
    _WORKER["events"], _WORKER["threads"] = events, threads


def _worker_handle(recipe: Any) -> Any:
    """This process's handle for ``recipe``: a :class:`PolicyRecipe`'s policy is loaded at its first
    unit and kept for every later unit and run (one at a time: another recipe replaces it); a
    recipe that wraps one (a controller's, ``recipe.policy``) builds its handle on the loaded
    policy with ``recipe.on(policy)``."""
    base = recipe if isinstance(recipe, PolicyRecipe) else recipe.policy
    if _WORKER.get("recipe") != base:
        _WORKER.pop("loaded", None)  # the old policy goes before the new one is built
        _WORKER["loaded"], _WORKER["recipe"] = base(), base
    return _WORKER["loaded"] if recipe is base else recipe.on(_WORKER["loaded"])


def _worker_unit(job: UnitJob, unit: Unit, index: int) -> list:
    # Each episode goes to the driver as it ends (the unit's list comes back too, in case an event
    # was lost). A kept pool serves jobs of other thread counts too.
    if job.threads and job.threads != _WORKER.get("threads"):
        _init_worker(job.threads, _WORKER.get("events"))
    events = _WORKER.get("events")
    progress = (lambda r: events.put((index, r.light()))) if events is not None else None
    return run_unit(_worker_handle(job.policy), job, unit, progress)


def _terminate(pool) -> None:
    """Stop ``pool``'s workers at once: a ``ProcessPoolExecutor``'s own shutdown waits for every
    unit submitted to it, queued ones included (minutes of episodes after a Ctrl-C). The episodes
    they had not reported run again when the command is re-run."""
    # Python 3.14 has pool.terminate_workers(); before it, the executor's own process table (read
    # first: shutdown() empties it)
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=10)


@dataclass
class LocalBackend:
    """``workers=1``: every unit here, on ``handle`` (an already loaded policy, else one built
    from the job). ``workers>1``: spawned processes (one policy each), every episode reported as it
    ends; a worker that dies (killed, out of memory) breaks the pool, which is rebuilt and the
    episodes not yet reported run again.

    ``keep_workers``: the pool outlives a run, so the next run, of any job, finds its workers with
    their imports done, the policy loaded (kept while the recipe is the same) and the envs built (a
    worker keeps one per task, look and batch slot; a Meta-World env takes ~0.5 s to build);
    :meth:`close` (or leaving a ``with`` block) stops it. An episode does not depend
    on which worker or run it meets: each starts from its own seed."""

    workers: int = 1
    max_retries: int = 2
    handle: Any = None
    keep_workers: bool = False
    _pool: Any = field(default=None, repr=False)
    _manager: Any = field(default=None, repr=False)
    _events: Any = field(default=None, repr=False)

    def __enter__(self) -> LocalBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def run(self, job: UnitJob, units: Sequence[Unit], on_episode: OnEpisode) -> None:
        if self.workers < 1:
            raise EEBenchError(f"--workers {self.workers}: give at least 1")
        if self.workers == 1 or (len(units) <= 1 and not self.keep_workers):
            handle = self.handle if self.handle is not None else job.policy()
            if job.threads:
                _init_worker(job.threads)
            for unit in units:
                run_unit(handle, job, unit, progress=lambda r, unit=unit: on_episode(unit, r))
            return
        if self.handle is not None:
            raise EEBenchError("workers > 1 rebuild the policy from its picklable recipe (PolicyRecipe), "
                               "not from a live policy: give the backend no handle")
        try:
            self._run_pool(job, list(units), on_episode)
        except BaseException:
            self.close(at_once=True)
            raise
        if not self.keep_workers:
            self.close()

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids (none while no pool runs)."""
        return sorted((getattr(self._pool, "_processes", None) or {}).keys()) if self._pool is not None else []

    def close(self, at_once: bool = False) -> None:
        """Stop the worker processes (``at_once``: without waiting for their units)."""
        if self._pool is not None:
            _terminate(self._pool) if at_once else self._pool.shutdown(wait=True)
        if self._manager is not None:
            self._manager.shutdown()
        self._pool = self._manager = self._events = None

    def _started(self, job: UnitJob):
        """The pool, started if there is none (or the last one broke)."""
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")  # a forked child would inherit torch threads and GL state
        if self._manager is None:
            self._manager = ctx.Manager()
            self._events = self._manager.Queue()
        if self._pool is None:
            threads = job.threads or max(1, (os.cpu_count() or 1) // self.workers)
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                             initargs=(threads, self._events))
        return self._pool

    def _run_pool(self, job: UnitJob, units: list[Unit], on_episode: OnEpisode) -> None:
        import queue as queue_mod
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        reported: list[set[int]] = [set() for _ in units]

        def report(index: int, result) -> None:
            if result.episode not in reported[index]:  # once each, however it arrived
                reported[index].add(result.episode)
                on_episode(units[index], result)

        def drain(timeout: float = 0.0) -> None:
            while True:
                try:
                    index, result = self._events.get(timeout=timeout) if timeout else self._events.get_nowait()
                except queue_mod.Empty:
                    return
                report(index, result)
                timeout = 0.0

        todo, attempts = list(range(len(units))), 0
        while todo:
            pool = self._started(job)
            futures = {}
            for i in todo:
                left = units[i].without(reported[i])
                if left is not None:
                    futures[pool.submit(_worker_unit, job, left, i)] = i
            todo = [i for i in todo if i in futures.values()]
            broken = False
            while futures and not broken:
                done, _ = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                drain()
                for fut in done:
                    i = futures.pop(fut)
                    try:
                        results = fut.result()
                    except BrokenProcessPool:
                        broken = True  # not finished: what it did not report runs again
                        continue
                    drain()
                    for r in results:
                        report(i, r)
                    todo.remove(i)
            drain()
            if broken:
                _terminate(pool)
                self._pool = None
            if todo:
                attempts += 1
                if attempts > self.max_retries:
                    raise EEBenchError(f"local workers died {attempts} times; {len(todo)} units left "
                                       "(re-run the same command to resume)")


# --- Ray --------------------------------------------------------------------------------------------


class _UnitActor:
    """A Ray actor: one loaded policy, any number of units."""

    def __init__(self, job: UnitJob):
        _init_worker(job.threads)
        self.job, self.handle = job, job.policy()

    def run(self, unit: Unit) -> list:
        return run_unit(self.handle, self.job, unit)

    def pid(self) -> int:
        return os.getpid()


@dataclass
class RayBackend:
    """Units over ``workers`` long-lived Ray actors, each with ``cpus_per_worker`` CPUs and
    ``gpus_per_worker`` GPUs (fractions allowed, e.g. 0.25: four actors share one GPU).

    A unit goes only to an actor that has started (loaded its policy), and its episodes are handed
    on only when the whole unit is back, so a lost actor (its node killed, say) loses its unit and
    nothing else: the unit runs again on the next free actor, and a replacement actor is asked for.
    A replacement the cluster has no room for (the lost node's CPUs are gone) is never waited on
    while another actor can work: the run finishes on the actors that are left. Only when none is
    left and none starts within ``start_timeout_s`` (or the cluster has no room for one at all)
    does the run stop, in one line that says to re-run the same command (it resumes)."""

    workers: int = 2
    address: str | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    max_retries: int = 3
    num_cpus: int | None = None  # a local instance's CPUs (None: Ray's own count)
    keep_actors: bool = False  # keep the actors (and their loaded policy) for the next run of the same job
    start_timeout_s: float = 900.0  # how long a run with no working actor waits for one to start
    actors: list = field(default_factory=list, repr=False)  # started: they take units
    job: UnitJob | None = field(default=None, repr=False)
    busy: dict = field(default_factory=dict, repr=False)  # ObjectRef -> (actor, unit)
    starting: dict = field(default_factory=dict, repr=False)  # ObjectRef of its pid() -> actor not yet started
    startup_s: float | None = None
    connected: bool = field(default=False, repr=False)  # this backend called ray.init (so it shuts Ray down)

    def _connect(self, local_env: bool):
        try:
            import ray
        except ImportError:
            raise EEBenchError("--backend ray needs Ray: pip install 'eebench[ray]' (or --backend local)") from None
        keys = _WORKER_ENV + (_LOCAL_WORKER_ENV if local_env else ())
        env = {k: os.environ[k] for k in keys if k in os.environ}
        if not ray.is_initialized():
            t0 = time.perf_counter()
            # logging_level: Ray's start-up notices would break the one-line error and interrupt path
            kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                          runtime_env={"env_vars": env})
            if self.address is None:
                kwargs["num_cpus"] = self.num_cpus
            import signal

            ours = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
            try:
                ray.init(address=self.address, **kwargs)
            except ConnectionError as err:
                raise EEBenchError(f"cannot reach a Ray cluster at {self.address!r}: {err} "
                                   "(start one with `ray start --head`, or leave out --address)") from None
            finally:  # Ray's driver installs its own handlers (SIGTERM aborts it): ours end the run cleanly
                for signum, handler in ours.items():
                    if handler is not None:
                        signal.signal(signum, handler)
            self.startup_s = time.perf_counter() - t0
            self.connected = True
        return ray

    def _new_actor(self, ray, job: UnitJob) -> None:
        """Ask for one more actor; it takes units once its ``pid()`` answers (its policy is loaded)."""
        remote = ray.remote(num_cpus=self.cpus_per_worker, num_gpus=self.gpus_per_worker)(_UnitActor)
        actor = remote.remote(job)
        self.starting[actor.pid.remote()] = actor

    def run(self, job: UnitJob, units: Sequence[Unit], on_episode: OnEpisode) -> None:
        if self.workers < 1:
            raise EEBenchError(f"--workers {self.workers}: give at least 1")
        ray = self._connect(local_env=self.address is None)
        if job.threads is None:
            job = UnitJob(**{**job.__dict__, "threads": max(1, int(self.cpus_per_worker))})
        queue = deque(units)
        if self.job != job or not (self.actors or self.starting):
            self.close()
            self.job = job
            for _ in range(min(self.workers, len(units))):
                self._new_actor(ray, job)
        # Ray's driver prints the cluster's events (a node's death, with its log) to stdout from a thread
        # of its own: they go to stderr, so stdout stays the command's (--json is one document)
        with contextlib.redirect_stdout(sys.stderr):
            self._run_units(ray, job, queue, on_episode)

    def _run_units(self, ray, job: UnitJob, queue: deque, on_episode: OnEpisode) -> None:
        retries: dict = {}
        idle = deque(self.actors)
        waiting_since = None
        try:
            while queue or self.busy:
                while queue and idle:
                    actor, unit = idle.popleft(), queue.popleft()
                    self.busy[actor.run.remote(unit)] = (actor, unit)
                if self.busy or idle:
                    waiting_since = None
                else:  # units left, and no actor that has started: wait for one, within bounds
                    waiting_since = waiting_since or time.monotonic()
                    self._check_some_actor_can_start(ray, len(queue), time.monotonic() - waiting_since)
                ready, _ = ray.wait([*self.busy, *self.starting], num_returns=1, timeout=1.0)
                for ref in ready:
                    if ref in self.starting:
                        if self._started(ray, ref):
                            idle.append(self.actors[-1])
                        continue
                    actor, unit = self.busy.pop(ref)
                    results = self._results(ray, ref, actor, unit, retries)
                    if results is None:
                        queue.appendleft(unit)  # to the next free actor
                        self._new_actor(ray, job)
                        continue
                    for r in results:
                        on_episode(unit, r)
                    idle.append(actor)
        finally:
            self.busy = {}
            for actor in self.starting.values():  # never started here: the next run asks for its own
                ray.kill(actor)
            self.starting = {}
            if not self.keep_actors:
                self.close()
                if self.connected:  # ends Ray's printing threads here, inside the redirect
                    ray.shutdown()
                    self.connected = False

    def _started(self, ray, ref) -> bool:
        """A starting actor answered: it joins :attr:`actors` (True), or it died starting (False)."""
        from ray.exceptions import RayActorError

        actor = self.starting.pop(ref)
        try:
            ray.get(ref)
        except RayActorError:
            return False
        self.actors.append(actor)
        return True

    def _results(self, ray, ref, actor, unit: Unit, retries: dict) -> list | None:
        """The unit's results, or None when its actor was lost (the actor is dropped; the unit's
        retries are counted, and past :attr:`max_retries` the run stops in one line)."""
        from ray.exceptions import ObjectLostError, RayActorError

        try:
            return ray.get(ref)
        except (RayActorError, ObjectLostError) as err:
            retries[unit] = retries.get(unit, 0) + 1
            if actor in self.actors:
                self.actors.remove(actor)
            ray.kill(actor)
            if retries[unit] > self.max_retries:
                raise EEBenchError(f"unit {unit.label} lost its actor {retries[unit]} times "
                                   f"({str(err).splitlines()[0]}); re-run the same command to resume") from None
            return None

    def _check_some_actor_can_start(self, ray, left: int, waited_s: float) -> None:
        """Every actor is lost and the replacements have not started: stop (one line) when the
        cluster has no room for one at all, or none started within :attr:`start_timeout_s`."""
        total = ray.cluster_resources()
        room = total.get("CPU", 0.0) >= self.cpus_per_worker and total.get("GPU", 0.0) >= self.gpus_per_worker
        if not self.starting or not room or waited_s > self.start_timeout_s:
            why = ("the cluster has no node with room for one" if not room else
                   f"none started within {self.start_timeout_s:.0f} s")
            raise EEBenchError(f"no Ray actor is left to run the {left} units not yet done ({why}); "
                               "re-run the same command to resume (add nodes, or fewer --cpus-per-worker)")

    def close(self) -> None:
        """Stop this backend's actors."""
        if self.actors or self.starting:
            import ray

            for actor in [*self.actors, *self.starting.values()]:
                ray.kill(actor)
        self.actors, self.starting, self.job = [], {}, None

    def busy_actors(self) -> list:
        """Actors running a unit right now (tests kill one of them)."""
        return [actor for actor, _ in self.busy.values()]


BACKENDS: dict[str, type] = {"local": LocalBackend, "ray": RayBackend}


def make_backend(name: str, **options: Any):
    """A backend by name with its options (unknown names: "did you mean")."""
    if name not in BACKENDS:
        raise unknown("sweep backend", name, BACKENDS)
    cls = BACKENDS[name]
    fields = cls.__dataclass_fields__
    return cls(**{k: v for k, v in options.items() if k in fields and v is not None})
