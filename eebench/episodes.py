"""The episode pipeline: every producer of episodes writes them through here.

``eval`` (fixed budgets), ``eval --controller``, ``sweep`` (and serving) differ only in what they
run and where: their :class:`~eebench.backends.Unit` s (task, budget or controller, run mode,
episode indices) and a backend (:mod:`eebench.backends`: this process, local workers, Ray), or
their own loop when episodes arrive one at a time. This module owns the rest, once:

* what the store already holds is skipped (:meth:`EpisodeLog.pending`), under the full key:
  the policy's weights (``policy_id``), exits, benchmark, look, task, step limit, budget or
  controller, run mode, execution condition (:mod:`eebench.execution`: ``sync``, or ``async``/``rtc``
  with the latency model, scale, control rate and executed horizon), episode and seed;
* a run starts with full provenance (:meth:`EpisodeLog.recording`: ``policy_revision`` and
  ``exits_hash`` for every producer, versions, command line);
* each episode is written as it ends (:meth:`Recording.record`), idempotently;
* the run ends ``ok``, ``failed`` or ``interrupted`` (Ctrl-C / SIGTERM: one line saying what was
  kept and how to resume, exit status 130 / 143), through :meth:`ResultsStore.finishing`;
* success per budget (or controller) and mode over the episodes asked for (:meth:`EpisodeLog.success`).

A producer with units and a backend calls :func:`produce`. A producer that gets its episodes one
at a time (a server) opens a recording and records each as it ends; its :class:`Identity` comes
from the loaded policy (``Identity.of(name, exited_policy, benchmark, render, seed)``), here
written out:

    >>> import os, tempfile
    >>> from eebench import Budget
    >>> from eebench.envs.rollout import EpisodeResult
    >>> from eebench.episodes import EpisodeLog, Identity, Unit
    >>> from eebench.store import ResultsStore
    >>> store = ResultsStore.open(os.path.join(tempfile.mkdtemp(), "r.sqlite"))
    >>> who = Identity("smolvla-tiny", policy_id="preset:abc", policy_revision="preset:abc", exits_id="untrained",
    ...                benchmark="metaworld", render="fast@64", seed=1000)
    >>> log = EpisodeLog(store, who, groups={"reach-v3": "easy"}, limits={"reach-v3": 30})
    >>> asked = [Unit("reach-v3", Budget(8, 8, 10), "exits", (0, 1))]
    >>> with log.recording(device="cpu", extra={"served": "vla-eval"}) as rec:
    ...     for i, ok in enumerate([True, False]):      # as the episodes end
    ...         result = EpisodeResult("reach-v3", "easy", i, 1000 + i, ok, steps=30, reward=1.0, latency_ms=5.0,
    ...                                render="fast@64")
    ...         new = rec.record(Unit("reach-v3", Budget(8, 8, 10), "exits", (i,)), result)
    >>> rec.written
    2
    >>> log.success(asked)
    [{'budget': Budget(V=8, A=8, D=10), 'controller': 'static', 'mode': 'exits', 'episodes': 2, 'success_rate': 0.5}]
    >>> log.pending(asked)                              # a re-run has nothing left to do
    []
    >>> store.runs()[["status", "policy_revision", "n_episodes"]].to_dict("records")
    [{'status': 'ok', 'policy_revision': 'preset:abc', 'n_episodes': 2}]
    >>> store.close()
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eebench.backends import PolicyRecipe, Unit, UnitJob
from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.execution import Execution
from eebench.store import STATIC_CONTROLLER, EpisodeRecord, ResultsStore

__all__ = ["EpisodeLog", "Identity", "PolicyRecipe", "Recording", "Unit", "UnitJob", "produce", "step_limits"]

@dataclass(frozen=True)
class Identity:
    """What every episode of one producer shares in its stored key, and its run's provenance."""

    policy: str
    """The policy as the user named it (shown in reports)."""
    policy_id: str
    """The weights' identity (``ExitedPolicy.policy_id``): what keys the rows."""
    policy_revision: str | None
    """Hub revision, preset fingerprint or weights hash, recorded with the run."""
    exits_id: str
    """``exits:<hash>`` of an exits checkpoint, or ``untrained``."""
    benchmark: str
    render: str
    """The look's label (``fast@64``, ``faithful@480``)."""
    seed: int
    """Seed of episode 0: episode ``i`` is seeded ``seed + i``."""

    @classmethod
    def of(cls, name: str, policy: Any, benchmark: str, render: str, seed: int) -> Identity:
        """The identity of an :class:`~eebench.policies.exited.ExitedPolicy` (meta-loaded will do)."""
        return cls(name, policy.policy_id(), policy.loaded.revision, policy.exits_id(), benchmark, render, seed)

    @property
    def exits_hash(self) -> str | None:
        return self.exits_id.removeprefix("exits:") if self.exits_id.startswith("exits:") else None


