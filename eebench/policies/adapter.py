"""The seam between family-neutral eebench and one policy family's lerobot internals.

Everything outside ``eebench/policies/<family>/`` talks to a policy through this interface: the
exit-enabled policy, profiling, verification and distillation. How a budget (V, A, D) runs is
written once here, as template methods over small per-family hooks:

* prefix: the family's ``embed_prefix`` (lerobot's), then ``run_backbone`` with the backbone limited
  to V layers (``limit_backbone``) and P_V read by a pre-hook on the backbone's final norm;
* VLM exit: when V < A, ET_V over P_V (``vlm_exit_forward``), then **KV-cache synthesis** writes the
  K/V of layers V < i <= A (``synthesise_kv``: layer i's own norm, k/v projections and RoPE), or
  the ablation runs those layers (``run_backbone_layers``); ``truncate`` skips ET_V;
* denoising: lerobot's ``euler_integrate`` with D steps over the family's ``denoise`` (lerobot's
  ``denoise_step``), the expert limited to A layers (``limit_expert``) and, when A is an exit, a
  pre-hook on the expert's final norm routing S_A through ET_A (``expert_exit_forward``) first.

The runs of one chunk (one observation, one noise draw) share that work through a chunk cache
beside this module (``eebench.policies.chunk``), written once for every family over the same hooks.

Distillation (``distil_forward``) and sample inputs (``sample_batch``) are written once too.
A family lives in ``eebench/policies/<family>/`` (``presets``, ``build``, ``checkpoint``,
``adapter``; see docs/adding-a-family.md); its adapter class is registered with
``@register_adapter`` under the lerobot policy type it wraps.

    >>> from eebench.policies.adapter import families
    >>> sorted(families())
    ['pi0', 'pi05', 'smolvla']
"""

from __future__ import annotations

import abc
import contextlib
import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from eebench.errors import EEBenchError, unknown

if TYPE_CHECKING:
    import torch
    from torch import nn

    from eebench.budget import Budget

ADAPTERS: dict[str, type[FamilyAdapter]] = {}


def register_adapter(cls: type[FamilyAdapter]) -> type[FamilyAdapter]:
    """Register an adapter class under its ``family`` (decorator); a second one of that name is refused."""
    if cls.family in ADAPTERS and ADAPTERS[cls.family] is not cls:
        raise ValueError(
            f"an adapter for family {cls.family!r} is already registered ({ADAPTERS[cls.family].__qualname__})"
        )
    ADAPTERS[cls.family] = cls
    return cls


def families() -> list[str]:
    """Every family package under ``eebench/policies`` (a sub-package with ``presets`` and ``adapter``)."""
    root = Path(__file__).parent
    return sorted(
        m.name for m in pkgutil.iter_modules([str(root)])
        if m.ispkg and (root / m.name / "presets.py").is_file() and (root / m.name / "adapter.py").is_file()
    )


def family_module(family: str, concept: str):
    """``eebench.policies.<family>.<concept>`` (``build``, ``checkpoint``, ``adapter``), imported on demand."""
    if family not in families():
        raise unknown("policy family", family, families())
    return importlib.import_module(f"eebench.policies.{family}.{concept}")


def adapter_class(family: str) -> type[FamilyAdapter]:
    """The adapter class registered for ``family`` (its module imported on demand)."""
    if family not in ADAPTERS:
        family_module(family, "adapter")
    return ADAPTERS[family]


def adapter_for(family: str, policy) -> FamilyAdapter:
    return adapter_class(family)(policy)


@dataclass(frozen=True)
class RunOptions:
    """How a budget is executed.

    kv_synthesis: synthesise prefix K/V of backbone layers V < i <= A from the VLM exit's output
        (the paper's method); False runs those backbone layers on it instead (the "w/o" ablation).
    truncate: layer truncation (the paper's baseline): no Exit Transformers, the intermediate state
        is used as it is.
    """

    kv_synthesis: bool = True
    truncate: bool = False


