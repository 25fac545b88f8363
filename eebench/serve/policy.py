"""What a server answers with: the exit-enabled policy at a budget, a per-task budget map, or a controller.

    >>> from eebench.serve.policy import ServeRequest
    >>> ServeRequest(policy="smolvla-tiny", vad="4,6,3").check().choice
    'budget'
    >>> ServeRequest(policy="smolvla-tiny", vad="4,6,3", controller="adaptive-steps").check()
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: give one of --vad, --budget-map or --controller, not several

A served episode (:class:`ServedEpisode`) is one episode of one client. Its flow-matching noise
comes from a generator seeded by the episode's seed (``--seed + episode``, as ``eebench eval``
seeds episode ``i``: :class:`~eebench.envs.rollout.EpisodeNoise`), one draw per chunk, so the
same episode served again computes the same chunks whatever else the server is doing. Every
request is timed (wall time of the model calls, CUDA synchronised) and costed in analytic GFLOPs
(:func:`eebench.profiling.analytic.mode_flops` at the request's language-token count; a
controller's chunk pays for every budget it ran).

    >>> from eebench.serve.policy import ServedPolicy                            # doctest: +SKIP
    >>> served = ServedPolicy(ServeRequest(policy="smolvla-tiny", vad="4,6,3"))  # doctest: +SKIP
    >>> episode = served.start_episode("reach-v3", "easy", "reach", episode=0)   # doctest: +SKIP
    >>> served.chunk([episode], served.ep.sample_batch()).shape                  # doctest: +SKIP
    torch.Size([1, 10, 4])
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from typing import Any

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.mode import DEFAULT_MODE
from eebench.policies.rows import split_batch

LANG_TOKENS_KEY = "observation.language.tokens"  # lerobot's OBS_LANGUAGE_TOKENS (tokenizer processor output)


@dataclass(frozen=True)
class ServeRequest:
    """What to serve and where its episodes go; checked (:meth:`check`) before a model is loaded."""

    policy: str
    """Preset name, hub id or checkpoint directory (what ``eebench eval --policy`` takes)."""
    exits: str | None = None
    """Exits checkpoint directory (default: the policy's fresh exits)."""
    vad: str | None = None
    """A fixed budget ``V,A,D`` for every request (default: the full budget)."""
    budget_map: str | None = None
    """A per-task budget map (``eebench best --out``): each episode runs its task's budget."""
    controller: str | None = None
    """A controller spec (``adaptive-steps:threshold=0.1``): it chooses each chunk's budget."""
    mode: str = DEFAULT_MODE
    """Run mode (exits | truncate | no-kv-synthesis), stored with every episode."""
    device: str = "cpu"
    """Torch device of the policy."""
    seed: int = 1000
    """Episode ``i`` is stored with seed ``seed + i`` and draws its noise from a generator so seeded."""
    results: str | None = None
    """Results store (default: ``results/eebench.sqlite`` or ``$EEBENCH_RESULTS``)."""
    rename_map: tuple[tuple[str, str], ...] = ()
    """Observation key -> policy key, applied by the policy preprocessor (lerobot's rename map)."""

    @property
    def choice(self) -> str:
        """``budget`` (one budget; the full one when none is given), ``budget-map`` or ``controller``."""
        return "controller" if self.controller else "budget-map" if self.budget_map else "budget"

    def check(self) -> ServeRequest:
        """Everything checkable without a model: one way of choosing budgets, mode, seed, device, store path."""
        from eebench import mode as modes
        from eebench.checks import check_device, check_results_path, check_seed

        if sum(x is not None for x in (self.vad, self.budget_map, self.controller)) > 1:
            raise EEBenchError("give one of --vad, --budget-map or --controller, not several")
        modes.check(self.mode)
        check_seed(self.seed)
        check_device(self.device)
        check_results_path(self.results)
        if self.exits is not None:
            check_exits_files(self.exits, self.policy)
        if self.vad is not None:
            Budget.parse(self.vad)
        if self.budget_map is not None:
            from eebench.select import load_budget_map

            bmap = load_budget_map(self.budget_map)
            if bmap.mode != self.mode:
                raise EEBenchError(
                    f"budget map {self.budget_map} was chosen in mode {bmap.mode}: serve it with --mode {bmap.mode}"
                )
        if self.controller is not None:
            from eebench.controllers import parse_controller

            if parse_controller(self.controller).fitted:
                raise EEBenchError(
                    f"{self.controller.split(':')[0]} is fitted on stored episodes and a server cannot keep it "
                    "off them: serve a budget map (`eebench best --out`) or a per-chunk controller"
                )
        return self


def check_exits_files(exits: str, policy: str) -> None:
    """An exits checkpoint that can be served with ``policy``, as far as its files tell without a
    model: ``exits.json`` readable and well formed, the weights' header readable, the exits made
    for the policy's family."""
    from eebench.policies.exits_files import EXITS_META, exits_weight_names, read_exits_meta

    meta = read_exits_meta(exits)
    where = f"{exits}/{EXITS_META}"
    for key in ("vlm_exits", "expert_exits"):
        depths = meta[key]
        if not isinstance(depths, list) or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1
                                                   for d in depths):
            raise EEBenchError(f"{where}: {key} is {depths!r}, not a list of depths (positive integers); "
                               "distil the exits again or restore the checkpoint")
    exits_weight_names(exits)
    family = _policy_family(policy)
    if family is not None and meta.get("base_family") not in (None, family):
        raise EEBenchError(
            f"exits in {exits} were made for {meta.get('base_policy')!r} ({meta.get('base_family')}), not for "
            f"{policy!r} ({family}): serve them with the policy they were distilled for"
        )


