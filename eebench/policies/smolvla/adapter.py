"""SmolVLA adapter: the only module that knows lerobot's SmolVLA internals (lerobot 0.6.1).

The hooks of the shared budget control flow (``eebench.policies.adapter``), from lerobot's own
pieces (nothing pasted):

* prefix: ``VLAFlowMatching.embed_prefix`` and ``SmolVLMWithExpertModel.forward`` with its layer
  count limited to V (the loop runs ``range(num_vlm_layers)``), which fills the K/V cache of
  layers 1..V; a pre-hook on the text model's final norm reads P_V (the residual stream).
* VLM exit: when V < A, the Exit Transformer ET_V (a copy of backbone layer V) runs over the
  prefix with bidirectional attention, then **KV-cache synthesis** writes the K/V of layers
  V < i <= A from its output with layer i's own input RMSNorm, k/v projections and lerobot's
  ``apply_rope`` at the prefix position ids (``cumsum(pad) - 1``): nothing else of those layers runs.
* denoising: lerobot's ``euler_integrate`` with D steps over ``VLAFlowMatching.denoise_step``,
  the expert limited to A layers; a pre-hook on the expert's final norm routes S_A through the
  expert exit ET_A first, so the policy's own final norm and ``action_out_proj`` act on its output.

Exit blocks. A VLM exit is an exact copy of backbone layer V (all backbone layers are alike). The
expert alternates self-attention layers (joint attention over [prefix; suffix]) and cross-attention
layers (``self_attn_every_n_layers=2``: odd 0-based indices) whose k/v projections take the
backbone's cached K/V (width kv_heads x head_dim), not action tokens. An expert exit at such a
depth is the closest faithful block: the cross layer's norms, q/o projections and MLP, with the
k/v projections of the nearest preceding expert self-attention layer, which do map action-token
states to keys and values. It attends causally over the H action tokens and only to them.

"Depth" counts layers from 1: ET_V copies the 1-based layer V (0-based index V - 1).
"""

from __future__ import annotations

import copy

import torch

# lerobot internals this adapter composes; a test asserts they exist so an upgrade fails loudly.
from lerobot.policies.common.vla_utils import make_att_2d_masks  # noqa: E402
from lerobot.policies.smolvla.smolvlm_with_expert import apply_rope  # noqa: E402
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS  # noqa: E402
from torch import nn

from eebench.errors import EEBenchError
from eebench.policies.adapter import FamilyAdapter, Prefix, register_adapter, require_equal_depths
from eebench.policies.hooks import causal_positions, phase_marks, setting


