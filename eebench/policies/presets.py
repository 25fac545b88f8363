"""Named policy presets, built locally with no model hub: real architectures, random weights.

A preset is a small frozen dataclass (openpi-style named configuration). Its FLOPs, latency and
memory are those of the real checkpoint it mirrors; its weights are random (seeded). Each family
registers its presets in ``eebench/policies/<family>/presets.py`` (imported here, torch-free).

    >>> from eebench.policies.presets import get_preset, PRESETS
    >>> "smolvla-tiny" in PRESETS
    True
    >>> get_preset("smolvla-tiny").vlm_exits
    (2, 4, 6)
"""

from __future__ import annotations

import hashlib
import importlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from eebench.errors import unknown
from eebench.policies.local_files import building_directory, eebench_home  # noqa: F401  (re-exported)

PRESETS: dict[str, Preset] = {}

# Fields every preset had when SmolVLA's geometry sat on the generic Preset, at the values the
# other families' presets carried; hashed as before so their fingerprints (the stored results'
# policy_id) do not change. A SmolVLAPreset's own values replace them.
FORMER_FIELDS = {"text": None, "vision": None, "num_vlm_layers": 16, "expert_width": 0.75}


def register_preset(factory: Callable[[], Preset]) -> Callable[[], Preset]:
    """Register a preset factory (decorator); the preset's ``name`` is its key, and must be new."""
    preset = factory()
    if preset.name in PRESETS and PRESETS[preset.name] != preset:
        raise ValueError(f"a policy preset named {preset.name!r} is already registered")
    PRESETS[preset.name] = preset
    return factory


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise unknown("policy preset", name, PRESETS)
    return PRESETS[name]


@dataclass(frozen=True)
class Preset:
    """A policy built locally. ``family`` picks the adapter. What only one family has lives with
    the family: SmolVLA's geometry in :class:`~eebench.policies.smolvla.presets.SmolVLAPreset`, the
    Gemma families' in ``extra["geometry"]``."""

    name: str
    family: str
    description: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    vlm_exits: tuple[int, ...]
    expert_exits: tuple[int, ...]
    lang_tokens: int  # prompt length used when profiling (paper's figures)
    image_size: int  # camera resolution fed to the policy
    chunk_size: int = 50
    n_action_steps: int = 50
    num_steps: int = 10
    seed: int = 0
    pad_language_to: str = "longest"
    tokenizer_max_length: int = 48
    extra: dict = field(default_factory=dict, hash=False, compare=False)
    # Distillation defaults (the paper's Table "Training hyperparameters"): {"steps": .., "warmup": ..}.
    # Not part of the fingerprint: they do not change the policy.
    distil: dict = field(default_factory=dict, hash=False, compare=False)

    def fingerprint(self) -> str:
        """12 hex digits over every field but ``distil``: the ``policy_id`` a preset's results are stored under."""
        fields = {**FORMER_FIELDS, **asdict(self)}
        del fields["distil"]
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:12]


def _register_family_presets() -> None:
    from eebench.policies.adapter import families

    for family in families():
        importlib.import_module(f"eebench.policies.{family}.presets")


_register_family_presets()
