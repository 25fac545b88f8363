"""pi0.5 adapter: the only module that knows lerobot's pi0.5 internals (lerobot 0.6.1).

lerobot's ``PI05Pytorch`` = PaliGemma (``gemma_2b`` backbone, no adaRMS) + a Gemma action expert
(``gemma_300m``) whose RMSNorms are adaptive (``PiGemmaRMSNorm`` conditioned on the time embedding
``adarms_cond``, with gated residuals). The prefix is images + language (the state is discretised
into the prompt); the suffix is the H noisy action tokens. Both streams run through
``PiGemmaModel.forward``, which loops over ``self.layers[: self.config.num_hidden_layers]`` and
ends with its final norm ``self.norm(hidden_states, adarms_cond)``. Expert layer i attends to
[prefix K/V cached by backbone layer i; its own suffix K/V] (``DynamicCache.update`` concatenates).

How a budget (V, A, D) runs, composed from lerobot's own pieces (nothing pasted):

* prefix: ``PI05Pytorch.embed_prefix``, lerobot's masks, and ``PaliGemmaWithExpertModel.forward``
  with the backbone config's ``num_hidden_layers`` set to V for the call, which fills the K/V cache
  of layers 1..V; a pre-hook on the backbone's final norm reads P_V.
* VLM exit: when V < A, ET_V (a copy of backbone layer V, run by its own forward) over the prefix
  with lerobot's bidirectional prefix mask, then **KV-cache synthesis** writes the K/V of layers
  V < i <= A from its output with layer i's own input RMSNorm, k/v projections and HF Gemma
  rotary (``rotary_emb`` + ``apply_rotary_pos_emb``) at the prefix position ids ``cumsum(pad) - 1``.
* denoising: lerobot's ``euler_integrate`` with D steps over ``PI05Pytorch.denoise_step``, the
  expert config's ``num_hidden_layers`` set to A; a pre-hook on the expert's final norm routes S_A
  through ET_A (a copy of expert layer A, adaRMS-conditioned on the same ``adarms_cond``) first,
  so the expert's own final adaRMS norm and ``action_out_proj`` act on its output.

The policy's config is never changed: D goes to ``euler_integrate`` directly, the layer limits are
restored on exit (context managers).

"Depth" counts layers from 1: ET_V copies the 1-based layer V (0-based index V - 1).
"""

from __future__ import annotations

import contextlib
import copy
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import torch
from torch import nn

from eebench.errors import EEBenchError
from eebench.phases import phase
from eebench.policies.adapter import DistilOutputs, FamilyAdapter, RunOptions, register_adapter
from eebench.policies.hooks import capture_input, capture_layer_inputs, phase_marks, shadow_attribute, truncated_cache
from eebench.policies.pi05_presets import REAL_PI05, GemmaGeometry, Pi05Geometry, SiglipGeometry
from eebench.policies.presets import _CORPUS, Preset, building_directory, eebench_home

# lerobot / transformers internals this adapter composes; a test asserts they exist.
from lerobot.policies.common.flow_matching import euler_integrate  # noqa: E402
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d  # noqa: E402
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE  # noqa: E402
from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb  # noqa: E402

GEOMETRY_FILE = "eebench_pi05.json"  # beside a saved checkpoint: the geometry it was built with
TOKENIZER_DIR = "tokenizer"  # beside a saved checkpoint: the local tokenizer its processor uses


# --- building ------------------------------------------------------------------------------------