@dataclass
class Prefix:
    """The prefix of one model call, as the family's lerobot code builds it."""

    embs: torch.Tensor  # (B, M, d_b) embeddings fed to the backbone's first layer
    pad_masks: torch.Tensor  # (B, M) valid prefix tokens
    attention: torch.Tensor  # the attention mask the family's backbone call takes (2-D bool or 4-D additive)
    position_ids: torch.Tensor  # (B, M) cumsum(pad) - 1, the RoPE positions
    state: torch.Tensor | None = None  # the robot state, for families whose suffix embeds it (pi0)


@dataclass
class DistilOutputs:
    """One distillation forward at (x_t, tau): teacher targets and every exit's prediction."""

    v_teacher: torch.Tensor  # full-depth velocity, (B, H, action_dim)
    u_target: torch.Tensor  # flow-matching target eps - A_t
    v_vlm: dict[int, torch.Tensor]  # V -> velocity with the backbone exiting at V (expert at full depth)
    p_vlm: dict[int, torch.Tensor]  # V -> exit output P~_V, (B, M, d_b) (padded tokens: see prefix_mask)
    p_last: torch.Tensor  # P_N, the backbone's last layer output (teacher features)
    prefix_mask: torch.Tensor  # (B, M) valid prefix tokens
    v_expert: dict[int, torch.Tensor]  # A -> velocity with the expert exiting at A (backbone at full depth)


