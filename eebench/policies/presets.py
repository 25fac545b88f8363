"""Named policy presets, built locally with no model hub: real architectures, random weights.

A preset is a small frozen dataclass (openpi-style named configuration). Its FLOPs, latency and
memory are those of the real checkpoint it mirrors; its weights are random (seeded).

    >>> from eebench.policies.presets import get_preset, PRESETS
    >>> "smolvla-tiny" in PRESETS
    True
    >>> get_preset("smolvla-tiny").vlm_exits
    (2, 4, 6)

SmolVLA needs a local "VLM model directory" (config.json, tokenizer, processor) because lerobot
always calls ``AutoConfig/AutoProcessor.from_pretrained(vlm_model_name)``: ``local_vlm_dir`` builds
one under the eebench cache (``$EEBENCH_HOME``, default ``~/.cache/eebench``), deterministically.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from eebench.errors import unknown

PRESETS: dict[str, Preset] = {}


def register_preset(factory: Callable[[], Preset]) -> Callable[[], Preset]:
    """Register a preset factory (decorator); the preset's ``name`` is its key."""
    preset = factory()
    PRESETS[preset.name] = preset
    return factory


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise unknown("policy preset", name, PRESETS)
    return PRESETS[name]


def eebench_home() -> Path:
    return Path(os.environ.get("EEBENCH_HOME", Path.home() / ".cache" / "eebench"))


@dataclass(frozen=True)
class TextGeometry:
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
class Preset:
    """A policy built locally. ``family`` picks the adapter; geometry fields are family-specific."""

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
    text: TextGeometry | None = None
    vision: VisionGeometry | None = None
    num_vlm_layers: int = 16
    expert_width: float = 0.75
    pad_language_to: str = "longest"
    tokenizer_max_length: int = 48
    extra: dict = field(default_factory=dict, hash=False, compare=False)

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


# --- SmolVLA -------------------------------------------------------------------------------------

SMOLVLM2_500M_TEXT = TextGeometry(hidden=960, layers=32, heads=15, kv_heads=5, head_dim=64, intermediate=2560, vocab=49280)
SMOLVLM2_500M_VISION = VisionGeometry(
    hidden=768, layers=12, heads=12, intermediate=3072, image_size=512, patch_size=16, scale_factor=4
)


TINY_TEXT = TextGeometry(hidden=128, layers=8, heads=4, kv_heads=2, head_dim=32, intermediate=256)
TINY_VISION = VisionGeometry(hidden=64, layers=2, heads=2, intermediate=128, image_size=64, patch_size=8, scale_factor=2)


@register_preset
def _smolvla_tiny() -> Preset:
    return Preset(
        name="smolvla-tiny",
        family="smolvla",
        description="8-layer 128-wide SmolVLA for tests (2.8 M parameters)",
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
    )


@register_preset
def _smolvla_libero_tiny() -> Preset:
    return Preset(
        name="smolvla-libero-tiny",
        family="smolvla",
        description="smolvla-tiny with LIBERO's layout (2 cameras, 8-d state, 7-d action) for tests",
        cameras=("observation.images.image", "observation.images.image2"),
        state_dim=8,
        action_dim=7,
        vlm_exits=(2, 4, 6),
        expert_exits=(2, 4, 6),
        lang_tokens=13,
        image_size=64,
        chunk_size=10,
        n_action_steps=5,
        text=TINY_TEXT,
        vision=TINY_VISION,
        num_vlm_layers=8,
        expert_width=0.75,
    )


@register_preset
def _smolvla_testbed() -> Preset:
    # The offline testbed's policy (ground truth section 6): deep enough for exits to matter,
    # small enough to train on 2 CPU cores; 4 image tokens per 64 px camera.
    return Preset(
        name="smolvla-testbed",
        family="smolvla",
        description="testbed SmolVLA trained from scratch on Meta-World demos: 8 x 128, 4 image tokens (2.8 M)",
        cameras=("observation.image",),
        state_dim=4,
        action_dim=4,
        vlm_exits=(2, 4, 6),
        expert_exits=(2, 4, 6),
        lang_tokens=16,
        image_size=64,
        chunk_size=10,
        n_action_steps=5,
        text=TINY_TEXT,
        vision=VisionGeometry(hidden=64, layers=2, heads=2, intermediate=128, image_size=64, patch_size=8, scale_factor=4),
        num_vlm_layers=8,
        expert_width=0.75,
    )


@register_preset
def _smolvla_metaworld() -> Preset:
    return Preset(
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
    )


@register_preset
def _smolvla_libero() -> Preset:
    return Preset(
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
    )


# --- the local VLM model directory ---------------------------------------------------------------

