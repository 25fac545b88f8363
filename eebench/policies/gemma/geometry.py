"""The geometry of a PaliGemma + Gemma-expert policy (no torch import: presets stay cheap).

lerobot's pi0 and pi0.5 know only the ``gemma_2b`` backbone and the ``gemma_300m`` expert
(``get_gemma_config``) and a SigLIP-So400m vision tower with hard-coded sizes. Real-size presets
use exactly those; tiny presets keep the structure (8 query heads over 1 kv head, shared
head_dim, SigLIP) at tiny widths and are built through lerobot's own constructors
(``eebench.policies.gemma.build.shrunk``).

    >>> from eebench.policies.gemma.geometry import REAL_PALIGEMMA
    >>> REAL_PALIGEMMA.backbone.depth, REAL_PALIGEMMA.expert.width
    (18, 1024)
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GemmaGeometry:
    """The fields of lerobot's ``GemmaConfig`` (openpi's gemma ``Config``)."""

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
class PaliGemmaGeometry:
    backbone: GemmaGeometry
    expert: GemmaGeometry
    vision: SiglipGeometry | None = None  # None: lerobot's SigLIP-So400m (1152 wide, 27 layers, patch 14)
    vocab: int | None = None  # None: lerobot's 257152 (PaliGemma's vocabulary)


GEMMA_2B = GemmaGeometry(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256)
GEMMA_300M = GemmaGeometry(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256)
REAL_PALIGEMMA = PaliGemmaGeometry(backbone=GEMMA_2B, expert=GEMMA_300M)

# The test geometry of pi05-tiny and pi0-tiny: 6 + 6 layers, 64 / 32 wide, SigLIP 32 wide.
TINY_PALIGEMMA = PaliGemmaGeometry(
    backbone=GemmaGeometry(width=64, depth=6, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    expert=GemmaGeometry(width=32, depth=6, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
    vision=SiglipGeometry(hidden=32, layers=2, heads=2, intermediate=64, patch_size=8),
    vocab=1024,
)

# The paper's exit depths for the 18-layer Gemma backbone and expert (Table "Training hyperparameters").
PAPER_EXITS = (6, 9, 12, 14, 16)
