"""SmolVLA presets and geometry (no torch import: registering presets stays cheap).

    >>> from eebench.policies.presets import get_preset
    >>> get_preset("smolvla-libero").vlm_exits
    (8, 16, 24)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eebench.policies.presets import Preset, register_preset


@dataclass(frozen=True)
class TextGeometry:
    """The SmolVLM text model (a Llama) of a preset."""

    hidden: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    intermediate: int
    vocab: int | None = None  # None: the size of the local tokenizer
    rms_eps: float = 1e-5


@dataclass(frozen=True)
class VisionGeometry:
    """The SmolVLM SigLIP vision tower and connector of a preset."""

    hidden: int
    layers: int
    heads: int
    intermediate: int
    image_size: int
    patch_size: int
    scale_factor: int

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2 // self.scale_factor**2


@dataclass(frozen=True)
class SmolVLAPreset(Preset):
    """A SmolVLA preset: the generic fields and SmolVLM's geometry (lerobot's ``SmolVLAConfig``)."""

    text: TextGeometry | None = None
    """The SmolVLM text model (the backbone)."""
    vision: VisionGeometry | None = None
    """The SigLIP vision tower and connector."""
    num_vlm_layers: int = 16
    """Backbone layers kept (lerobot's ``num_vlm_layers``); the expert has as many."""
    expert_width: float = 0.75
    """The expert's width as a fraction of the backbone's (lerobot's ``expert_width_multiplier``)."""


SMOLVLM2_500M_TEXT = TextGeometry(
    hidden=960, layers=32, heads=15, kv_heads=5, head_dim=64, intermediate=2560, vocab=49280
)
SMOLVLM2_500M_VISION = VisionGeometry(
    hidden=768, layers=12, heads=12, intermediate=3072, image_size=512, patch_size=16, scale_factor=4
)


TINY_TEXT = TextGeometry(hidden=128, layers=8, heads=4, kv_heads=2, head_dim=32, intermediate=256)
TINY_VISION = VisionGeometry(
    hidden=64, layers=2, heads=2, intermediate=128, image_size=64, patch_size=8, scale_factor=2
)


@register_preset
def _smolvla_tiny() -> Preset:
    return SmolVLAPreset(
        name="smolvla-tiny",
        family="smolvla",
        description="8-layer 128-wide SmolVLA for tests (2.4 M parameters)",
        cameras=("observation.image",),
        state_dim=4,
        action_dim=4,
        vlm_exits=(2, 4, 6),
        expert_exits=(2, 4, 6),
        lang_tokens=8,
        image_size=64,
        chunk_size=10,
        n_action_steps=5,
        text=TINY_TEXT,
        vision=TINY_VISION,
        num_vlm_layers=8,
        expert_width=0.75,
        distil={"steps": 500, "warmup": 50},
    )


@register_preset
def _smolvla_libero_tiny() -> Preset:
    return replace(
        _smolvla_tiny(),
        name="smolvla-libero-tiny",
        description="smolvla-tiny with LIBERO's layout (2 cameras, 8-d state, 7-d action) for tests",
        cameras=("observation.images.image", "observation.images.image2"),
        state_dim=8,
        action_dim=7,
        lang_tokens=13,
        distil={},
    )


@register_preset
def _smolvla_testbed() -> Preset:
    # The offline testbed's policy (ground truth section 6): deep enough for exits to matter,
    # small enough to train on 2 CPU cores; 4 image tokens per 64 px camera.
    return replace(
        _smolvla_tiny(),
        name="smolvla-testbed",
        description="testbed SmolVLA trained from scratch on Meta-World demos: 8 x 128, 4 image tokens (2.8 M)",
        lang_tokens=16,
        vision=VisionGeometry(
            hidden=64, layers=2, heads=2, intermediate=128, image_size=64, patch_size=8, scale_factor=4
        ),
        distil={},
    )


@register_preset
def _smolvla_metaworld() -> Preset:
    return SmolVLAPreset(
        name="smolvla-metaworld",
        family="smolvla",
        description="lerobot/smolvla_metaworld geometry: SmolVLM2-500M, 16 layers, expert width 0.75, 1 camera",
        cameras=("observation.image",),
        state_dim=4,
        action_dim=4,
        vlm_exits=(4, 8, 12),
        expert_exits=(4, 8, 12),
        lang_tokens=48,
        image_size=480,
        text=SMOLVLM2_500M_TEXT,
        vision=SMOLVLM2_500M_VISION,
        num_vlm_layers=16,
        expert_width=0.75,
        pad_language_to="max_length",
        distil={"steps": 25600, "warmup": 1000},
    )


@register_preset
def _smolvla_libero() -> Preset:
    return SmolVLAPreset(
        name="smolvla-libero",
        family="smolvla",
        description="HuggingFaceVLA/smolvla_libero geometry: SmolVLM2-500M, 32 layers, expert width 0.5, 2 cameras",
        cameras=("observation.images.image", "observation.images.image2"),
        state_dim=8,
        action_dim=7,
        vlm_exits=(8, 16, 24),
        expert_exits=(8, 16, 24),
        lang_tokens=13,
        image_size=256,
        text=SMOLVLM2_500M_TEXT,
        vision=SMOLVLM2_500M_VISION,
        num_vlm_layers=32,
        expert_width=0.5,
        distil={"steps": 31184, "warmup": 1000},
    )
