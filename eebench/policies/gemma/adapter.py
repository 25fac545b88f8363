"""The adapter base of the PaliGemma + Gemma-expert families (pi0, pi0.5; lerobot 0.6.1).

lerobot's ``PI0Pytorch`` / ``PI05Pytorch`` = PaliGemma (``gemma_2b`` backbone, plain RMSNorm) + a
Gemma action expert (``gemma_300m``). Both streams run through ``PiGemmaModel.forward``, which loops
over ``self.layers[: self.config.num_hidden_layers]`` and ends with ``self.norm(hidden_states,
adarms_cond)``. Expert layer i attends to [prefix K/V cached by backbone layer i; its own suffix
K/V] (``DynamicCache.update`` concatenates). The families differ only in the suffix: pi0.5's
expert norms are adaptive (adaRMS on the time embedding ``adarms_cond``) and its state is in the
prompt; pi0's state is a suffix token and its time is fused into the action tokens. The
subclasses say that much (``denoise``, ``expert_condition``, ``batch_prefix``).

The hooks of the shared budget control flow (``eebench.policies.adapter``), from lerobot's own
pieces (nothing pasted):

* prefix: the model's ``embed_prefix``, lerobot's masks, and ``PaliGemmaWithExpertModel.forward``
  with the backbone config's ``num_hidden_layers`` set to V for the call;
* VLM exit: ET_V (a copy of backbone layer V, run by its own forward) with lerobot's
  bidirectional prefix mask; **KV-cache synthesis** with layer i's own input RMSNorm, k/v
  projections and HF Gemma rotary (``rotary_emb`` + ``apply_rotary_pos_emb``) at ``cumsum(pad) - 1``;
* denoising: the model's ``denoise_step``, the expert config's ``num_hidden_layers`` set to A; ET_A
  is a copy of expert layer A (conditioned like the expert's own layers), routed before the
  expert's final norm.

The policy's config is never changed: D goes to ``euler_integrate`` directly, the layer limits are
restored on exit (context managers). "Depth" counts layers from 1: ET_V copies layer index V - 1.
"""

from __future__ import annotations

import copy

import torch

# lerobot / transformers internals this adapter composes; the family tests assert they exist.
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d  # noqa: E402
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS  # noqa: E402
from torch import nn
from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb  # noqa: E402

from eebench.policies.adapter import FamilyAdapter, Prefix, require_equal_depths
from eebench.policies.gemma.geometry import PAPER_EXITS
from eebench.policies.hooks import causal_positions, phase_marks, setting


