"""One chunk's shared computation: what every run for one observation and one noise draw has in common.

A controller may run the policy at several budgets for one action chunk. Every such run sees the
same observation and the same noise x_1, so they share most of their work; a :class:`ChunkCache`
computes each shared piece once, for every family alike (it composes the adapter's hooks, as the
budget's control flow in :mod:`eebench.policies.adapter` does):

* the prefix embedding (vision tower, language and state embeddings);
* the backbone K/V of layers 1..V and the residual stream P at every exit depth passed: a run
  at V' > V continues from layer V, a run at V' < V reads the first V' layers;
* per V: the VLM exit's output and the K/V of every layer V < i <= A synthesised from it (or, in
  mode ``no-kv-synthesis``, the backbone layers run on it);
* per (V, A): the first velocity v(x_1, t=1), which every D of an Euler integration starts with;
* per budget: its actions (a second run of the same budget computes nothing).

The plain path is the same code with a fresh cache per call (``FamilyAdapter.budget_sampler``),
so a run through a shared cache equals a fresh ``predict_action_chunk`` bit for bit (tested for
every family and controller). Each run records, per phase, what it computed and what it
reused (:class:`RunWork`), which is what a chunk's cost is summed from.

    >>> import torch
    >>> from eebench import Budget
    >>> from eebench.policies.exited import ExitedPolicy
    >>> ep = ExitedPolicy.load("smolvla-tiny")
    >>> batch = ep.sample_batch()
    >>> noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    >>> with ep.chunk(batch, noise) as c:
    ...     a1, a2 = c.run(Budget(8, 8, 1)), c.run(Budget(8, 8, 2))
    >>> c.runs[1].computed
    {'prefix': 0, 'backbone_layers': 0, 'vlm_exit': 0, 'kv_synthesis': 0, 'denoising': 1}
    >>> c.runs[1].needed["denoising"], bool((a2 == ep.predict_action_chunk(batch, Budget(8, 8, 2), noise=noise)).all())
    (2, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

    from eebench.budget import Budget
    from eebench.policies.adapter import FamilyAdapter, Prefix, RunOptions

PHASES = ("prefix", "backbone_layers", "vlm_exit", "kv_synthesis", "denoising")
"""The units a run's work is counted in: the prefix embedding (once), backbone layers, the VLM exit
(once), synthesised K/V layers and denoising steps. The profile's buckets map onto them
(:data:`eebench.controllers.cost.PHASE_BUCKETS`)."""


@dataclass(frozen=True)
class RunWork:
    """What one run computed and what it reused, in :data:`PHASES` units."""

    budget: Budget
    computed: dict[str, int]
    """Units this run computed itself."""
    needed: dict[str, int]
    """Units the budget needs in all (what a fresh run computes)."""
    seconds: float = 0.0
    """Measured wall time of the run."""

    @property
    def reused(self) -> dict[str, int]:
        return {k: self.needed[k] - self.computed[k] for k in PHASES}

    def fractions(self) -> dict[str, float]:
        """Per phase, the share of the budget's own work this run computed (phases it needs none of: 0)."""
        return {k: self.computed[k] / self.needed[k] if self.needed[k] else 0.0 for k in PHASES}


def needed_work(budget: Budget, options: RunOptions) -> dict[str, int]:
    """The units a fresh run of ``budget`` computes in mode ``options``."""
    v, a = budget.V, budget.A
    exit_ran = v < a and not options.truncate
    return {
        "prefix": 1,
        "backbone_layers": v + (a - v if v < a and not options.kv_synthesis else 0),
        "vlm_exit": int(exit_ran),
        "kv_synthesis": a - v if v < a and options.kv_synthesis else 0,
        "denoising": budget.D,
    }