# SmolVLM's special tokens, named so `tokenizer.fake_image_token_id` etc. resolve (lerobot reads them).
SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}
_BASE_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]

# Training text for the local tokenizer: task sentences of the benchmarks plus robot vocabulary.
_CORPUS = """
Reach the goal. Push the puck to the goal. Pick and place the puck to the goal. Open the door.
Open the drawer. Close the drawer. Press the button from the top. Insert the peg sideways.
Open the window. Close the window. Open the door by rotating. Press the coffee button.
Pull the coffee cup. Push the coffee cup. Sweep the puck into the hole. Hammer the nail.
Slide the plate into the cabinet. Press the handle down. Pick the bin and place it.
Put the basketball in the hoop. Assemble the nut onto the peg. Disassemble the nut.
Pick up the black bowl between the plate and the ramekin and place it on the plate.
Put the bowl on the stove. Open the top drawer and put the bowl inside. Turn on the stove.
Put the cream cheese in the bowl. Put both the alphabet soup and the tomato sauce in the basket.
Pick up the ketchup and place it in the basket. Put the wine bottle on top of the cabinet.
left right up down front back top bottom red green blue black white wooden small large robot arm
gripper grasp lift place move rotate turn slide stack table shelf cabinet microwave mug plate
"""


def _build_tokenizer(out: Path, vocab_size: int = 1024) -> None:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = _BASE_TOKENS + list(SPECIAL_TOKENS.values()) + [
        f"<row_{r}_col_{c}>" for r in range(1, 7) for c in range(1, 7)
    ]
    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    lines = [line for line in _CORPUS.strip().splitlines() for _ in range(4)]
    tok.train_from_iterator(lines, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        pad_token="<|im_end|>",
        unk_token="<|endoftext|>",
        extra_special_tokens=SPECIAL_TOKENS,
        model_max_length=8192,
    )
    fast.save_pretrained(out)


def _smolvlm_config(preset: Preset, vocab: int, image_token_id: int):
    from transformers import SmolVLMConfig

    t, v = preset.text, preset.vision
    return SmolVLMConfig(
        text_config={
            "model_type": "llama",
            "hidden_size": t.hidden,
            "num_hidden_layers": t.layers,
            "num_attention_heads": t.heads,
            "num_key_value_heads": t.kv_heads,
            "head_dim": t.head_dim,
            "intermediate_size": t.intermediate,
            "vocab_size": t.vocab or vocab,
            "rms_norm_eps": t.rms_eps,
            "max_position_embeddings": 8192,
            "rope_theta": 100000.0,
            "tie_word_embeddings": False,
        },
        vision_config={
            "hidden_size": v.hidden,
            "num_hidden_layers": v.layers,
            "num_attention_heads": v.heads,
            "intermediate_size": v.intermediate,
            "image_size": v.image_size,
            "patch_size": v.patch_size,
        },
        scale_factor=v.scale_factor,
        image_token_id=image_token_id,
        tie_word_embeddings=False,
    )


@contextlib.contextmanager
def building_directory(target: Path):
    """Build a directory in a temporary sibling and rename it to ``target`` when the block succeeds.

    Concurrent builders (test workers, eval processes) never see a half-written directory; the
    one that loses the rename race keeps the winner's copy.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}-"))
    try:
        yield tmp
        try:
            tmp.rename(target)
        except OSError:  # another process built it first
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def local_vlm_dir(preset: Preset) -> Path:
    """The local SmolVLM model directory for a preset, built on first use (atomic rename)."""
    target = eebench_home() / "models" / f"{preset.name}-{preset.fingerprint()}" / "vlm"
    if (target / "config.json").exists():
        return target
    from transformers import AutoTokenizer, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    with building_directory(target) as tmp:
        _build_tokenizer(tmp)
        tokenizer = AutoTokenizer.from_pretrained(tmp)
        image_token_id = tokenizer.convert_tokens_to_ids(SPECIAL_TOKENS["image_token"])
        _smolvlm_config(preset, len(tokenizer), image_token_id).save_pretrained(tmp)
        size = {"longest_edge": preset.vision.image_size}
        processor = SmolVLMProcessor(
            image_processor=SmolVLMImageProcessor(size=size, max_image_size=size),
            tokenizer=tokenizer,
            video_processor=SmolVLMVideoProcessor(size=size, max_image_size=size),
            image_seq_len=preset.vision.tokens_per_image,
        )
        processor.save_pretrained(tmp)
    return target


# --- other families register their presets in their own modules -----------------------------------

from eebench.policies import pi05_presets  # noqa: E402,F401  (pi05-tiny, pi05-libero, pi05-metaworld)