class GemmaFamilyAdapter(FamilyAdapter):
    """Everything pi0 and pi0.5 share; a subclass names its suffix (``denoise``, ``expert_condition``)."""

    family_label = "PaliGemma"  # for messages
    prompt_padded = True  # lerobot's processor pads the prompt to tokenizer_max_length
    first_token_id = 4  # past pad, eos, bos, unk

    def __init__(self, policy) -> None:
        super().__init__(policy)
        self.pwe = self.with_expert = self.model.paligemma_with_expert  # PaliGemmaWithExpertModel
        self.text = self.pwe.paligemma.model.language_model  # PiGemmaModel (backbone)
        self.expert = self.pwe.gemma_expert.model  # PiGemmaModel (action expert)
        require_equal_depths(self.family_label, len(self.text.layers), len(self.expert.layers))

    # --- geometry ---
    @property
    def default_steps(self) -> int:
        return self.policy.config.num_inference_steps

    def backbone_vocab(self) -> int:
        # the local tokenizer's ids (1024); a real-size embedding has more rows than it uses
        return min(self.text.get_input_embeddings().num_embeddings, 1024)

    # --- exits ---
    def default_exit_depths(self, depth: int) -> tuple[int, ...]:
        # the paper's depths for the real 18-layer Gemma (Table "Training hyperparameters")
        return PAPER_EXITS if depth == 18 else super().default_exit_depths(depth)

    def new_vlm_exit(self, depth: int) -> nn.Module:
        return _copy_layer(self.text.layers[depth - 1])

    def new_expert_exit(self, depth: int) -> nn.Module:
        return _copy_layer(self.expert.layers[depth - 1])

    def vlm_exit_forward(self, block, p_v, prefix: Prefix):
        """ET_V over the prefix: the layer's own forward, lerobot's bidirectional prefix mask."""
        return block(
            p_v, attention_mask=prefix.attention, position_ids=prefix.position_ids,
            position_embeddings=self.text.rotary_emb(p_v, prefix.position_ids),
        )

    def expert_exit_forward(self, block, s_a, condition=None):
        """ET_A over the suffix tokens with causal attention, conditioned like the expert's layers.

        RoPE is relative, so positions 0..S-1 give the same attention as the suffix's own positions.
        """
        positions, causal = causal_positions(s_a)
        return block(
            s_a, attention_mask=prepare_attention_masks_4d(causal), position_ids=positions,
            position_embeddings=self.expert.rotary_emb(s_a, positions), adarms_cond=condition,
        )

    # --- KV-cache synthesis ---
    def synthesise_kv(self, layer: int, hidden, position_ids):
        """K/V of backbone layer ``layer`` (1-based) from ``hidden``: its RMSNorm, k/v projections, Gemma rotary.

        Returned as (B, M, kv_heads, head_dim) (keys after rotary).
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

    # --- the pieces of one forward ---
    def limit_depth(self, model, depth: int):
        """``PiGemmaModel.forward`` runs ``self.layers[: config.num_hidden_layers]``: limit it for the block."""
        return setting(model.config, num_hidden_layers=depth)

    def limit_backbone(self, depth: int):
        return self.limit_depth(self.text, depth)

    def limit_expert(self, depth: int):
        return self.limit_depth(self.expert, depth)

    def embed_prefix(self, images, img_masks, tokens, masks, state=None) -> Prefix:
        embs, pad_masks, att_masks = self.model.embed_prefix(images, img_masks, tokens, masks)
        mask_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        return Prefix(embs, pad_masks, mask_4d, torch.cumsum(pad_masks, dim=1) - 1, state)

    def batch_prefix(self, batch: dict, state=None) -> Prefix:
        images, img_masks = self.policy._preprocess_images(batch)  # noqa: SLF001  (lerobot's own image path)
        return self.embed_prefix(
            images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state
        )

    def backbone_forward(self, prefix: Prefix):
        self.text.config._attn_implementation = "eager"  # noqa: SLF001  (as lerobot's sample_actions does)
        return super().backbone_forward(prefix)

    def run_backbone_layers(self, p, prefix: Prefix, cache, start: int, stop: int):
        rotary = self.text.rotary_emb(p, prefix.position_ids)
        for index in range(start, stop):
            p = self.text.layers[index](
                p, attention_mask=prefix.attention, position_ids=prefix.position_ids, past_key_values=cache,
                use_cache=True, position_embeddings=rotary,
            )
        return p

    def expert_head(self, s, condition=None):
        out, _ = self.expert.norm(s, condition)
        return self.model.action_out_proj(out[:, -self.policy.config.chunk_size :].to(torch.float32))

    def phase_hooks(self):
        """Report the parts lerobot runs itself: SigLIP tower + projector, the backbone's final norm,
        the action/time projections (``embed_suffix`` is shadowed per instance, as
        ``install_sampler`` does) and ``action_out_proj``."""
        vlm = self.pwe.paligemma.model
        return phase_marks([(vlm.vision_tower, "vision"), (vlm.multi_modal_projector, "vision"),
                            (self.text.norm, "backbone_norm"), (self.model.action_out_proj, "action_io")], self.model)

    def analytic_flops(self, budget, lang_tokens: int, kv_synthesis: bool = True) -> dict:
        from eebench.policies.gemma.analytic import gemma_flops, gemma_geometry

        g = gemma_geometry(self.policy, self.suffix_layout())
        return gemma_flops(g, budget.V, budget.A, budget.D, self.backbone_depth, kv_synthesis)

    def suffix_layout(self) -> dict:
        """What the family's suffix adds to the analytic count (see ``eebench.policies.gemma.analytic``)."""
        raise NotImplementedError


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