def step_limits(bench, refs, max_steps: int | None) -> dict[str, int]:
    """Each task's effective step limit: ``--max-steps``, else the benchmark's own (checked against it)."""
    if max_steps is not None and max_steps < 1:
        raise EEBenchError(f"--max-steps {max_steps}: give at least 1")
    out = {}
    for ref in refs:
        limit = bench.episode_limit(ref.group, ref.name)
        if max_steps is not None and max_steps > limit:
            raise EEBenchError(f"--max-steps {max_steps} exceeds {bench.title}'s episode limit {limit} for {ref.name}: "
                               f"give at most {limit}, or leave --max-steps out")
        out[ref.name] = max_steps or limit
    return out


def _arm(unit: Unit) -> Budget | str:
    """What a unit's episodes ran: its budget, or its controller's spec."""
    return unit.budget if unit.controller == STATIC_CONTROLLER else unit.controller


def _key(unit: Unit) -> tuple:
    """A unit's stored key less its episodes."""
    return unit.task, _arm(unit), unit.mode


@dataclass
class Recording:
    """An open run: :meth:`record` each episode as it ends. Made by :meth:`EpisodeLog.recording`."""

    log: EpisodeLog
    run_id: int
    written: int = 0
    """New episodes written so far (a re-sent episode is stored once and not counted)."""
    videos: list[str] = field(default_factory=list)

    def record(self, unit: Unit, result: Any) -> bool:
        """Store one finished episode (an :class:`~eebench.envs.rollout.EpisodeResult`) of ``unit``'s
        task, budget or controller, and mode; ``False`` when the store already had it."""
        new = self.log.store.add_episode(self.run_id, self.log.record_of(unit, result))
        self.log._stored.pop(_key(unit), None)  # what the store holds of it changed
        self.written += new
        if getattr(result, "video", None):
            self.videos.append(str(result.video))
        return new


