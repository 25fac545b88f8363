"""Building pi0 presets locally: lerobot's ``PI0Policy`` at the preset's geometry, local tokenizer.

    >>> from eebench.policies.presets import get_preset
    >>> from eebench.policies.pi0.build import build
    >>> build(get_preset("pi0-tiny")).family
    'pi0'
"""

from __future__ import annotations

from eebench.policies.presets import Preset


def build(preset: Preset, device: str = "cpu", meta: bool = False):
    """Build a pi0 preset (random weights from ``preset.seed``); ``meta``: on the meta device, no memory."""
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

    from eebench.policies.gemma import build as gemma

    config = gemma.preset_config(PI0Config, preset, device)
    return gemma.build("pi0", modeling_pi0, modeling_pi0.PI0Policy, config, preset, make_pi0_pre_post_processors, meta=meta)