@contextlib.contextmanager
def shrunk_pi05(geometry: Pi05Geometry):
    """Build lerobot's pi0.5 at ``geometry`` through its own constructors (no file is edited).

    Within the block, lerobot's variant lookup ``get_gemma_config`` returns ``geometry``'s backbone
    (for ``gemma_2b``) and expert (for ``gemma_300m``), and the PaliGemma / expert constructors get
    the SigLIP sizes and vocabulary of ``geometry`` written into the HF configs lerobot made.
    Everything else (layer classes, adaRMS, kv heads, projector) is lerobot's / transformers'.
    """
    if geometry == REAL_PI05:
        yield
        return
    from lerobot.policies.pi05 import modeling_pi05 as mp

    variants = {"gemma_2b": geometry.backbone, "gemma_300m": geometry.expert}
    saved = (mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM)
    real_get, real_vlm, real_expert = saved

    def get_gemma_config(variant: str):
        if variant not in variants:
            return real_get(variant)
        return mp.GemmaConfig(**asdict(variants[variant]))

    def paligemma(config):
        vision = config.vision_config
        if geometry.vision is not None:
            g = geometry.vision
            vision.hidden_size, vision.num_hidden_layers = g.hidden, g.layers
            vision.num_attention_heads, vision.intermediate_size, vision.patch_size = g.heads, g.intermediate, g.patch_size
        vision.projection_dim = config.text_config.hidden_size  # the projector maps SigLIP to the text width
        if geometry.vocab is not None:
            config.text_config.vocab_size = geometry.vocab
        return real_vlm(config=config)

    def expert(config):
        if geometry.vocab is not None:
            config.vocab_size = geometry.vocab
        return real_expert(config=config)

    mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM = (
        get_gemma_config, paligemma, expert,
    )
    try:
        yield
    finally:
        mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma, mp.PiGemmaForCausalLM = saved


def preset_geometry(preset: Preset) -> Pi05Geometry:
    return preset.extra.get("geometry", REAL_PI05)


