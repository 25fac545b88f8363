"""The exit-enabled policy: a frozen lerobot policy that runs any compute budget (V, A, D).

    >>> import torch
    >>> from eebench import Budget
    >>> from eebench.policies.exited import ExitedPolicy
    >>> ep = ExitedPolicy.load("smolvla-tiny")            # preset, hub id or checkpoint dir
    >>> ep.backbone_depth, ep.vlm_exits, ep.expert_exits
    (8, [2, 4, 6], [2, 4, 6])
    >>> batch = ep.sample_batch()                          # or: ep.loaded.preprocessor(observation)
    >>> noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    >>> ep.predict_action_chunk(batch, Budget(4, 6, 3), noise=noise).shape
    torch.Size([1, 10, 4])

The lerobot policy is never changed: ``use_budget`` installs a budgeted ``sample_actions`` on
the model for the duration of a ``with`` block, so lerobot's own ``select_action`` /
``predict_action_chunk`` (and lerobot-eval style loops) run at that budget. Exits are the only
trainable parameters and live in their own small checkpoint (``save_exits`` / ``load_exits``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path

import torch
from torch import nn

from eebench import __version__
from eebench import mode as modes
from eebench.budget import Budget, sweep_budgets
from eebench.errors import EEBenchError
from eebench.mode import DEFAULT_MODE, Mode
from eebench.policies.adapter import RunOptions, adapter_for
from eebench.policies.exits_files import (  # noqa: F401  (re-exported: the checkpoint's files and their checks)
    EXITS_FORMAT,
    EXITS_META,
    EXITS_WEIGHTS,
    check_exits_base,
    exits_weight_names,
    exits_weights_hash,
    read_exits_meta,
)
from eebench.policies.load import LoadedPolicy, load_policy, state_dict_hash, weights_revision
from eebench.provenance import name_policy_id


class ExitSet(nn.Module):
    """Exit Transformers keyed by depth: ``vlm[str(V)]`` and ``expert[str(A)]``."""

    def __init__(self) -> None:
        super().__init__()
        self.vlm = nn.ModuleDict()
        self.expert = nn.ModuleDict()

    @property
    def vlm_depths(self) -> list[int]:
        return sorted(int(k) for k in self.vlm)

    @property
    def expert_depths(self) -> list[int]:
        return sorted(int(k) for k in self.expert)

    def vlm_exit(self, depth: int) -> nn.Module:
        return self.vlm[str(depth)]

    def expert_exit(self, depth: int) -> nn.Module:
        return self.expert[str(depth)]

    def content_hash(self) -> str:
        return state_dict_hash(self.state_dict())


class ExitedPolicy:
    """A frozen lerobot policy plus Exit Transformers, run at a Budget(V, A, D)."""

    def __init__(self, loaded: LoadedPolicy, vlm_exits=None, expert_exits=None) -> None:
        self.loaded = loaded
        self.policy = loaded.policy
        self.adapter = adapter_for(loaded.family, loaded.policy)
        preset = loaded.preset
        if vlm_exits is None:
            vlm_exits = preset.vlm_exits if preset else self.adapter.default_exit_depths(self.backbone_depth)
        if expert_exits is None:
            expert_exits = preset.expert_exits if preset else self.adapter.default_exit_depths(self.expert_depth)
        vlm_exits, expert_exits = sorted(vlm_exits), sorted(expert_exits)
        self._check_depths("VLM", vlm_exits, self.backbone_depth)
        self._check_depths("expert", expert_exits, self.expert_depth)
        self.exits = ExitSet()
        for depth in vlm_exits:
            self.exits.vlm[str(depth)] = self.adapter.new_vlm_exit(depth)
        for depth in expert_exits:
            self.exits.expert[str(depth)] = self.adapter.new_expert_exit(depth)
        self.exits.to(next(self.policy.parameters()).device)
        self.exits_source: str | None = None  # where trained exits came from; None = fresh copies

    # --- construction ---
    @classmethod
    def load(cls, source: str, exits: str | Path | None = None, device: str = "cpu", meta: bool = False,
             vlm_exits=None, expert_exits=None) -> ExitedPolicy:
        """Load a policy (preset, hub id, directory) and attach exits (fresh copies, or a checkpoint)."""
        if exits is not None:  # read first: a wrong path fails before a model is built
            meta_json = read_exits_meta(exits)
            exits_weight_names(exits)
            vlm_exits, expert_exits = meta_json["vlm_exits"], meta_json["expert_exits"]
        loaded = load_policy(source, device=device, meta=meta)
        if meta:
            with torch.device("meta"):
                ep = cls(loaded, vlm_exits, expert_exits)
        else:
            ep = cls(loaded, vlm_exits, expert_exits)
        if exits is not None:
            ep.load_exits(exits)
        return ep

    @staticmethod
    def _check_depths(kind: str, depths, full: int) -> None:
        bad = [d for d in depths if not 1 <= d < full]
        if bad:
            raise EEBenchError(f"{kind} exit depths {bad} are impossible: exits go at depths 1..{full - 1} of {full}")

    # --- the lerobot policy's processors, so an ExitedPolicy drives lerobot-style loops directly ---
    @property
    def preprocessor(self):
        return self.loaded.preprocessor

    @property
    def postprocessor(self):
        return self.loaded.postprocessor

    # --- geometry ---
    @property
    def backbone_depth(self) -> int:
        return self.adapter.backbone_depth

    @property
    def expert_depth(self) -> int:
        return self.adapter.expert_depth

    @property
    def vlm_exits(self) -> list[int]:
        return self.exits.vlm_depths

    @property
    def expert_exits(self) -> list[int]:
        return self.exits.expert_depths

    @property
    def full_budget(self) -> Budget:
        return Budget(self.backbone_depth, self.expert_depth, self.adapter.default_steps)

    def budget(self, spec: str | Budget) -> Budget:
        """Parse (if needed) and validate a budget against this policy's depths and exits."""
        budget = Budget.parse(spec) if isinstance(spec, str) else spec
        return budget.validate(self.backbone_depth, self.expert_depth, self.vlm_exits, self.expert_exits)

    def budgets(self, sweep: str = "grid", steps=(1, 2, 3, 5, 10)) -> list[Budget]:
        """Single-axis sweeps (``v``, ``a``, ``d``) or every combination (``grid``), full budget first."""
        return sweep_budgets(self.full_budget, self.vlm_exits, self.expert_exits, sweep, steps)

    # --- running ---
    @contextlib.contextmanager
    def use_budget(self, budget: str | Budget, mode: Mode = DEFAULT_MODE):
        """Within the block, the lerobot policy's own inference runs at ``budget`` in ``mode``
        (:mod:`eebench.mode`: ``exits``, ``truncate`` or ``no-kv-synthesis``)."""
        budget = self.budget(budget)
        sampler = self.adapter.budget_sampler(budget, self.exits, run_options(mode))
        restore = self.adapter.install_sampler(sampler)
        try:
            yield budget
        finally:
            restore()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, budget: str | Budget | None = None, noise=None,
                             mode: Mode = DEFAULT_MODE) -> torch.Tensor:
        """One action chunk at ``budget`` (default: full) in ``mode`` through lerobot's ``predict_action_chunk``."""
        with self.use_budget(budget or self.full_budget, mode=mode):
            return self.policy.predict_action_chunk(batch, noise=noise)

    @contextlib.contextmanager
    def chunk(self, batch: dict, noise=None, mode: Mode = DEFAULT_MODE):
        """Within the block, ``run(budget)`` computes one chunk's actions at any budgets, sharing their work.

        Every run sees ``batch`` and ``noise`` (default: one draw of lerobot's ``sample_noise``,
        from the global RNG) and returns what ``predict_action_chunk(batch, budget, noise=noise)``
        (in ``mode``) returns, bit for bit; what the runs have in common is computed once
        (:mod:`eebench.policies.chunk`), and ``runs`` records what each computed and reused.

            >>> with ep.chunk(batch, noise) as c:                                  # doctest: +SKIP
            ...     a1, a2 = c.run(Budget(8, 8, 1)), c.run(Budget(8, 8, 2))        # a2 pays one step
        """
        if noise is None:
            device = next(self.policy.parameters()).device
            noise = torch.normal(mean=0.0, std=1.0, size=self.noise_shape(len(next(iter(batch.values())))),
                                 dtype=torch.float32, device=device)
        chunk = Chunk(self, batch, noise, run_options(mode))
        try:
            yield chunk
        finally:
            chunk.close()

    @property
    def default_lang_tokens(self) -> int:
        """The prompt length ``eebench profile`` counts unless told (``--lang-tokens``): the preset's,
        else the tokenizer's maximum (lerobot pads every prompt to it)."""
        preset = self.loaded.preset
        return preset.lang_tokens if preset else self.policy.config.tokenizer_max_length

    def sample_batch(self, batch_size: int = 1, lang_tokens: int | None = None, seed: int = 0) -> dict:
        return self.adapter.sample_batch(batch_size, lang_tokens, seed)

    def noise_shape(self, batch_size: int = 1) -> tuple[int, ...]:
        return self.adapter.noise_shape(batch_size)

    # --- parameters ---
    def parameter_counts(self) -> dict:
        base = sum(p.numel() for p in self.policy.parameters())
        vlm = {d: sum(p.numel() for p in self.exits.vlm_exit(d).parameters()) for d in self.vlm_exits}
        expert = {d: sum(p.numel() for p in self.exits.expert_exit(d).parameters()) for d in self.expert_exits}
        added = sum(vlm.values()) + sum(expert.values())
        return {
            "base": base,
            "vlm_exits": vlm,
            "expert_exits": expert,
            "added": added,
            "added_percent": 100.0 * added / base,
        }

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.exits.parameters() if p.requires_grad]

    # --- exits checkpoints ---
    def base_identity(self) -> dict:
        """What exits are tied to: the base policy's id, revision and weights hash."""
        state = self.policy.state_dict()
        meta_device = any(t.device.type == "meta" for t in state.values())
        return {
            "base_policy": self.loaded.source,
            "base_revision": self.loaded.revision,
            "base_family": self.loaded.family,
            "base_structure_hash": self.structure_hash(),
            "base_weights_hash": None if meta_device else state_dict_hash(state),
        }

    def structure_hash(self) -> str:
        """The base policy's architecture: sha256 over its tensors' names and shapes, 16 hex digits."""
        state = self.policy.state_dict()
        return hashlib.sha256(json.dumps(sorted((k, list(v.shape)) for k, v in state.items())).encode()).hexdigest()[
            :16
        ]

    def policy_id(self) -> str:
        """The identity of the base weights, which keys episodes and profiles in the results store.

        A preset's fingerprint, or a checkpoint's ``model.safetensors`` hash together with the hash of
        what else it carries that changes actions (``config.json``'s behaviour fields, the processors:
        :func:`eebench.policies.load.checkpoint_revision`), so a checkpoint retrained or reconfigured at
        the same path gets new rows; else the hash of the loaded state dict; only a policy loaded
        without weights (meta) and without either falls back to its name.
        """
        if self.loaded.revision:
            return self.loaded.revision
        weights = self.base_identity()["base_weights_hash"]
        return f"weights:{weights}" if weights else name_policy_id(self.loaded.source)

    def exits_id(self) -> str:
        """A short id for the attached exits: the checkpoint's content hash, or 'untrained'."""
        if self.exits_source is None:
            return "untrained"
        return "exits:" + self._exits_hash

    def save_exits(self, directory: str | Path, extra: dict | None = None) -> Path:
        """Write ``exits.safetensors`` and ``exits.json`` atomically into ``directory``."""
        from safetensors.torch import save_file

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().to("cpu").contiguous() for k, v in self.exits.state_dict().items()}
        tmp_weights = directory / (EXITS_WEIGHTS + ".tmp")
        save_file(tensors, str(tmp_weights))
        meta = {
            "format": EXITS_FORMAT,
            "eebench_version": __version__,
            "vlm_exits": self.vlm_exits,
            "expert_exits": self.expert_exits,
            "exits_hash": self.exits.content_hash(),
            **self.base_identity(),
            **(extra or {}),
        }
        tmp_meta = directory / (EXITS_META + ".tmp")
        tmp_meta.write_text(json.dumps(meta, indent=2))
        tmp_weights.replace(directory / EXITS_WEIGHTS)
        tmp_meta.replace(directory / EXITS_META)
        return directory

    def load_exits(self, directory: str | Path) -> None:
        """Load exit weights saved for this same base policy; refuse another base policy."""
        from safetensors.torch import load_file

        meta = read_exits_meta(directory)
        mine = self.base_identity()
        check_exits_base(meta, mine["base_family"], mine["base_structure_hash"], directory, self.loaded.source)
        theirs_w, mine_w = meta.get("base_weights_hash"), mine["base_weights_hash"]
        same_weights = weights_revision(meta.get("base_revision")) == weights_revision(self.loaded.revision)
        if theirs_w and mine_w is None and not same_weights:
            # On the meta device there are no weights to hash: a preset's weights follow from its
            # fingerprint, so only exits made elsewhere need the real weights built to compare.
            from eebench.policies.load import load_policy

            mine_w = load_policy(self.loaded.source).weights_hash()
        if theirs_w and mine_w and theirs_w != mine_w:
            raise EEBenchError(
                f"exits in {directory} were made for {meta.get('base_policy')!r} (weights {theirs_w}), "
                f"not for {self.loaded.source!r} (weights {mine_w}); distil exits for this policy"
            )
        if meta["vlm_exits"] != self.vlm_exits or meta["expert_exits"] != self.expert_exits:
            raise EEBenchError(
                f"exits in {directory} are at VLM {meta['vlm_exits']} / expert {meta['expert_exits']}, "
                f"this policy has VLM {self.vlm_exits} / expert {self.expert_exits}: give --vlm-exits/--expert-exits "
                f"as the exits have them, or distil exits at these depths"
            )
        weights = Path(directory) / EXITS_WEIGHTS
        device = next(self.policy.parameters()).device
        # the id is the weights file's content hash (read from the file, so a meta-device load names
        # the same exits); for an untouched folder it is the exits_hash recorded when it was saved
        self._exits_hash = exits_weights_hash(directory)
        self.exits_source = str(directory)
        if device.type != "meta":
            try:
                state = load_file(str(weights), device=str(device))
            except Exception as err:  # a missing, truncated or foreign file: safetensors' own classes vary
                raise EEBenchError(
                    f"cannot read exit weights {weights} ({type(err).__name__}: "
                    f"{str(err).splitlines()[0] if str(err) else ''}); "
                    "distil the exits again or restore the checkpoint"
                ) from None
            try:
                self.exits.load_state_dict(state)
            except RuntimeError as err:
                raise EEBenchError(f"exit weights {weights} do not match {EXITS_META} ({str(err).splitlines()[0]}); "
                                   "distil the exits again or restore the checkpoint") from None


