"""Building PaliGemma + Gemma-expert presets locally (pi0, pi0.5) through lerobot's constructors.

lerobot's pi0 and pi0.5 know only real-size Gemma variants and hard-code the hub tokenizer
``google/paligemma-3b-pt-224``; ``shrunk`` builds them at a preset's geometry (nothing edited),
``local_tokenizer_dir`` is a small tokenizer with PaliGemma's special-token layout, and
``make_processors`` runs lerobot's processor factory with that tokenizer.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict
from pathlib import Path

from eebench.policies.gemma.geometry import REAL_PALIGEMMA, PaliGemmaGeometry
from eebench.policies.local_files import CORPUS, building_directory, eebench_home
from eebench.policies.presets import Preset


@contextlib.contextmanager
def shrunk(modeling, geometry: PaliGemmaGeometry):
    """Build lerobot's pi0 / pi0.5 (``modeling``: its modeling module) at ``geometry``.

    Within the block, lerobot's variant lookup ``get_gemma_config`` returns ``geometry``'s backbone
    (for ``gemma_2b``) and expert (for ``gemma_300m``), and the PaliGemma / expert constructors get
    the SigLIP sizes and vocabulary of ``geometry`` written into the HF configs lerobot made.
    Everything else (layer classes, adaRMS, kv heads, projector) is lerobot's / transformers'.
    """
    if geometry == REAL_PALIGEMMA:
        yield
        return
    variants = {"gemma_2b": geometry.backbone, "gemma_300m": geometry.expert}
    saved = (
        modeling.get_gemma_config,
        modeling.PaliGemmaForConditionalGenerationWithPiGemma,
        modeling.PiGemmaForCausalLM,
    )
    real_get, real_vlm, real_expert = saved

    def get_gemma_config(variant: str):
        if variant not in variants:
            return real_get(variant)
        return modeling.GemmaConfig(**asdict(variants[variant]))

    def paligemma(config):
        vision = config.vision_config
        if geometry.vision is not None:
            g = geometry.vision
            vision.hidden_size, vision.num_hidden_layers = g.hidden, g.layers
            vision.num_attention_heads, vision.intermediate_size, vision.patch_size = (
                g.heads,
                g.intermediate,
                g.patch_size,
            )
        vision.projection_dim = config.text_config.hidden_size  # the projector maps SigLIP to the text width
        if geometry.vocab is not None:
            config.text_config.vocab_size = geometry.vocab
        return real_vlm(config=config)

    def expert(config):
        if geometry.vocab is not None:
            config.vocab_size = geometry.vocab
        return real_expert(config=config)

    modeling.get_gemma_config, modeling.PaliGemmaForConditionalGenerationWithPiGemma, modeling.PiGemmaForCausalLM = (
        get_gemma_config, paligemma, expert,
    )
    try:
        yield
    finally:
        (
            modeling.get_gemma_config,
            modeling.PaliGemmaForConditionalGenerationWithPiGemma,
            modeling.PiGemmaForCausalLM,
        ) = saved


def preset_geometry(preset: Preset | None) -> PaliGemmaGeometry:
    return preset.extra.get("geometry", REAL_PALIGEMMA) if preset else REAL_PALIGEMMA


def preset_config(config_class, preset: Preset, device: str = "cpu"):
    """lerobot's ``PI0Config`` / ``PI05Config`` (``config_class``) for a preset."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import OBS_STATE

    s = preset.image_size
    inputs = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, s, s)) for cam in preset.cameras}
    inputs[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(preset.state_dim,))
    return config_class(
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(preset.action_dim,))},
        chunk_size=preset.chunk_size,
        n_action_steps=preset.n_action_steps,
        num_inference_steps=preset.num_steps,
        image_resolution=(s, s),
        tokenizer_max_length=preset.tokenizer_max_length,
        empty_cameras=preset.extra.get("empty_cameras", 0),
        device="cpu" if device == "meta" else device,
        push_to_hub=False,
    )


def lerobot_modules(family: str):
    """(modeling, configuration, processor) modules of lerobot's ``family`` (``lerobot.policies.<type>``:
    ``modeling_<type>``, ``configuration_<type>``, ``processor_<type>``, lerobot's own layout)."""
    import importlib

    return tuple(
        importlib.import_module(f"lerobot.policies.{family}.{part}_{family}")
        for part in ("modeling", "configuration", "processor")
    )