@register_adapter
class SmolVLAAdapter(FamilyAdapter):
    family = "smolvla"
    # the paper's SmolVLA rows: {8, 16, 24} of 32 layers (LIBERO), {4, 8, 12} of 16 (Meta-World)
    paper_exit_fractions = (8 / 32, 16 / 32, 24 / 32)
    first_token_id = 64  # past SmolVLM's special tokens

    def __init__(self, policy) -> None:
        super().__init__(policy)
        self.vwe = self.with_expert = self.model.vlm_with_expert  # SmolVLMWithExpertModel
        self.text = self.vwe.get_vlm_model().text_model
        self.expert = self.vwe.lm_expert
        require_equal_depths("SmolVLA", self.vwe.num_vlm_layers, self.vwe.num_expert_layers)
        if not policy.config.use_cache:
            raise EEBenchError("SmolVLA with use_cache=False is not supported: budgets need the prefix K/V cache "
                "(set \"use_cache\": true in the checkpoint's config.json)")
        self.head_dim = self.vwe.vlm.config.text_config.head_dim

    # --- geometry ---
    @property
    def default_steps(self) -> int:
        return self.policy.config.num_steps

    def backbone_vocab(self) -> int:
        return self.text.get_input_embeddings().num_embeddings

    def is_cross_layer(self, index: int) -> bool:
        """Whether 0-based expert layer ``index`` cross-attends to the cached prefix K/V."""
        n = self.vwe.self_attn_every_n_layers
        return "cross" in self.vwe.attention_mode and not (n > 0 and index % n == 0)

    # --- exits ---
    def new_vlm_exit(self, depth: int) -> nn.Module:
        return _trainable(copy.deepcopy(self.text.layers[depth - 1]))

    def new_expert_exit(self, depth: int) -> nn.Module:
        index = depth - 1
        block = copy.deepcopy(self.expert.layers[index])
        if self.is_cross_layer(index):
            source = next(j for j in range(index - 1, -1, -1) if not self.is_cross_layer(j))
            block.self_attn.k_proj = copy.deepcopy(self.expert.layers[source].self_attn.k_proj)
            block.self_attn.v_proj = copy.deepcopy(self.expert.layers[source].self_attn.v_proj)
        return _trainable(block)

    # --- one transformer block, run with lerobot's attention code ---
    def run_block(self, layer, stream: int, hidden, position_ids, mask, cache=None, layer_idx: int = 0):
        """One decoder block over one stream (0: backbone prefix, 1: expert suffix).

        Attention is lerobot's ``forward_attn_layer`` (input norm, q/k/v, ``apply_rope``, eager
        attention; with ``cache`` it also stores this block's K/V at ``layer_idx``); the residual,
        post-attention norm and MLP follow lerobot's layer loop.
        """
        slots = [None] * (layer_idx + 1)
        per_stream = [list(slots), list(slots)]
        per_stream[stream][layer_idx] = layer
        inputs = [hidden, None] if stream == 0 else [None, hidden]
        (att,), _ = self.vwe.forward_attn_layer(
            per_stream, inputs, layer_idx, position_ids, mask, hidden.shape[0], self.head_dim,
            use_cache=cache is not None, past_key_values=cache,
        )
        att = att.to(layer.self_attn.o_proj.weight.dtype)
        # In-place residuals exactly as lerobot's layer loop, so a block costs the same FLOPs
        # (torch.profiler counts aten::add but not aten::add_).
        out = layer.self_attn.o_proj(att)
        out += hidden
        residual = out.clone()
        out = layer.mlp(layer.post_attention_layernorm(out))
        out += residual
        return out

    def vlm_exit_forward(self, block, p_v, prefix: Prefix):
        """ET_V over the prefix with bidirectional attention among valid tokens."""
        pad_masks = prefix.pad_masks
        mask = pad_masks[:, None, :].expand(-1, pad_masks.shape[1], -1)
        return self.run_block(block, 0, p_v, prefix.position_ids, mask)

    def expert_exit_forward(self, block, s_a, condition=None):
        """ET_A over the H action tokens with causal attention (RoPE is relative: positions 0..H-1)."""
        positions, causal = causal_positions(s_a)
        return self.run_block(block, 1, s_a, positions, causal)

    # --- KV-cache synthesis ---
    def synthesise_kv(self, layer: int, hidden, position_ids):
        """K/V of backbone layer ``layer`` (1-based) from ``hidden``: its RMSNorm, k/v projections, RoPE."""
        block = self.text.layers[layer - 1]
        h = block.input_layernorm(hidden).to(block.self_attn.k_proj.weight.dtype)
        shape = (*h.shape[:-1], -1, self.head_dim)
        keys = apply_rope(block.self_attn.k_proj(h).view(shape), position_ids)
        values = block.self_attn.v_proj(h).view(shape)
        return keys, values

    def layer_kv(self, layer: int, hidden, position_ids, pad_masks):
        """What backbone layer ``layer`` itself stores in the cache for ``hidden`` (lerobot's code)."""
        from transformers import DynamicCache

        cache = DynamicCache()
        mask = pad_masks[:, None, :].expand(-1, pad_masks.shape[1], -1)
        per_stream = [list(self.text.layers), [None] * self.backbone_depth]
        self.vwe.forward_attn_layer(
            per_stream, [hidden, None], layer - 1, position_ids, mask, hidden.shape[0], self.head_dim,
            use_cache=True, past_key_values=cache,
        )
        return cache.layers[layer - 1].keys.transpose(1, 2), cache.layers[layer - 1].values.transpose(1, 2)

    # --- the pieces of one forward ---
    def limit_depth(self, depth: int):
        """Run only the first ``depth`` layers of both streams (lerobot loops over num_vlm_layers)."""
        return setting(self.vwe, num_vlm_layers=depth, num_expert_layers=depth)

    def limit_backbone(self, depth: int):
        return self.limit_depth(depth)

    def limit_expert(self, depth: int):
        # one loop runs both streams: the expert's layer i reads the prefix cache of layer i
        return self.limit_depth(depth)

    def embed_prefix(self, images, img_masks, tokens, masks, state=None) -> Prefix:
        embs, pad_masks, att_masks = self.model.embed_prefix(images, img_masks, tokens, masks, state=state)
        return Prefix(embs, pad_masks, make_att_2d_masks(pad_masks, att_masks), torch.cumsum(pad_masks, dim=1) - 1)

    def batch_prefix(self, batch: dict) -> Prefix:
        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        return self.embed_prefix(
            images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state
        )

    def run_backbone_layers(self, p, prefix: Prefix, cache, start: int, stop: int):
        for index in range(start, stop):
            p = self.run_block(
                self.text.layers[index], 0, p, prefix.position_ids, prefix.attention, cache=cache, layer_idx=index
            )
        return p

    def denoise(self, prefix: Prefix, cache, x_t, timestep):
        return self.model.denoise_step(
            x_t=x_t, prefix_pad_masks=prefix.pad_masks, past_key_values=cache, timestep=timestep
        )

    def expert_head(self, s, condition=None):
        out = self.expert.norm(s)[:, -self.policy.config.chunk_size :].to(torch.float32)
        return self.model.action_out_proj(out)

    # --- precision, profiling ---
    def cast(self, dtype, exits) -> None:
        """lerobot's SmolVLA runs the VLM in ``dtype`` (it loads it so) and everything else in float32."""
        self.vwe.vlm.to(dtype)
        exits.vlm.to(dtype)

    def phase_hooks(self):
        """Report the parts lerobot runs itself: vision tower + connector, action/time projections
        (``embed_suffix`` is shadowed per instance, as ``install_sampler`` does), the final norm."""
        vlm = self.vwe.get_vlm_model()
        return phase_marks([(vlm.vision_model, "vision"), (vlm.connector, "vision"), (self.text.norm, "backbone_norm"),
                            (self.model.action_out_proj, "action_io")], self.model)

    def analytic_flops(self, budget, lang_tokens: int, kv_synthesis: bool = True) -> dict:
        from eebench.policies.smolvla.analytic import smolvla_flops, smolvla_geometry

        g = smolvla_geometry(self.policy, lang_tokens)
        return smolvla_flops(g, budget.V, budget.A, budget.D, self.backbone_depth, kv_synthesis)


def _trainable(module: nn.Module) -> nn.Module:
    for p in module.parameters():
        p.requires_grad_(True)
    return module