class Chunk:
    """One chunk's runs over a shared cache (``ExitedPolicy.chunk``): ``run(budget)`` and ``runs``."""

    def __init__(self, exited: ExitedPolicy, batch: dict, noise, options: RunOptions) -> None:
        from eebench.policies.chunk import ChunkCache

        self.exited, self.batch, self.noise = exited, batch, noise
        self.cache = ChunkCache(exited.adapter, exited.exits, options)
        self._open = True

    @property
    def runs(self):
        """:class:`eebench.policies.chunk.RunWork` per run, in order."""
        return self.cache.runs

    @torch.no_grad()
    def run(self, budget: str | Budget) -> torch.Tensor:
        """The chunk's actions at ``budget``: lerobot's ``predict_action_chunk`` over the shared cache."""
        import time

        if not self._open:
            raise RuntimeError("Chunk.run after its `with ep.chunk(...)` block ended")
        budget = self.exited.budget(budget)
        t0 = time.perf_counter()
        if budget in self.cache.actions:  # the same budget again: nothing to compute
            self.cache.record(budget, self.cache.actions[budget], time.perf_counter() - t0)
            return self.cache.actions[budget]
        restore = self.exited.adapter.install_sampler(self.cache.sampler(budget))
        try:
            actions = self.exited.policy.predict_action_chunk(self.batch, noise=self.noise)
        finally:
            restore()
        if actions.device.type == "cuda":
            torch.cuda.synchronize()
        self.cache.record(budget, actions, time.perf_counter() - t0, self.cache.take_work())
        return actions

    def close(self) -> None:
        self._open = False


def run_options(mode: Mode) -> RunOptions:
    """What ``mode`` asks of the family's sampler: the one place a mode becomes the adapter's options.

    >>> run_options("truncate")
    RunOptions(kv_synthesis=True, truncate=True)
    """
    return RunOptions(kv_synthesis=modes.kv_synthesis(mode), truncate=modes.truncate(mode))