class WorkLedger:
    """What one episode's runs of a chunk would compute on their own, run by run, counted without
    computing anything: :class:`ChunkCache`'s rules (each shared piece once) kept per episode.

    A batch of episodes whose controllers ask for different budgets runs each budget once for the
    whole batch (:mod:`eebench.controllers.lockstep`); each episode is charged what its own runs
    would have computed alone, so its record does not depend on the batch it ran in. (The tests
    hold the ledger to the cache's own counts in every mode.)

        >>> from eebench import Budget
        >>> from eebench.policies.adapter import RunOptions
        >>> ledger = WorkLedger(RunOptions())
        >>> ledger.charge(Budget(4, 8, 1))
        {'prefix': 1, 'backbone_layers': 4, 'vlm_exit': 1, 'kv_synthesis': 4, 'denoising': 1}
        >>> ledger.charge(Budget(4, 8, 10)), ledger.charge(Budget(4, 8, 10))["denoising"]
        ({'prefix': 0, 'backbone_layers': 0, 'vlm_exit': 0, 'kv_synthesis': 0, 'denoising': 9}, 0)
    """

    def __init__(self, options: RunOptions, shares_first: bool = True) -> None:
        self.options = options
        self.shares_first = shares_first
        """False under real-time chunking guidance: it changes every velocity, so nothing is shared."""
        self._prefix = False
        self._depth = 0  # backbone layers 1.._depth run
        self._above: dict[int, int] = {}  # V -> layers V.._above[V]-1 filled from the exit's output
        self._first: set[tuple[int, int]] = set()  # (V, A) whose first velocity is known
        self._done: set[Budget] = set()

    def charge(self, budget: Budget) -> dict[str, int]:
        """The units a run of ``budget`` computes after this episode's earlier runs (and note it)."""
        work = dict.fromkeys(PHASES, 0)
        if budget in self._done:  # the same budget again: its actions are known
            return work
        self._done.add(budget)
        v, a = budget.V, budget.A
        work["prefix"], self._prefix = int(not self._prefix), True
        work["backbone_layers"], self._depth = max(0, v - self._depth), max(v, self._depth)
        if v < a:
            if v not in self._above:
                self._above[v] = v
                work["vlm_exit"] = int(not self.options.truncate)
            filled = self._above[v]
            if a > filled:  # synthesised K/V, or (without synthesis) backbone layers on the exit's output
                work["kv_synthesis" if self.options.kv_synthesis else "backbone_layers"] += a - filled
                self._above[v] = a
        known = self.shares_first and (v, a) in self._first
        work["denoising"] = budget.D - int(known)
        if self.shares_first:
            self._first.add((v, a))
        return work


@dataclass
class _Backbone:
    """Backbone layers 1..depth over the prefix: their K/V and the residual stream at exit depths."""

    depth: int = 0
    kv: list = field(default_factory=list)  # per 0-based layer: (keys, values) as the cache holds them
    states: dict = field(default_factory=dict)  # depth -> P_depth


@dataclass
class _Above:
    """Per V: what layers V < i <= A get from the exit's output (synthesised K/V or, without synthesis, run layers)."""

    p: Any  # the VLM exit's output (P_V itself when truncating)
    kv: dict = field(default_factory=dict)  # 0-based layer -> (keys, values)
    hidden: Any = None  # without synthesis: the stream after the deepest layer run
    reached: int = 0  # without synthesis: layers V..reached-1 have run