class FamilyAdapter(abc.ABC):
    """Family-specific hooks on one frozen lerobot policy, and the budget's control flow over them."""

    family: ClassVar[str]
    paper_exit_fractions: ClassVar[tuple[float, ...]]
    """The paper's exit depths for this family (Table "Training hyperparameters"), as fractions of
    the backbone's depth N, so they resolve on any size of the family (:meth:`paper_exit_depths`)."""
    prompt_padded: ClassVar[bool] = False  # sample prompts padded to tokenizer_max_length (lerobot's processor does)
    first_token_id: ClassVar[int] = 0  # sample language ids from here (past the special tokens)

    def __init__(self, policy) -> None:
        self.policy = policy
        self.model = policy.model

    # --- geometry ---
    # A family's __init__ sets ``self.text`` (the backbone decoder) and ``self.expert`` (the action
    # expert's decoder), each with ``.layers`` and a final ``.norm``, and ``self.with_expert``
    # (lerobot's two-stream model, whose ``forward`` runs the prefix and fills the K/V cache).
    text: Any
    expert: Any
    with_expert: Any

    @property
    def backbone_layers(self) -> nn.ModuleList:
        return self.text.layers

    @property
    def expert_layers(self) -> nn.ModuleList:
        return self.expert.layers

    @property
    def backbone_norm(self) -> nn.Module:
        """The backbone's final norm: its input is the residual stream P_V."""
        return self.text.norm

    @property
    def expert_norm(self) -> nn.Module:
        """The expert's final norm: S_A is routed through ET_A by a pre-hook on it."""
        return self.expert.norm

    @property
    @abc.abstractmethod
    def default_steps(self) -> int:
        """D of the stock policy (its config's number of Euler steps)."""

    @property
    def backbone_depth(self) -> int:
        return len(self.backbone_layers)

    @property
    def expert_depth(self) -> int:
        return len(self.expert_layers)

    # --- exits (hooks) ---
    @classmethod
    def paper_exit_depths(cls, depth: int) -> list[int]:
        """The paper's exit depths for a policy of this family with ``depth`` layers (1..depth-1, distinct)."""
        return sorted({min(depth - 1, max(1, round(f * depth))) for f in cls.paper_exit_fractions})

    def default_exit_depths(self, depth: int) -> tuple[int, ...]:
        """Exit depths for a checkpoint that names none: the paper's quarters (16 -> 4, 8, 12)."""
        return tuple(sorted({max(1, round(depth * q / 4)) for q in (1, 2, 3)} - {depth}))

    @abc.abstractmethod
    def new_vlm_exit(self, depth: int) -> nn.Module:
        """A fresh VLM Exit Transformer for depth V: a copy of the backbone layer at that depth."""

    @abc.abstractmethod
    def new_expert_exit(self, depth: int) -> nn.Module:
        """A fresh expert Exit Transformer for depth A."""

    @abc.abstractmethod
    def vlm_exit_forward(self, block, p_v, prefix: Prefix):
        """ET_V over the prefix (bidirectional among valid tokens)."""

    @abc.abstractmethod
    def expert_exit_forward(self, block, s_a, condition=None):
        """ET_A over the suffix tokens (causal); ``condition``: the expert's norm conditioning, if any."""

    # --- one forward's pieces (hooks) ---
    @abc.abstractmethod
    def embed_prefix(self, images, img_masks, tokens, masks, state=None) -> Prefix:
        """The prefix as lerobot's ``sample_actions`` builds it from its arguments."""

    @abc.abstractmethod
    def batch_prefix(self, batch: dict) -> Prefix:
        """The prefix of a preprocessed batch (the policy's own image and state preparation)."""

    @abc.abstractmethod
    def limit_backbone(self, depth: int) -> contextlib.AbstractContextManager:
        """Within the block, lerobot's backbone call runs only its first ``depth`` layers."""

    @abc.abstractmethod
    def limit_expert(self, depth: int) -> contextlib.AbstractContextManager:
        """Within the block, lerobot's expert call runs only its first ``depth`` layers."""

    def backbone_forward(self, prefix: Prefix):
        """lerobot's prefix call (fills and returns the K/V cache of the layers it runs)."""
        _, cache = self.with_expert.forward(
            attention_mask=prefix.attention, position_ids=prefix.position_ids, past_key_values=None,
            inputs_embeds=[prefix.embs, None], use_cache=True,
        )
        return cache

    @abc.abstractmethod
    def run_backbone_layers(self, p, prefix: Prefix, cache, start: int, stop: int):
        """Backbone layers ``start..stop-1`` (0-based) on ``p``, storing their K/V in ``cache``."""

    @abc.abstractmethod
    def synthesise_kv(
        self, layer: int, hidden: torch.Tensor, position_ids: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prefix K/V of backbone layer ``layer`` (1-based) made from ``hidden``, (B, M, kv_heads, head_dim)."""

    @abc.abstractmethod
    def layer_kv(
        self, layer: int, hidden: torch.Tensor, position_ids: torch.Tensor, pad_masks: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The K/V that backbone layer ``layer`` itself computes from ``hidden`` (lerobot's own code)."""

    @abc.abstractmethod
    def denoise(self, prefix: Prefix, cache, x_t, timestep):
        """One velocity evaluation: lerobot's ``denoise_step`` over ``cache``."""

    def expert_condition(self, prefix: Prefix, x_t, timestep):
        """What the expert's norms are conditioned on (pi0.5: adaRMS on the time); None: nothing."""
        return None

    @abc.abstractmethod
    def expert_head(self, s, condition=None):
        """The expert's final norm and the action projection on the last H suffix tokens of ``s``."""

    def cast(self, dtype, exits) -> None:
        """Run the policy (and its exits) in ``dtype`` the way the family's checkpoints do.

        Default: every parameter. A family whose lerobot code keeps some parts in float32
        (SmolVLA: only the VLM is bfloat16) overrides this.
        """
        self.policy.to(dtype)
        exits.to(dtype)

    def phase_hooks(self):
        """A context manager: while active, phases that lerobot's own code runs are reported too.

        The budget sampler marks the phases it runs itself (``eebench.phases.phase``: prefix,
        backbone, vlm_exit, kv_synthesis, denoising, expert, expert_exit). Parts that only lerobot
        calls (the vision tower, the action projections, the backbone's final norm) need module
        hooks or method shadowing; an adapter installs them here and removes them on exit.
        Default: no hooks, so those parts are attributed to the enclosing phase.
        """
        return contextlib.nullcontext()

    def analytic_flops(self, budget: Budget, lang_tokens: int, kv_synthesis: bool = True) -> dict | None:
        """FLOPs per phase of ``budget`` from the geometry (a check on the counted ones); None: no formula."""
        return None

    # --- the budget's control flow (template methods) ---
    def run_backbone(self, prefix: Prefix, depth: int):
        """Backbone layers 1..depth over the prefix (lerobot's call); returns (P_depth, cache)."""
        from eebench.phases import phase
        from eebench.policies.hooks import capture_input

        with self.limit_backbone(depth), capture_input(self.backbone_norm) as p, phase("backbone"):
            cache = self.backbone_forward(prefix)
        return p.value, cache

    def write_synthesised_kv(self, cache, p, position_ids, start: int, stop: int) -> None:
        """K/V of backbone layers ``start < i <= stop`` synthesised from ``p`` into ``cache``."""
        for index in range(start, stop):
            keys, values = self.synthesise_kv(index + 1, p, position_ids)
            cache.update(keys.transpose(1, 2), values.transpose(1, 2), index)

    def prefix_pass(self, budget: Budget, exits, options: RunOptions, prefix: Prefix):
        """Prefix to depth V, then the VLM exit and the K/V of layers V < i <= A. Returns the cache.

        One implementation with the chunk cache's (:meth:`eebench.policies.chunk.ChunkCache.prefix_cache`).
        """
        from eebench.policies.chunk import PHASES, ChunkCache

        chunk = ChunkCache(self, exits, options)
        chunk.prefix = prefix
        return chunk.prefix_cache(budget, dict.fromkeys(PHASES, 0))

    @contextlib.contextmanager
    def expert_to_depth(self, a: int, exits, options: RunOptions):
        """Denoising with the expert limited to A layers, its output routed through ET_A."""
        from eebench.phases import phase

        with contextlib.ExitStack() as stack:
            stack.enter_context(self.limit_expert(a))
            if a < self.expert_depth and not options.truncate:
                block = exits.expert_exit(a)

                def route(_module, args):
                    condition = args[1] if len(args) > 1 else None
                    with phase("expert_exit"):
                        return (self.expert_exit_forward(block, args[0], condition), *args[1:])

                handle = self.expert_norm.register_forward_pre_hook(route)
                stack.callback(handle.remove)
            yield

    def budget_sampler(self, budget: Budget, exits, options: RunOptions) -> Callable[..., Any]:
        """A drop-in for the lerobot model's ``sample_actions`` that runs ``budget``.

        lerobot's signatures differ only in whether the state comes before ``noise`` (SmolVLA, pi0)
        or not (pi0.5, whose state is in the prompt); ``num_steps`` (the stock D) is replaced by the
        budget's D. Each call is a chunk of its own: the same code as a shared chunk
        (:class:`eebench.policies.chunk.ChunkCache`) over a fresh cache, so nothing is shared
        between calls (observations) and a shared run equals a fresh one bit for bit.
        """
        from eebench.policies.chunk import ChunkCache

        def sample_actions(*args, **kwargs):
            return ChunkCache(self, exits, options).sampler(budget)(*args, **kwargs)

        return sample_actions

    def install_sampler(self, sampler) -> Callable[[], None]:
        """Install ``sampler`` on the lerobot model; return a function that restores the stock one."""
        from eebench.policies.hooks import shadow_attribute

        return shadow_attribute(self.model, "sample_actions", sampler)

    # --- inputs ---
    def sample_batch(self, batch_size: int = 1, lang_tokens: int | None = None, seed: int = 0) -> dict:
        """A preprocessed model input for checks and profiling: images in [0, 1] for every camera
        (absent cameras are left to lerobot, which feeds them as masked -1 images), a state in
        [-1, 1], and ``lang_tokens`` valid language tokens (default: ``tokenizer_max_length``).
        A family whose processor pads prompts to ``tokenizer_max_length`` (``prompt_padded``) gets
        them padded so, the first ``lang_tokens`` valid.
        """
        import torch
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

        cfg = self.policy.config
        gen = torch.Generator().manual_seed(seed)
        device = next(self.policy.parameters()).device
        batch = {}
        for key, feature in cfg.image_features.items():
            if ".empty_camera_" not in key:
                batch[key] = torch.rand(batch_size, *feature.shape, generator=gen)
        batch[OBS_STATE] = torch.rand(batch_size, cfg.robot_state_feature.shape[0], generator=gen) * 2 - 1
        n = lang_tokens or cfg.tokenizer_max_length
        total = cfg.tokenizer_max_length if self.prompt_padded else n
        n = min(n, total)
        vocab = self.backbone_vocab()
        tokens = torch.randint(
            self.first_token_id, max(self.first_token_id + 1, vocab), (batch_size, total), generator=gen
        )
        mask = torch.zeros(batch_size, total, dtype=torch.bool)
        mask[:, :n] = True
        batch[OBS_LANGUAGE_TOKENS] = torch.where(mask, tokens, torch.zeros_like(tokens))
        batch[OBS_LANGUAGE_ATTENTION_MASK] = mask
        return {k: v.to(device) for k, v in batch.items()}

    @abc.abstractmethod
    def backbone_vocab(self) -> int:
        """How many token ids ``sample_batch`` may draw from."""

    def noise_shape(self, batch_size: int) -> tuple[int, ...]:
        cfg = self.policy.config
        return (batch_size, cfg.chunk_size, cfg.max_action_dim)

    def prefix_states(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(hidden states fed to the backbone's first layer, their position ids) for a batch."""
        prefix = self.batch_prefix(batch)
        return prefix.embs, prefix.position_ids

    # --- distillation ---
    def distil_forward(self, batch: dict, exits, noise, time, actions, truncate: bool = False) -> DistilOutputs:
        """Teacher (full depth, the inference path) and every exit at one (A^tau, tau).

        ``actions`` are the model's padded actions (B, H, max_action_dim); ``noise`` has their shape and
        ``time`` is (B,). The teacher pass records P_V at every VLM exit depth (pre-hooks on each
        layer's input norm) and S_A at every expert exit depth; students start from those detached
        states, so each exit's loss reaches only that exit's parameters. ``truncate=True`` is the
        layer-truncation baseline: no Exit Transformers, the intermediate state P_V (K/V synthesised
        from it) or S_A (final norm and head on it) is used as it is; ``p_vlm`` then holds P_V.
        """
        import torch

        from eebench.policies.hooks import capture_layer_inputs, truncated_cache

        n = self.backbone_depth
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
        u = noise - actions
        prefix = self.batch_prefix(batch)
        with torch.no_grad():
            with capture_layer_inputs(self.backbone_layers, exits.vlm_depths) as p_states:
                p_last, cache = self.run_backbone(prefix, n)
            with capture_layer_inputs(self.expert_layers, exits.expert_depths) as s_states:
                v_teacher = self.denoise(prefix, cache, x_t, time)
            condition = self.expert_condition(prefix, x_t, time)

        v_vlm, p_vlm = {}, {}
        for v in exits.vlm_depths:
            p = p_states[v] if truncate else self.vlm_exit_forward(exits.vlm_exit(v), p_states[v], prefix)
            student = truncated_cache(cache, v)
            self.write_synthesised_kv(student, p, prefix.position_ids, v, n)
            v_vlm[v] = self.denoise(prefix, student, x_t, time)
            p_vlm[v] = p

        v_expert = {}
        for a in exits.expert_depths:
            s = s_states[a] if truncate else self.expert_exit_forward(exits.expert_exit(a), s_states[a], condition)
            v_expert[a] = self.expert_head(s, condition)

        return DistilOutputs(
            v_teacher=v_teacher, u_target=u, v_vlm=v_vlm, p_vlm=p_vlm, p_last=p_last,
            prefix_mask=prefix.pad_masks, v_expert=v_expert,
        )


def require_equal_depths(family: str, backbone: int, expert: int) -> None:
    """eebench needs the expert as deep as the backbone (the paper's setting)."""
    if backbone != expert:
        raise EEBenchError(
            f"{family} with {expert} expert layers for {backbone} backbone layers is not supported: "
            "eebench needs the expert as deep as the backbone (the paper's setting)"
        )