def _policy_family(policy: str) -> str | None:
    """The policy's family (smolvla, pi05, pi0) from its preset or config.json; None if unknown here."""
    import json
    from pathlib import Path

    from eebench.policies.presets import PRESETS

    if policy in PRESETS:
        return PRESETS[policy].family
    try:
        kind = json.loads((Path(policy).expanduser() / "config.json").read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        return None
    return kind if isinstance(kind, str) else None


@dataclass
class ServedEpisode:
    """One client episode: its task, seed, noise, and every request it made."""

    task: str
    group: str
    instruction: str
    episode: int
    seed: int
    budget: Budget | None
    """The episode's fixed budget; None when a controller chooses per chunk."""
    noise: Any = field(default=None, repr=False)
    handle: Any = field(default=None, repr=False)
    requests: list[dict] = field(default_factory=list)
    """Per request: ``chunk``, ``budgets`` ("V,A,D" of every run), ``ms``, ``gflops``."""

    @property
    def latency_ms(self) -> float | None:
        """Median wall time of a request (what the store keeps per episode)."""
        return statistics.median(r["ms"] for r in self.requests) if self.requests else None

    def gflops_per_chunk(self) -> float | None:
        values = [r["gflops"] for r in self.requests if r["gflops"] is not None]
        return sum(values) / len(values) if values and len(values) == len(self.requests) else None


class ServedPolicy:
    """The exit-enabled policy loaded once, answering chunks for any number of client episodes."""

    def __init__(self, request: ServeRequest) -> None:
        from eebench import mode as modes
        from eebench.envs.observations import apply_rename_map
        from eebench.policies.exited import ExitedPolicy

        self.request = request.check()
        self.mode = modes.check(request.mode)
        self.ep = ExitedPolicy.load(request.policy, exits=request.exits, device=request.device)
        apply_rename_map(self.ep.loaded.preprocessor, dict(request.rename_map))
        self.fixed: Budget | None = None
        self.budget_map: dict[str, Budget] | None = None
        self.budget_map_benchmark: str | None = None
        self.controller = None
        if request.controller is not None:
            from eebench.controllers import parse_controller

            self.controller = parse_controller(request.controller).bind(self.ep)
        elif request.budget_map is not None:
            from eebench.select import load_budget_map

            bmap = load_budget_map(request.budget_map)
            self.budget_map = {t: self.ep.budget(b) for t, b in bmap.budgets.items()}
            self.budget_map_benchmark = bmap.benchmark
        else:
            self.fixed = self.ep.budget(request.vad) if request.vad else self.ep.full_budget
        self._flops: dict[tuple, float | None] = {}
        self._cuda = next(self.ep.policy.parameters()).device.type == "cuda"

    # --- identity (what the stored key holds) ---
    @property
    def policy_id(self) -> str:
        return self.ep.policy_id()

    @property
    def exits_id(self) -> str:
        return self.ep.exits_id()

    @property
    def controller_spec(self) -> str:
        from eebench.store import STATIC_CONTROLLER

        return self.controller.spec if self.controller is not None else STATIC_CONTROLLER

    def describe(self) -> dict:
        """JSON-ready: what is served (for provenance and the startup line)."""
        out = {
            "policy": self.request.policy,
            "policy_id": self.policy_id,
            "exits_id": self.exits_id,
            "mode": self.mode,
            "seed": self.request.seed,
            "device": self.request.device,
        }
        if self.controller is not None:
            out |= {"controller": self.controller.spec, "controller_params": self.controller.params()}
        elif self.budget_map is not None:
            out |= {
                "budget_map": self.request.budget_map,
                "budgets": {t: b.as_list() for t, b in self.budget_map.items()},
            }
        else:
            out |= {"budget": self.fixed.as_list()}
        return out

    @property
    def chunk_steps(self) -> int:
        """Actions a client executes per chunk (the policy's ``n_action_steps``)."""
        return int(self.ep.policy.config.n_action_steps)

    # --- episodes ---
    def budget_for(self, task: str) -> Budget | None:
        """The fixed budget of an episode of ``task``; None under a controller."""
        if self.controller is not None:
            return None
        if self.budget_map is not None:
            if task not in self.budget_map:
                raise EEBenchError(
                    f"budget map {self.request.budget_map} has no budget for {task}; "
                    "make one that covers it with `eebench best`"
                )
            return self.budget_map[task]
        return self.fixed

    def start_episode(self, task: str, group: str, instruction: str, episode: int) -> ServedEpisode:
        """A new episode: seed ``--seed + episode``, its noise generator, and (under a controller) its handle."""
        from eebench.envs.rollout import EpisodeNoise

        seed = self.request.seed + int(episode)
        handle = None
        if self.controller is not None:
            from eebench.controllers.runtime import ControlledHandle

            handle = ControlledHandle(self.ep, self.controller, mode=self.mode)
            handle.task, handle.instruction = task, instruction
            handle.start_episode()
        return ServedEpisode(
            task,
            group,
            instruction,
            int(episode),
            seed,
            self.budget_for(task),
            EpisodeNoise.for_policy(self.ep.policy, [seed]),
            handle,
        )

    def chunk(self, episodes: list[ServedEpisode], batch: dict):
        """One action chunk per episode (rows of the preprocessed ``batch``), before the postprocessor.

        Episodes at one fixed budget run as one batch; controller episodes run one at a time (each
        chooses its own budgets). Each episode's next noise draw is used, and each request recorded.
        """
        import torch

        if len(episodes) > 1 and (any(e.budget is None for e in episodes) or len({e.budget for e in episodes}) > 1):
            rows = [self.chunk([e], row) for e, row in zip(episodes, split_batch(batch, len(episodes)))]
            return torch.cat(rows)
        noise = torch.cat([e.noise.draw() for e in episodes]) if episodes[0].noise is not None else None
        t0 = time.perf_counter()
        handle = episodes[0].handle
        if handle is not None:
            before = dict(handle.episode_stats.runs)
            actions = handle.next_chunk(batch, noise)
            runs = [b for b, n in handle.episode_stats.runs.items() for _ in range(n - before.get(b, 0))]
        else:
            actions = self.ep.predict_action_chunk(batch, episodes[0].budget, noise=noise, mode=self.mode)
            runs = [episodes[0].budget]
        if self._cuda:
            torch.cuda.synchronize()
        ms = 1000.0 * (time.perf_counter() - t0)
        lang = batch[LANG_TOKENS_KEY].shape[-1] if LANG_TOKENS_KEY in batch else None
        gflops = [self.gflops(b, lang) for b in runs]
        for e in episodes:
            e.requests.append(
                {
                    "chunk": len(e.requests),
                    "budgets": [",".join(map(str, b.as_list())) for b in runs],
                    "ms": round(ms, 3),
                    "gflops": None if None in gflops else round(sum(gflops), 4),
                }
            )
        return actions

    def gflops(self, budget: Budget, lang_tokens: int | None) -> float | None:
        """Analytic GFLOPs of one run of ``budget`` in this mode (None: no formula or no token count)."""
        if lang_tokens is None:
            return None
        key = (budget, lang_tokens)
        if key not in self._flops:
            from eebench.profiling.analytic import mode_flops

            count = mode_flops(self.ep, budget, int(lang_tokens), self.mode)
            self._flops[key] = None if count is None else count["total"] * 1e-9
        return self._flops[key]
