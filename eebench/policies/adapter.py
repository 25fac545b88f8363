"""The seam between family-neutral eebench and one policy family's lerobot internals.

Everything outside ``eebench/policies/<family>.py`` talks to a policy through this interface:
the exit-enabled policy, profiling, verification and distillation. A new family (pi0, GR00T)
is one new adapter module registered with ``@register_adapter``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    import torch
    from torch import nn

    from eebench.budget import Budget

ADAPTERS: dict[str, type[FamilyAdapter]] = {}


def register_adapter(cls: type[FamilyAdapter]) -> type[FamilyAdapter]:
    ADAPTERS[cls.family] = cls
    return cls


def adapter_for(family: str, policy) -> FamilyAdapter:
    import importlib

    if family not in ADAPTERS:
        importlib.import_module(f"eebench.policies.{family}")
    return ADAPTERS[family](policy)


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
    """Family-specific operations on one frozen lerobot policy."""

    family: ClassVar[str]

    def __init__(self, policy) -> None:
        self.policy = policy

    # --- geometry ---
    @property
    @abc.abstractmethod
    def backbone_depth(self) -> int: ...

    @property
    @abc.abstractmethod
    def expert_depth(self) -> int: ...

    @property
    @abc.abstractmethod
    def default_steps(self) -> int:
        """D of the stock policy (its config's number of Euler steps)."""

    # --- exits ---
    def default_exit_depths(self, depth: int) -> tuple[int, ...]:
        """Exit depths for a checkpoint that names none: the paper's quarters (16 -> 4, 8, 12)."""
        return tuple(sorted({max(1, round(depth * q / 4)) for q in (1, 2, 3)} - {depth}))

    @abc.abstractmethod
    def new_vlm_exit(self, depth: int) -> nn.Module:
        """A fresh VLM Exit Transformer for depth V: a copy of the backbone layer at that depth."""

    @abc.abstractmethod
    def new_expert_exit(self, depth: int) -> nn.Module:
        """A fresh expert Exit Transformer for depth A."""

    # --- running a budget ---
    @abc.abstractmethod
    def budget_sampler(self, budget: Budget, exits, options: RunOptions) -> Callable[..., Any]:
        """A drop-in for the lerobot model's ``sample_actions`` that runs ``budget``."""

    @abc.abstractmethod
    def install_sampler(self, sampler) -> Callable[[], None]:
        """Install ``sampler`` on the lerobot policy; return a function that restores the stock one."""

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
        Profiling enters this around every counted or timed call. Default: no hooks, so those
        parts are attributed to the enclosing phase. See ``eebench.phases`` for the vocabulary.
        """
        import contextlib

        return contextlib.nullcontext()

    # --- verification ---
    @abc.abstractmethod
    def synthesise_kv(self, layer: int, hidden: torch.Tensor, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Prefix K/V of backbone layer ``layer`` (1-based) made from ``hidden`` by synthesis."""

    @abc.abstractmethod
    def layer_kv(self, layer: int, hidden: torch.Tensor, position_ids: torch.Tensor, pad_masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The K/V that backbone layer ``layer`` itself computes from ``hidden`` (lerobot's own code)."""

    @abc.abstractmethod
    def sample_batch(self, batch_size: int = 1, lang_tokens: int | None = None, seed: int = 0) -> dict:
        """A preprocessed model input (images, state, language tokens) for checks and profiling."""

    @abc.abstractmethod
    def noise_shape(self, batch_size: int) -> tuple[int, ...]: ...

    @abc.abstractmethod
    def prefix_states(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(hidden states fed to the backbone's first layer, their position ids) for a batch."""

    # --- distillation ---
    @abc.abstractmethod
    def distil_forward(self, batch: dict, exits, noise: torch.Tensor, time: torch.Tensor, actions: torch.Tensor,
                       truncate: bool = False) -> DistilOutputs:
        """Teacher (full depth, the inference path) and every exit at one (A^tau, tau).

        ``actions`` are the model's padded actions (B, H, max_action_dim); ``noise`` has their shape and
        ``time`` is (B,). ``truncate=True`` is the layer-truncation baseline: no Exit Transformers, the
        intermediate state P_V (K/V synthesised from it) or S_A (final norm and head on it) is used as
        it is; ``p_vlm`` then holds P_V.
        """