def pi05_config(preset: Preset, device: str = "cpu"):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    s = preset.image_size
    inputs = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, s, s)) for cam in preset.cameras}
    inputs[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(preset.state_dim,))
    return PI05Config(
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


def build_pi05_preset(preset: Preset, device: str = "cpu", meta: bool = False):
    """Build a pi0.5 preset locally (random weights from ``preset.seed``); ``meta``: no memory."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from eebench.policies.load import LoadedPolicy, _quiet_lerobot, freeze

    geometry = preset_geometry(preset)
    config = pi05_config(preset, device)
    with _quiet_lerobot(), shrunk_pi05(geometry):
        if meta:
            config.device = "meta"  # PI05Policy ends with model.to(config.device); lerobot validates only at init
            with torch.device("meta"):
                policy = PI05Policy(config)
        else:
            torch.manual_seed(preset.seed)
            policy = PI05Policy(config)
    freeze(policy)
    pre, post = make_processors(config, local_tokenizer_dir())
    return LoadedPolicy(policy, pre, post, family="pi05", source=preset.name, revision=preset.fingerprint(), preset=preset,
                        meta={"geometry": asdict(geometry)})


def make_processors(config, tokenizer_dir: str | Path, dataset_stats=None):
    """lerobot's pi0.5 pre/post-processors with the tokenizer step reading ``tokenizer_dir``.

    ``make_pi05_pre_post_processors`` hard-codes the hub tokenizer ``google/paligemma-3b-pt-224``;
    only that name is replaced, every step is lerobot's.
    """
    from lerobot.policies.pi05 import processor_pi05

    real_step = processor_pi05.TokenizerProcessorStep

    def tokenizer_step(**kwargs):
        return real_step(**{**kwargs, "tokenizer_name": str(tokenizer_dir)})

    processor_pi05.TokenizerProcessorStep = tokenizer_step
    try:
        return processor_pi05.make_pi05_pre_post_processors(config, dataset_stats=dataset_stats)
    finally:
        processor_pi05.TokenizerProcessorStep = real_step


# --- a local Gemma-style tokenizer ---------------------------------------------------------------

_GEMMA_SPECIALS = ["<pad>", "<eos>", "<bos>", "<unk>"]  # ids 0..3, as in Gemma / PaliGemma
_PI05_PROMPT = "Task: {}, State: {};\nAction: "


def local_tokenizer_dir(vocab_size: int = 1024) -> Path:
    """A small byte-level BPE tokenizer with PaliGemma's special-token layout, built on first use.

    pad 0, eos 1, bos 2, unk 3; a <bos> is prepended like PaliGemma's tokenizer. Trained on the
    benchmarks' task sentences in lerobot's pi0.5 prompt format (``Task: ..., State: 0 .. 255;``).
    Its ids fit every pi0.5 preset's embedding (tiny: 1024 rows; real: 257152).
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
        sentences = [s.strip() + "." for s in _CORPUS.replace("\n", " ").split(".") if s.strip()]
        states = " ".join(str(i) for i in range(256))
        lines = [_PI05_PROMPT.format(s.lower(), states) for s in sentences] + sentences * 4
        tok.train_from_iterator(lines, trainer=trainer)
        tok.post_processor = processors.TemplateProcessing(single="<bos> $A", pair="<bos> $A $B", special_tokens=[("<bos>", 2)])
        PreTrainedTokenizerFast(
            tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>",
            model_max_length=8192,
        ).save_pretrained(tmp)
    return target


# --- checkpoints ---------------------------------------------------------------------------------


def save_pi05_checkpoint(loaded, directory: str | Path) -> Path:
    """lerobot's ``save_pretrained`` for policy and processors, plus the geometry and the tokenizer.

    The processor config names the tokenizer directory it was built with; ``load_policy`` points it
    at the copy inside the checkpoint (``tokenizer/``), so the directory is self-contained.
    """
    directory = Path(directory)
    loaded.policy.save_pretrained(directory)
    loaded.preprocessor.save_pretrained(directory)
    loaded.postprocessor.save_pretrained(directory)
    shutil.copytree(local_tokenizer_dir(), directory / TOKENIZER_DIR, dirs_exist_ok=True)
    geometry = preset_geometry(loaded.preset) if loaded.preset else REAL_PI05
    (directory / GEOMETRY_FILE).write_text(json.dumps(asdict(geometry), indent=2))
    return directory


def checkpoint_geometry(path_or_id: str) -> Pi05Geometry:
    """The geometry of a checkpoint saved by eebench (``eebench_pi05.json``); real size otherwise."""
    file = Path(path_or_id) / GEOMETRY_FILE
    if not file.is_file():
        return REAL_PI05
    data = json.loads(file.read_text())
    return Pi05Geometry(
        backbone=GemmaGeometry(**data["backbone"]), expert=GemmaGeometry(**data["expert"]),
        vision=SiglipGeometry(**data["vision"]) if data.get("vision") else None, vocab=data.get("vocab"),
    )


def pretrained_overrides(path_or_id: str) -> dict:
    """Processor overrides for lerobot's ``make_pre_post_processors``: a local tokenizer if the checkpoint has one."""
    local = Path(path_or_id) / TOKENIZER_DIR
    return {"tokenizer_processor": {"tokenizer_name": str(local)}} if local.is_dir() else {}


# --- the adapter ---------------------------------------------------------------------------------


@register_adapter
class PI05Adapter(FamilyAdapter):
    family = "pi05"

    def __init__(self, policy) -> None:
        super().__init__(policy)
        self.model = policy.model  # PI05Pytorch
        self.pwe = self.model.paligemma_with_expert  # PaliGemmaWithExpertModel
        self.text = self.pwe.paligemma.model.language_model  # PiGemmaModel (backbone)
        self.expert = self.pwe.gemma_expert.model  # PiGemmaModel (adaRMS action expert)
        if len(self.text.layers) != len(self.expert.layers):
            raise EEBenchError(
                f"pi0.5 with {len(self.expert.layers)} expert layers for {len(self.text.layers)} backbone layers is not "
                "supported: eebench needs the expert as deep as the backbone (the paper's setting)"
            )

    # --- geometry ---
    @property
    def backbone_depth(self) -> int:
        return len(self.text.layers)

    @property
    def expert_depth(self) -> int:
        return len(self.expert.layers)

    @property
    def default_steps(self) -> int:
        return self.policy.config.num_inference_steps

    # --- exits ---
    def default_exit_depths(self, depth: int) -> tuple[int, ...]:
        # the paper's pi0.5 depths (Table "Training hyperparameters") for the real 18-layer model
        return (6, 9, 12, 14, 16) if depth == 18 else super().default_exit_depths(depth)

    def new_vlm_exit(self, depth: int) -> nn.Module:
        return _copy_layer(self.text.layers[depth - 1])

    def new_expert_exit(self, depth: int) -> nn.Module:
        return _copy_layer(self.expert.layers[depth - 1])

    def vlm_exit_forward(self, block, p_v, position_ids, mask_4d):
        """ET_V over the prefix: the layer's own forward, lerobot's bidirectional prefix mask."""
        return block(
            p_v, attention_mask=mask_4d, position_ids=position_ids,
            position_embeddings=self.text.rotary_emb(p_v, position_ids),
        )

    def expert_exit_forward(self, block, s_a, adarms_cond):
        """ET_A over the H action tokens with causal attention, adaRMS on the expert's ``adarms_cond``.

        RoPE is relative, so positions 0..H-1 give the same attention as the suffix's own positions.
        """
        b, h = s_a.shape[:2]
        positions = torch.arange(h, device=s_a.device)[None].expand(b, h)
        causal = torch.ones(h, h, dtype=torch.bool, device=s_a.device).tril()[None].expand(b, h, h)
        return block(
            s_a, attention_mask=prepare_attention_masks_4d(causal), position_ids=positions,
            position_embeddings=self.expert.rotary_emb(s_a, positions), adarms_cond=adarms_cond,
        )

    # --- KV-cache synthesis ---
    def synthesise_kv(self, layer: int, hidden, position_ids):
        """K/V of backbone layer ``layer`` (1-based) from ``hidden``: its RMSNorm, k/v projections, Gemma rotary.

        Returned as (B, M, kv_heads, head_dim) (keys after rotary), like the SmolVLA adapter.
        """
        block = self.text.layers[layer - 1]
        attn = block.self_attn
        h, _ = block.input_layernorm(hidden)
        shape = (*h.shape[:-1], -1, attn.head_dim)
        keys = attn.k_proj(h).view(shape).transpose(1, 2)
        values = attn.v_proj(h).view(shape).transpose(1, 2)
        cos, sin = self.text.rotary_emb(h, position_ids)
        _, keys = apply_rotary_pos_emb(keys, keys, cos, sin)
        return keys.transpose(1, 2), values.transpose(1, 2)

    def layer_kv(self, layer: int, hidden, position_ids, pad_masks):
        """What backbone layer ``layer`` itself stores in the cache for ``hidden`` (its own forward)."""
        from transformers import DynamicCache

        cache = DynamicCache()
        mask = prepare_attention_masks_4d(pad_masks[:, None, :].expand(-1, pad_masks.shape[1], -1))
        block = self.text.layers[layer - 1]
        block(
            hidden, attention_mask=mask, position_ids=position_ids, past_key_values=cache, use_cache=True,
            position_embeddings=self.text.rotary_emb(hidden, position_ids),
        )
        stored = cache.layers[block.self_attn.layer_idx]
        return stored.keys.transpose(1, 2), stored.values.transpose(1, 2)

    # --- running a budget ---
    @contextlib.contextmanager
    def limit_depth(self, model, depth: int):
        """``PiGemmaModel.forward`` runs ``self.layers[: config.num_hidden_layers]``: limit it for the block."""
        saved = model.config.num_hidden_layers
        model.config.num_hidden_layers = depth
        try:
            yield
        finally:
            model.config.num_hidden_layers = saved

    def prefix_inputs(self, images, img_masks, tokens, masks):
        """(embeddings, pad masks, 4-D additive mask, position ids) of the prefix, as lerobot builds them."""
        embs, pad_masks, att_masks = self.model.embed_prefix(images, img_masks, tokens, masks)
        mask_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        return embs, pad_masks, mask_4d, torch.cumsum(pad_masks, dim=1) - 1

    def run_prefix(self, embs, mask_4d, position_ids, depth: int):
        """Backbone layers 1..depth over the prefix (lerobot's call); returns (P_depth, cache)."""
        self.text.config._attn_implementation = "eager"  # noqa: SLF001  (as lerobot's sample_actions does)
        with self.limit_depth(self.text, depth), capture_input(self.text.norm) as p, phase("backbone"):
            _, cache = self.pwe.forward(
                attention_mask=mask_4d, position_ids=position_ids, past_key_values=None,
                inputs_embeds=[embs, None], use_cache=True,
            )
        return p.value, cache

    def prefix_pass(self, budget, exits, options: RunOptions, embs, mask_4d, position_ids, capture=None):
        """Prefix to depth V, then the VLM exit and the K/V of layers V < i <= A. Returns the cache."""
        v, a = budget.V, budget.A
        p_v, cache = self.run_prefix(embs, mask_4d, position_ids, v)
        if capture is not None:
            capture["p_v"] = p_v
        if v < a:
            if options.truncate:
                p = p_v
            else:
                with phase("vlm_exit"):
                    p = self.vlm_exit_forward(exits.vlm_exit(v), p_v, position_ids, mask_4d)
            if capture is not None:
                capture["p_exit"] = p
            if options.kv_synthesis:
                with phase("kv_synthesis"):
                    for index in range(v, a):
                        keys, values = self.synthesise_kv(index + 1, p, position_ids)
                        cache.update(keys.transpose(1, 2), values.transpose(1, 2), index)
            else:
                with phase("backbone"):
                    rotary = self.text.rotary_emb(p, position_ids)
                    for index in range(v, a):
                        p = self.text.layers[index](
                            p, attention_mask=mask_4d, position_ids=position_ids, past_key_values=cache,
                            use_cache=True, position_embeddings=rotary,
                        )
        return cache

    @contextlib.contextmanager
    def expert_to_depth(self, a: int, exits, options: RunOptions):
        """Denoising with the expert limited to A layers, its output routed through ET_A."""
        with contextlib.ExitStack() as stack:
            stack.enter_context(self.limit_depth(self.expert, a))
            if a < self.expert_depth and not options.truncate:
                block = exits.expert_exit(a)

                def route(_module, args):
                    hidden, cond = args[0], args[1] if len(args) > 1 else None
                    with phase("expert_exit"):
                        return (self.expert_exit_forward(block, hidden, cond), *args[1:])

                handle = self.expert.norm.register_forward_pre_hook(route)
                stack.callback(handle.remove)
            yield

    def budget_sampler(self, budget, exits, options: RunOptions):
        model, cfg = self.model, self.policy.config

        @torch.no_grad()
        def sample_actions(images, img_masks, tokens, masks, noise=None, num_steps=None, **kwargs):
            # ``num_steps`` is the stock signature's D; the budget's D takes its place.
            if noise is None:
                noise = model.sample_noise((tokens.shape[0], cfg.chunk_size, cfg.max_action_dim), tokens.device)
            with phase("prefix"):
                embs, pad_masks, mask_4d, position_ids = self.prefix_inputs(images, img_masks, tokens, masks)
                cache = self.prefix_pass(budget, exits, options, embs, mask_4d, position_ids)

            def step(x_t, t):
                with phase("expert"):
                    return model.denoise_step(prefix_pad_masks=pad_masks, past_key_values=cache, x_t=x_t, timestep=t)

            with self.expert_to_depth(budget.A, exits, options), phase("denoising"):
                return euler_integrate(
                    step,
                    noise,
                    budget.D,
                    rtc_processor=model.rtc_processor,
                    rtc_enabled=model._rtc_enabled(),  # noqa: SLF001
                    inference_delay=kwargs.get("inference_delay"),
                    prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
                    execution_horizon=kwargs.get("execution_horizon"),
                )

        return sample_actions

    def phase_hooks(self):
        """Report the parts lerobot runs itself: SigLIP tower + projector, the backbone's final norm,
        the action/time projections (``embed_suffix`` is shadowed per instance, as
        ``install_sampler`` does) and ``action_out_proj``."""
        vlm = self.pwe.paligemma.model
        return phase_marks([(vlm.vision_tower, "vision"), (vlm.multi_modal_projector, "vision"),
                            (self.text.norm, "backbone_norm"), (self.model.action_out_proj, "action_io")], self.model)

    def install_sampler(self, sampler):
        return shadow_attribute(self.model, "sample_actions", sampler)

    # --- inputs ---
    def sample_batch(self, batch_size: int = 1, lang_tokens: int | None = None, seed: int = 0) -> dict:
        """Images in [0, 1] for every camera, a state, and ``lang_tokens`` valid prompt tokens.

        The prompt is padded to the config's ``tokenizer_max_length`` like lerobot's processor does
        (padding="max_length"); ``lang_tokens`` of them are valid (default: all).
        """
        cfg = self.policy.config
        gen = torch.Generator().manual_seed(seed)
        device = next(self.policy.parameters()).device
        batch = {}
        for key, feature in cfg.image_features.items():
            if ".empty_camera_" not in key:  # lerobot feeds absent cameras as -1 images, masked out
                batch[key] = torch.rand(batch_size, *feature.shape, generator=gen)
        batch[OBS_STATE] = torch.rand(batch_size, cfg.robot_state_feature.shape[0], generator=gen) * 2 - 1
        total = cfg.tokenizer_max_length
        n = min(lang_tokens or total, total)
        vocab = self.text.get_input_embeddings().num_embeddings
        tokens = torch.randint(4, max(5, min(vocab, 1024)), (batch_size, total), generator=gen)
        mask = torch.zeros(batch_size, total, dtype=torch.bool)
        mask[:, :n] = True
        batch[OBS_LANGUAGE_TOKENS] = torch.where(mask, tokens, torch.zeros_like(tokens))
        batch[OBS_LANGUAGE_ATTENTION_MASK] = mask
        return {k: v.to(device) for k, v in batch.items()}

    def noise_shape(self, batch_size: int) -> tuple[int, ...]:
        cfg = self.policy.config
        return (batch_size, cfg.chunk_size, cfg.max_action_dim)

    def batch_prefix_inputs(self, batch: dict):
        images, img_masks = self.policy._preprocess_images(batch)  # noqa: SLF001  (lerobot's own image path)
        return self.prefix_inputs(images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK])

    def prefix_states(self, batch: dict):
        embs, _, _, position_ids = self.batch_prefix_inputs(batch)
        return embs, position_ids

    # --- distillation ---
    def distil_forward(self, batch, exits, noise, time, actions) -> DistilOutputs:
        """Teacher and every exit at one (x_t, tau), the way inference runs (prefix cache, one step).

        The teacher pass records P_V at every VLM exit depth (pre-hooks on each layer's input norm)
        and S_A at every expert exit depth; students start from those detached states, so each
        exit's loss reaches only that exit's parameters.
        """
        model, n, h = self.model, self.backbone_depth, self.policy.config.chunk_size
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
        u = noise - actions
        embs, pad_masks, mask_4d, position_ids = self.batch_prefix_inputs(batch)
        self.expert.config._attn_implementation = "eager"  # noqa: SLF001  (as lerobot's denoise_step does)

        vlm_depths, expert_depths = exits.vlm_depths, exits.expert_depths
        with torch.no_grad():
            with capture_layer_inputs(self.text.layers, vlm_depths) as p_states:
                p_last, cache = self.run_prefix(embs, mask_4d, position_ids, n)
            with capture_layer_inputs(self.expert.layers, expert_depths) as s_states:
                v_teacher = model.denoise_step(prefix_pad_masks=pad_masks, past_key_values=cache, x_t=x_t, timestep=time)
            adarms_cond = model.embed_suffix(x_t, time)[3]

        v_vlm, p_vlm = {}, {}
        for v in vlm_depths:
            p = self.vlm_exit_forward(exits.vlm_exit(v), p_states[v], position_ids, mask_4d)
            student = truncated_cache(cache, v)
            for index in range(v, n):
                keys, values = self.synthesise_kv(index + 1, p, position_ids)
                student.update(keys.transpose(1, 2), values.transpose(1, 2), index)
            v_vlm[v] = model.denoise_step(prefix_pad_masks=pad_masks, past_key_values=student, x_t=x_t, timestep=time)
            p_vlm[v] = p

        v_expert = {}
        for a in expert_depths:
            s = self.expert_exit_forward(exits.expert_exit(a), s_states[a], adarms_cond)
            out, _ = self.expert.norm(s, adarms_cond)
            v_expert[a] = model.action_out_proj(out[:, -h:].to(torch.float32))

        return DistilOutputs(
            v_teacher=v_teacher, u_target=u, v_vlm=v_vlm, p_vlm=p_vlm, p_last=p_last,
            prefix_mask=pad_masks, v_expert=v_expert,
        )


def _copy_layer(layer: nn.Module) -> nn.Module:
    """A trainable copy of a decoder layer that shares the layer's HF config object.

    Sharing the config (not copying it) keeps the exit on whatever attention implementation
    lerobot selects for the stack it belongs to (``eager`` at inference).
    """
    config = layer.self_attn.config
    block = copy.deepcopy(layer, memo={id(config): config})
    for p in block.parameters():
        p.requires_grad_(True)
    return block