class ChunkCache:
    """The shared work of one chunk's runs (one observation, one noise draw, one mode).

    ``sampler(budget)`` is a drop-in for lerobot's ``sample_actions`` that reads and fills this
    cache; it must only be called with the chunk's own observation and noise.
    """

    def __init__(self, adapter: FamilyAdapter, exits, options: RunOptions) -> None:
        self.adapter, self.exits, self.options = adapter, exits, options
        self.prefix: Prefix | None = None
        self.backbone = _Backbone()
        self.above: dict[int, _Above] = {}
        self.first: dict[tuple[int, int], torch.Tensor] = {}  # (V, A) -> v(x_1, 1)
        self.actions: dict[Budget, torch.Tensor] = {}  # budget -> what predict_action_chunk returned
        self.runs: list[RunWork] = []

    # --- the pieces, each computed once ---
    def _prefix(self, work, images, img_masks, tokens, masks, state):
        if self.prefix is None:
            self.prefix = self.adapter.embed_prefix(images, img_masks, tokens, masks, state)
            work["prefix"] += 1
        return self.prefix

    def _backbone_to(self, depth: int, work) -> None:
        """Backbone layers 1..depth: lerobot's call the first time, a continuation from the deepest layer after."""
        from eebench.phases import phase
        from eebench.policies.hooks import capture_layer_inputs

        adapter, bb, prefix = self.adapter, self.backbone, self.prefix
        if depth <= bb.depth:
            return
        marks = [d for d in self.exits.vlm_depths if bb.depth < d < depth]
        if bb.depth == 0:
            with capture_layer_inputs(adapter.backbone_layers, marks) as states:
                p, cache = adapter.run_backbone(prefix, depth)
            bb.kv = [(cache.layers[i].keys, cache.layers[i].values) for i in range(depth)]
        else:
            cache = self._cache(bb.depth)
            with capture_layer_inputs(adapter.backbone_layers, marks) as states, phase("backbone"):
                p = adapter.run_backbone_layers(bb.states[bb.depth], prefix, cache, bb.depth, depth)
            bb.kv = [(cache.layers[i].keys, cache.layers[i].values) for i in range(depth)]
        work["backbone_layers"] += depth - bb.depth
        bb.states.update(states)
        bb.states[depth] = p
        bb.depth = depth

    def _cache(self, depth: int, above: dict | None = None):
        """A fresh K/V cache holding backbone layers 1..depth (and ``above``: 0-based layer -> K/V)."""
        from transformers import DynamicCache

        cache = DynamicCache()
        for index in range(depth):
            keys, values = self.backbone.kv[index]
            cache.update(keys, values, index)
        for index in sorted(above or {}):
            keys, values = above[index]
            cache.update(keys, values, index)
        return cache

    def _exit_output(self, v: int, work) -> _Above:
        from eebench.phases import phase

        if v not in self.above:
            p_v = self.backbone.states[v]
            if self.options.truncate:
                p = p_v
            else:
                with phase("vlm_exit"):
                    p = self.adapter.vlm_exit_forward(self.exits.vlm_exit(v), p_v, self.prefix)
                work["vlm_exit"] += 1
            self.above[v] = _Above(p, hidden=p, reached=v)
        return self.above[v]

    def prefix_cache(self, budget: Budget, work):
        """The run's K/V cache: layers 1..V of the backbone, then V < i <= A from the VLM exit."""
        from eebench.phases import phase

        v, a = budget.V, budget.A
        self._backbone_to(v, work)
        if v >= a:
            return self._cache(v)
        above = self._exit_output(v, work)
        if self.options.kv_synthesis:
            missing = [i for i in range(v, a) if i not in above.kv]
            if missing:
                with phase("kv_synthesis"):
                    for index in missing:
                        keys, values = self.adapter.synthesise_kv(index + 1, above.p, self.prefix.position_ids)
                        above.kv[index] = (keys.transpose(1, 2), values.transpose(1, 2))
                work["kv_synthesis"] += len(missing)
            return self._cache(v, {i: above.kv[i] for i in range(v, a)})
        if above.reached < a:  # the ablation: backbone layers V < i <= A run on the exit's output
            cache = self._cache(v, {i: above.kv[i] for i in range(v, above.reached)})
            with phase("backbone"):
                above.hidden = self.adapter.run_backbone_layers(above.hidden, self.prefix, cache, above.reached, a)
            for index in range(above.reached, a):
                above.kv[index] = (cache.layers[index].keys, cache.layers[index].values)
            work["backbone_layers"] += a - above.reached
            above.reached = a
        return self._cache(v, {i: above.kv[i] for i in range(v, a)})

    # --- one run ---
    def sampler(self, budget: Budget):
        """lerobot's ``sample_actions`` for ``budget`` over this cache (see ``FamilyAdapter.budget_sampler``)."""
        import torch
        from lerobot.policies.common.flow_matching import euler_integrate

        from eebench.phases import phase

        adapter, model = self.adapter, self.adapter.model

        @torch.no_grad()
        def sample_actions(images, img_masks, tokens, masks, state=None, noise=None, num_steps=None, **kwargs):
            if noise is None:
                noise = model.sample_noise(adapter.noise_shape(tokens.shape[0]), tokens.device)
            work = dict.fromkeys(PHASES, 0)
            with phase("prefix"):
                prefix = self._prefix(work, images, img_masks, tokens, masks, state)
                cache = self.prefix_cache(budget, work)
            rtc = model._rtc_enabled()  # noqa: SLF001  (guidance changes every velocity: nothing shared)
            key = (budget.V, budget.A)
            calls = 0

            def step(x_t, t):
                nonlocal calls
                calls += 1
                if calls == 1 and not rtc and key in self.first:
                    return self.first[key]  # v(x_1, 1): the same for every D at this (V, A)
                with phase("expert"):
                    velocity = adapter.denoise(prefix, cache, x_t, t)
                work["denoising"] += 1
                if calls == 1 and not rtc:
                    self.first[key] = velocity
                return velocity

            with adapter.expert_to_depth(budget.A, self.exits, self.options), phase("denoising"):
                out = euler_integrate(
                    step,
                    noise,
                    budget.D,
                    rtc_processor=model.rtc_processor,
                    rtc_enabled=rtc,
                    inference_delay=kwargs.get("inference_delay"),
                    prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
                    execution_horizon=kwargs.get("execution_horizon"),
                )
            self._last_work = work
            return out

        return sample_actions

    def record(self, budget: Budget, actions, seconds: float, work: dict | None = None) -> RunWork:
        """Note one run (``work``: what its sampler computed; None: everything reused)."""
        run = RunWork(budget, work or dict.fromkeys(PHASES, 0), needed_work(budget, self.options), seconds)
        self.runs.append(run)
        self.actions[budget] = actions
        return run

    def ledger(self) -> WorkLedger:
        """A fresh :class:`WorkLedger` for one episode's runs over this cache."""
        return WorkLedger(self.options, shares_first=not self.adapter.model._rtc_enabled())  # noqa: SLF001

    def take_work(self) -> dict:
        work, self._last_work = self._last_work, None
        return work

    _last_work: dict | None = None