def build(family: str, preset: Preset, device: str = "cpu", meta: bool = False):
    """Build lerobot's ``family`` policy (``PI0Policy``, ``PI05Policy``) for ``preset`` at its geometry
    (random weights from ``preset.seed``); ``meta``: on the meta device, no memory."""
    import torch
    from lerobot.policies.factory import get_policy_class

    from eebench.policies.load import LoadedPolicy, freeze, quiet_lerobot

    modeling, configuration, processor = lerobot_modules(family)
    policy_class = get_policy_class(family)
    config = preset_config(policy_class.config_class, preset, device)
    make_pre_post = getattr(processor, f"make_{family}_pre_post_processors")
    geometry = preset_geometry(preset)
    with quiet_lerobot(), shrunk(modeling, geometry):
        if meta:
            config.device = "meta"  # the policy ends with model.to(config.device); lerobot validates only at init
            with torch.device("meta"):
                policy = policy_class(config)
        else:
            torch.manual_seed(preset.seed)
            policy = policy_class(config)
    freeze(policy)
    pre, post = make_processors(make_pre_post, config, local_tokenizer_dir())
    return LoadedPolicy(
        policy,
        pre,
        post,
        family=family,
        source=preset.name,
        revision=preset.fingerprint(),
        preset=preset,
        meta={"geometry": asdict(geometry)},
    )


def make_processors(make_pre_post, config, tokenizer_dir: str | Path, dataset_stats=None):
    """lerobot's pre/post-processors (``make_pre_post``: ``make_pi0[5]_pre_post_processors``) with the
    tokenizer step reading ``tokenizer_dir``.

    lerobot's factory hard-codes the hub tokenizer ``google/paligemma-3b-pt-224``; only that name is
    replaced (in the factory's own module, for the call), every step is lerobot's.
    """
    import sys

    module = sys.modules[make_pre_post.__module__]
    real_step = module.TokenizerProcessorStep

    def tokenizer_step(**kwargs):
        return real_step(**{**kwargs, "tokenizer_name": str(tokenizer_dir)})

    module.TokenizerProcessorStep = tokenizer_step
    try:
        return make_pre_post(config, dataset_stats=dataset_stats)
    finally:
        module.TokenizerProcessorStep = real_step


# --- a local Gemma-style tokenizer ---------------------------------------------------------------

_GEMMA_SPECIALS = ["<pad>", "<eos>", "<bos>", "<unk>"]  # ids 0..3, as in Gemma / PaliGemma
_PI05_PROMPT = "Task: {}, State: {};\nAction: "


def local_tokenizer_dir(vocab_size: int = 1024) -> Path:
    """A small byte-level BPE tokenizer with PaliGemma's special-token layout, built on first use.

    pad 0, eos 1, bos 2, unk 3; a <bos> is prepended like PaliGemma's tokenizer. Trained on the
    benchmarks' task sentences, plain (pi0's prompt) and in lerobot's pi0.5 prompt format
    (``Task: ..., State: 0 .. 255;``). Its ids fit every preset's embedding (tiny: 1024 rows;
    real: 257152).
    """
    target = eebench_home() / "tokenizers" / f"pi05-bpe-{vocab_size}"
    if (target / "tokenizer.json").exists():
        return target
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    with building_directory(target) as tmp:
        tok = Tokenizer(models.BPE(unk_token="<unk>"))
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size, special_tokens=_GEMMA_SPECIALS,
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False,
        )
        sentences = [s.strip() + "." for s in CORPUS.replace("\n", " ").split(".") if s.strip()]
        states = " ".join(str(i) for i in range(256))
        lines = [_PI05_PROMPT.format(s.lower(), states) for s in sentences] + sentences * 4
        tok.train_from_iterator(lines, trainer=trainer)
        tok.post_processor = processors.TemplateProcessing(
            single="<bos> $A", pair="<bos> $A $B", special_tokens=[("<bos>", 2)]
        )
        PreTrainedTokenizerFast(
            tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>",
            model_max_length=8192,
        ).save_pretrained(tmp)
    return target