class EpisodeLog:
    """The episodes of one :class:`Identity` in one results store: what is stored, one run's
    records, and success. ``groups`` and ``limits`` map each task to its group and step limit."""

    def __init__(self, store: ResultsStore, identity: Identity, groups: dict[str, str], limits: dict[str, int],
                 execution: Execution = Execution()):
        self.store, self.identity, self.groups, self.limits = store, identity, dict(groups), dict(limits)
        self.execution = execution
        """Every episode's execution condition (:mod:`eebench.execution`; part of the key)."""
        self._stored: dict[tuple, set[int]] = {}

    def record_of(self, unit: Unit, result: Any) -> EpisodeRecord:
        """The store record of ``result``, an episode of ``unit``."""
        who = self.identity
        return EpisodeRecord(
            policy=who.policy, exits_id=who.exits_id, benchmark=who.benchmark, group=self.groups[unit.task],
            task=unit.task, budget=unit.budget, episode=result.episode,
            seed=result.seed, success=result.success, steps=result.steps, reward=result.reward,
            latency_ms=result.latency_ms, render=who.render, mode=unit.mode, step_limit=self.limits[unit.task],
            policy_id=who.policy_id, controller=unit.controller, **self.execution.key(),
            **(getattr(result, "report", None) or {}),
        )

    def stored(self, unit: Unit) -> set[int]:
        """Episode indices of ``unit``'s task, budget or controller and mode that the store holds
        (at this identity's seeds: episode ``i`` with seed ``seed + i``)."""
        key = _key(unit)
        if key not in self._stored:
            who = self.identity
            done = self.store.finished_episodes(
                who.policy, who.exits_id, who.benchmark, unit.task, unit.budget,
                render=who.render, mode=unit.mode, step_limit=self.limits[unit.task], policy_id=who.policy_id,
                group=self.groups[unit.task], controller=unit.controller, execution=self.execution.key())
            self._stored[key] = {i for i, s in done if s == who.seed + i}
        return self._stored[key]

    def pending(self, units: Sequence[Unit]) -> list[Unit]:
        """``units`` less the episodes the store holds (units with nothing left are dropped)."""
        out = []
        for unit in units:
            left = unit.without(self.stored(unit))
            if left is not None:
                out.append(left)
        return out

    @contextmanager
    def recording(self, *, device: str | None, extra: dict | None = None, what: str = "",
                  resume: str = "run the same command again: it runs only the episodes not yet stored",
                  ) -> Iterator[Recording]:
        """Start a run with the identity's provenance (``policy_revision``, ``exits_hash``) and
        ``extra``; finish it when the block ends (``ok``, ``failed``, or ``interrupted``, which says
        how many episodes of ``what`` were kept and ``resume``)."""
        who = self.identity
        run = self.store.start_run(
            "eval", policy=who.policy, policy_revision=who.policy_revision, exits_id=who.exits_id,
            exits_hash=who.exits_hash, device=device,
            extra={"benchmark": who.benchmark, "render": who.render, "policy_id": who.policy_id, "seed": who.seed,
                   "step_limits": self.limits, "execution": self.execution.as_dict(), **(extra or {})},
        )
        rec = Recording(self, run)
        with self.store.finishing(run, kept=lambda: f"{rec.written} new episodes{' of ' + what if what else ''} "
                                                    f"(run {run}) kept in {self.store.path}", resume=resume):
            yield rec

    def success(self, units: Sequence[Unit]) -> list[dict]:
        """Success per budget (or controller) and mode over the episodes of ``units``, as the store
        now holds them, in the order the units first name each: ``{"budget", "controller", "mode",
        "episodes", "success_rate"}`` (``budget`` None for a controller)."""
        who = self.identity
        asked: dict[tuple, None] = {}
        cells = set()
        for u in units:
            asked.setdefault((_arm(u), u.mode), None)
            cells.update((u.task, _arm(u), u.mode, i) for i in u.episodes)
        df = self.store.episodes(benchmark=who.benchmark, policy_id=who.policy_id, exits_id=who.exits_id,
                                 render=who.render, mode=None, controller=None, execution=None)
        if len(df):  # this run's execution condition only
            key = self.execution.key()
            df = df[(df[list(key)] == list(key.values())).all(axis=1)]
        tally: dict[tuple, list[int]] = {k: [0, 0] for k in asked}
        for task, v, a, d, ctl, mode, episode, seed, limit, ok in zip(
                df["task"], df["V"], df["A"], df["D"], df["controller"], df["mode"], df["episode"], df["seed"],
                df["step_limit"], df["success"]):
            arm = Budget(int(v), int(a), int(d)) if ctl == STATIC_CONTROLLER else ctl
            if (task, arm, mode, episode) in cells and seed == who.seed + episode and limit == self.limits.get(task):
                tally[(arm, mode)][0] += 1
                tally[(arm, mode)][1] += bool(ok)
        return [{"budget": arm if isinstance(arm, Budget) else None,
                 "controller": STATIC_CONTROLLER if isinstance(arm, Budget) else arm, "mode": mode, "episodes": n,
                 "success_rate": ok / n if n else None}
                for (arm, mode), (n, ok) in tally.items()]


def produce(log: EpisodeLog, units: Sequence[Unit], job: UnitJob, backend: Any, *, device: str | None,
            extra: dict | None = None, what: str = "", show_progress: bool = True,
            on_written: Callable[[Unit, Any], None] | None = None) -> dict:
    """Run what ``units`` ask that the store lacks on ``backend``, recording each episode as it
    ends; returns ``{"written", "skipped", "store", "success"}`` (and ``"videos"`` when any were
    saved). ``on_written(unit, result)`` is called after each episode is stored."""
    from eebench.envs.progress import EpisodeBar

    pending = log.pending(units)
    # the exits checkpoint by path, so a later command that adds episodes to this scope (compose
    # --run, the commands a missing-episodes error prints) runs them with the same exits
    exits = getattr(job.policy, "exits", None)
    if exits is not None:
        extra = {**(extra or {}), "exits": str(Path(exits).expanduser().resolve())}
    out: dict = {"written": 0, "skipped": sum(len(u.episodes) for u in units) - sum(len(u.episodes) for u in pending),
                 "store": str(log.store.path)}
    if pending:
        todo = Counter()
        for u in pending:
            todo[u.task] += len(u.episodes)
        with EpisodeBar(list(todo), dict(todo), disable=not show_progress) as bar, \
                log.recording(device=device, extra=extra, what=what) as rec:
            def on_episode(unit: Unit, result: Any) -> None:
                rec.record(unit, result)
                bar(result)
                if on_written is not None:
                    on_written(unit, result)

            backend.run(job, pending, on_episode)
        out["written"] = rec.written
        if rec.videos:
            out["videos"] = rec.videos
    out["success"] = log.success(units)
    return out
