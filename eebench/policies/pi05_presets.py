"""pi0.5 presets and geometry (no torch import: registering presets stays cheap).

lerobot's ``PI05Policy`` knows only the ``gemma_2b`` backbone and the ``gemma_300m`` expert
(``get_gemma_config``) and a SigLIP-So400m vision tower with hard-coded sizes. Real-size presets
use exactly those. ``pi05-tiny`` keeps the same structure (PaliGemma + adaRMS Gemma expert, 8
query heads over 1 kv head, shared head_dim, gated residuals, SigLIP) at tiny widths; it is built
by ``eebench.policies.pi05.shrunk_pi05`` through lerobot's own constructors.

    >>> from eebench.policies.presets import get_preset
    >>> get_preset("pi05-tiny").extra["geometry"].backbone.depth
    6
    >>> get_preset("pi05-libero").vlm_exits
    (6, 9, 12, 14, 16)
"""

from __future__ import annotations

from dataclasses import dataclass

from eebench.policies.presets import Preset, register_preset


@dataclass(frozen=True)
class GemmaGeometry:
    """The fields of lerobot's ``modeling_pi05.GemmaConfig`` (openpi's gemma ``Config``)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclass(frozen=True)
class SiglipGeometry:
    hidden: int
    layers: int
    heads: int
    intermediate: int
    patch_size: int


@dataclass(frozen=True)
class Pi05Geometry:
    backbone: GemmaGeometry
    expert: GemmaGeometry
    vision: SiglipGeometry | None = None  # None: lerobot's SigLIP-So400m (1152 wide, 27 layers, patch 14)
    vocab: int | None = None  # None: lerobot's 257152 (PaliGemma's vocabulary)

    @property
    def real(self) -> bool:
        return self == REAL_PI05


GEMMA_2B = GemmaGeometry(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256)
GEMMA_300M = GemmaGeometry(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)
REAL_PI05 = Pi05Geometry(backbone=GEMMA_2B, expert=GEMMA_300M)

TINY_PI05 = Pi05Geometry(
    backbone=GemmaGeometry(width=64, depth=6, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    expert=GemmaGeometry(width=32, depth=6, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
    vision=SiglipGeometry(hidden=32, layers=2, heads=2, intermediate=64, patch_size=8),
    vocab=1024,
)

PAPER_EXITS = (6, 9, 12, 14, 16)  # the paper's pi0.5 exit depths (Table "KV cache synthesis ablation")


@register_preset
def _pi05_tiny() -> Preset:
    return Preset(
        name="pi05-tiny",
        family="pi05",
        description="6+6-layer pi0.5 (PaliGemma 64 wide, adaRMS expert 32 wide, SigLIP 32 wide) for tests",
        cameras=("observation.images.image", "observation.images.image2"),
        state_dim=8,
        action_dim=7,
        vlm_exits=(2, 4),
        expert_exits=(2, 4),
        lang_tokens=16,
        image_size=32,  # 4 x 4 patches of 8 px: 16 tokens per camera
        chunk_size=10,
        n_action_steps=5,
        num_steps=10,
        tokenizer_max_length=24,
        pad_language_to="max_length",
        extra={"geometry": TINY_PI05},
    )


# LIBERO layout. lerobot's LIBERO env produces two cameras, observation.images.image (agentview)
# and .image2 (wrist); state 8-d, action 7-d. pi0.5 (openpi's base, lerobot/pi05_base) has THREE
# image slots (base, left wrist, right wrist); the LIBERO fine-tunes keep the third one as an empty
# camera (lerobot's ``empty_cameras=1``: a -1 image, masked out, that still goes through SigLIP).
# So the prefix is 3 x 256 image tokens + 200 prompt tokens (padded to tokenizer_max_length). This
# is the layout whose FLOPs match the paper (5000.2 profiler-convention GFLOPs per chunk, the same
# figure for LIBERO and Meta-World: both feed three image slots); with only 2 slots a chunk is
# 3707 GFLOPs (complete count), far from it.
@register_preset
def _pi05_libero() -> Preset:
    return Preset(
        name="pi05-libero",
        family="pi05",
        description="lerobot pi0.5 LIBERO geometry: PaliGemma gemma_2b 18 layers + gemma_300m adaRMS expert, 2 cameras + 1 empty slot",
        cameras=("observation.images.image", "observation.images.image2"),
        state_dim=8,
        action_dim=7,
        vlm_exits=PAPER_EXITS,
        expert_exits=PAPER_EXITS,
        lang_tokens=200,
        image_size=224,
        chunk_size=50,
        n_action_steps=50,
        num_steps=10,
        tokenizer_max_length=200,
        pad_language_to="max_length",
        extra={"geometry": REAL_PI05, "empty_cameras": 1},
    )


# Meta-World layout (lerobot/metaworld_mt50): one camera observation.image, 4-d state and action;
# the other two of pi0.5's three image slots are empty cameras (see pi05-libero).
@register_preset
def _pi05_metaworld() -> Preset:
    return Preset(
        name="pi05-metaworld",
        family="pi05",
        description="pi0.5 Meta-World geometry: PaliGemma gemma_2b 18 layers + gemma_300m adaRMS expert, 1 camera + 2 empty slots",
        cameras=("observation.image",),
        state_dim=4,
        action_dim=4,
        vlm_exits=PAPER_EXITS,
        expert_exits=PAPER_EXITS,
        lang_tokens=200,
        image_size=224,
        chunk_size=50,
        n_action_steps=50,
        num_steps=10,
        tokenizer_max_length=200,
        pad_language_to="max_length",
        extra={"geometry": REAL_PI05, "empty_cameras": 2},
    )
