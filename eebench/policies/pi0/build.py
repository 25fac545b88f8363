"""Building pi0 presets locally: lerobot's policy at the preset's geometry, local tokenizer
(``eebench.policies.gemma.build``).

    >>> from eebench.policies.presets import get_preset
    >>> build(get_preset("pi0-tiny")).family
    'pi0'
"""

from __future__ import annotations

from eebench.policies.gemma import build as gemma


def build(preset, device: str = "cpu", meta: bool = False):
    """Build a pi0 preset (random weights from ``preset.seed``); ``meta``: on the meta device, no memory."""
    return gemma.build("pi0", preset, device=device, meta=meta)
