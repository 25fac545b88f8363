"""Building SmolVLA presets locally: lerobot's config, the local VLM model directory, the policy.

SmolVLA needs a local "VLM model directory" (config.json, tokenizer, processor) because lerobot
always calls ``AutoConfig/AutoProcessor.from_pretrained(vlm_model_name)``: ``local_vlm_dir`` builds
one under the eebench cache (``$EEBENCH_HOME``, default ``~/.cache/eebench``), deterministically.

    >>> from eebench.policies.smolvla.build import build
    >>> from eebench.policies.presets import get_preset
    >>> build(get_preset("smolvla-tiny")).family
    'smolvla'
"""

from __future__ import annotations

from pathlib import Path

from eebench.policies.local_files import CORPUS, building_directory, eebench_home
from eebench.policies.presets import Preset


def smolvla_config(preset: Preset, device: str):
    """lerobot's ``SmolVLAConfig`` for a preset, pointing at its local VLM directory."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    s = preset.vision.image_size
    inputs = {
        cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, preset.image_size, preset.image_size))
        for cam in preset.cameras
    }
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(preset.state_dim,))
    return SmolVLAConfig(
        vlm_model_name=str(local_vlm_dir(preset)),
        load_vlm_weights=False,
        num_vlm_layers=preset.num_vlm_layers,
        expert_width_multiplier=preset.expert_width,
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(preset.action_dim,))},
        chunk_size=preset.chunk_size,
        n_action_steps=preset.n_action_steps,
        num_steps=preset.num_steps,
        resize_imgs_with_padding=(s, s),
        pad_language_to=preset.pad_language_to,
        tokenizer_max_length=preset.tokenizer_max_length,
        device=device,
        push_to_hub=False,
    )


def build(preset: Preset, device: str = "cpu", meta: bool = False):
    """Build a SmolVLA preset (random weights from ``preset.seed``); ``meta``: on the meta device."""
    import torch
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    from eebench.policies.load import LoadedPolicy, freeze, quiet_lerobot

    config = smolvla_config(preset, device)
    with quiet_lerobot():
        if meta:
            with torch.device("meta"):
                policy = SmolVLAPolicy(config)
        else:
            torch.manual_seed(preset.seed)
            policy = SmolVLAPolicy(config).to(device)
    freeze(policy)
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats=None)
    return LoadedPolicy(
        policy, pre, post, family="smolvla", source=preset.name, revision=preset.fingerprint(), preset=preset
    )


# SmolVLM's special tokens, named so `tokenizer.fake_image_token_id` etc. resolve (lerobot reads them).
SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
    "video_token": "<video>",
}
_BASE_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]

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
    lines = [line for line in CORPUS.strip().splitlines() for _ in range(4)]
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


