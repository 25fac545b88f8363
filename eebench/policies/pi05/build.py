"""Building pi0.5 presets locally: lerobot's ``PI05Policy`` at the preset's geometry, local tokenizer.

    >>> from eebench.policies.presets import get_preset
    >>> from eebench.policies.pi05.build import build
    >>> build(get_preset("pi05-tiny")).family
    'pi05'
"""

from __future__ import annotations

from eebench.policies.presets import Preset


def build(preset: Preset, device: str = "cpu", meta: bool = False):
    """Build a pi0.5 preset (random weights from ``preset.seed``); ``meta``: on the meta device, no memory."""
    from lerobot.policies.pi05 import modeling_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

    from eebench.policies.gemma import build as gemma

    config = gemma.preset_config(PI05Config, preset, device)
    return gemma.build("pi05", modeling_pi05, modeling_pi05.PI05Policy, config, preset, make_pi05_pre_post_processors, meta=meta)
