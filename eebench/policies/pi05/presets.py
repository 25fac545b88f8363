"""pi0.5 presets (no torch import: registering presets stays cheap).

``pi05-tiny`` keeps pi0.5's structure (PaliGemma + adaRMS Gemma expert, 8 query heads over 1 kv
head, shared head_dim, gated residuals, SigLIP) at tiny widths; the real-size presets are
lerobot's ``gemma_2b`` + ``gemma_300m`` (see ``eebench.policies.gemma.geometry``).

    >>> from eebench.policies.presets import get_preset
    >>> get_preset("pi05-tiny").extra["geometry"].backbone.depth
    6
    >>> get_preset("pi05-libero").vlm_exits
    (6, 9, 12, 14, 16)
"""

from __future__ import annotations

from eebench.policies.gemma.layouts import LIBERO, METAWORLD, TINY
from eebench.policies.presets import Preset, register_preset


@register_preset
def _pi05_tiny() -> Preset:
    return Preset(
        name="pi05-tiny", family="pi05",
        description="6+6-layer pi0.5 (PaliGemma 64 wide, adaRMS expert 32 wide, SigLIP 32 wide) for tests",
        **TINY,
    )


@register_preset
def _pi05_libero() -> Preset:
    return Preset(
        name="pi05-libero",
        family="pi05",
        description="lerobot pi0.5 LIBERO geometry: PaliGemma gemma_2b 18 layers + gemma_300m adaRMS expert, 2 "
            "cameras + 1 empty slot",
        distil={"steps": 15592, "warmup": 500},
        **LIBERO,
    )


@register_preset
def _pi05_metaworld() -> Preset:
    return Preset(
        name="pi05-metaworld",
        family="pi05",
        description="pi0.5 Meta-World geometry: PaliGemma gemma_2b 18 layers + gemma_300m adaRMS expert, 1 camera + "
            "2 empty slots",
        distil={"steps": 25600, "warmup": 1000},
        **METAWORLD,
    )
