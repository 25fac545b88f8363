"""pi0 presets (no torch import: registering presets stays cheap).

lerobot's ``PI0Policy``: PaliGemma (``gemma_2b``) + a plain Gemma expert (``gemma_300m``, no
adaRMS); the state is a continuous suffix token (``state_proj``) and the time enters the action
tokens through ``action_time_mlp``. ``pi0-tiny`` is the test geometry; ``pi0-libero`` the real one.

    >>> from eebench.policies.presets import get_preset
    >>> get_preset("pi0-libero").vlm_exits, get_preset("pi0-tiny").family
    ((6, 9, 12, 14, 16), 'pi0')
"""

from __future__ import annotations

from eebench.policies.gemma.layouts import LIBERO, TINY
from eebench.policies.presets import Preset, register_preset


@register_preset
def _pi0_tiny() -> Preset:
    return Preset(
        name="pi0-tiny", family="pi0",
        description="6+6-layer pi0 (PaliGemma 64 wide, Gemma expert 32 wide, SigLIP 32 wide) for tests",
        **TINY,
    )


@register_preset
def _pi0_libero() -> Preset:
    return Preset(
        name="pi0-libero",
        family="pi0",
        description="lerobot pi0 LIBERO geometry: PaliGemma gemma_2b 18 layers + gemma_300m expert, 2 cameras + 1 "
            "empty slot",
        **LIBERO,
    )
