"""SmolVLA adapter: the only module that knows lerobot's SmolVLA internals (lerobot 0.6.1).

How a budget (V, A, D) runs, composed from lerobot's own pieces (nothing pasted):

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

import contextlib
import copy

import torch
from torch import nn

from eebench.errors import EEBenchError
from eebench.phases import phase
from eebench.policies.adapter import DistilOutputs, FamilyAdapter, RunOptions, register_adapter
from eebench.policies.hooks import capture_input, capture_layer_inputs, phase_marks, shadow_attribute, truncated_cache

# lerobot internals this adapter composes; a test asserts they exist so an upgrade fails loudly.
from lerobot.policies.common.flow_matching import euler_integrate  # noqa: E402
from lerobot.policies.common.vla_utils import make_att_2d_masks  # noqa: E402
from lerobot.policies.smolvla.smolvlm_with_expert import apply_rope  # noqa: E402
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE  # noqa: E402


@register_adapter
class SmolVLAAdapter(FamilyAdapter):
    family = "smolvla"

    def __init__(self, policy) -> None:
        super().__init__(policy)
        self.model = policy.model  # VLAFlowMatching
        self.vwe = self.model.vlm_with_expert  # SmolVLMWithExpertModel
        self.text = self.vwe.get_vlm_model().text_model
        self.expert = self.vwe.lm_expert
        cfg = policy.config
        if self.vwe.num_expert_layers != self.vwe.num_vlm_layers:
            raise EEBenchError(
                f"SmolVLA with {self.vwe.num_expert_layers} expert layers for {self.vwe.num_vlm_layers} VLM layers is "
                "not supported: eebench needs the expert as deep as the backbone (the paper's setting)"
            )
        if not cfg.use_cache:
            raise EEBenchError("SmolVLA with use_cache=False is not supported: budgets need the prefix K/V cache")
        self.head_dim = self.vwe.vlm.config.text_config.head_dim

    # --- geometry ---
    @property
    def backbone_depth(self) -> int:
        return len(self.text.layers)

    @property
    def expert_depth(self) -> int:
        return len(self.expert.layers)

    @property
    def default_steps(self) -> int:
        return self.policy.config.num_steps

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

    def vlm_exit_forward(self, block, p_v, position_ids, pad_masks):
        """ET_V over the prefix with bidirectional attention among valid tokens."""
        mask = pad_masks[:, None, :].expand(-1, pad_masks.shape[1], -1)
        return self.run_block(block, 0, p_v, position_ids, mask)

    def expert_exit_forward(self, block, s_a):
        """ET_A over the H action tokens with causal attention (RoPE is relative: positions 0..H-1)."""
        b, h = s_a.shape[:2]
        positions = torch.arange(h, device=s_a.device)[None].expand(b, h)
        causal = torch.ones(h, h, dtype=torch.bool, device=s_a.device).tril()[None].expand(b, h, h)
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

    # --- running a budget ---
    @contextlib.contextmanager
    def limit_depth(self, depth: int):
        """Run only the first ``depth`` layers of both streams (lerobot loops over num_vlm_layers)."""
        saved = (self.vwe.num_vlm_layers, self.vwe.num_expert_layers)
        self.vwe.num_vlm_layers = self.vwe.num_expert_layers = depth
        try:
            yield
        finally:
            self.vwe.num_vlm_layers, self.vwe.num_expert_layers = saved

    def prefix_pass(self, budget, exits, options: RunOptions, embs, pad_masks, att_2d, position_ids, capture=None):
        """Prefix to depth V, then the VLM exit and the K/V of layers V < i <= A. Returns the cache."""
        v, a = budget.V, budget.A
        with self.limit_depth(v), capture_input(self.text.norm) as p_v, phase("backbone"):
            _, cache = self.vwe.forward(
                attention_mask=att_2d, position_ids=position_ids, past_key_values=None,
                inputs_embeds=[embs, None], use_cache=True,
            )
        if capture is not None:
            capture["p_v"] = p_v.value
        if v < a:
            if options.truncate:
                p = p_v.value
            else:
                with phase("vlm_exit"):
                    p = self.vlm_exit_forward(exits.vlm_exit(v), p_v.value, position_ids, pad_masks)
            if capture is not None:
                capture["p_exit"] = p
            if options.kv_synthesis:
                with phase("kv_synthesis"):
                    for index in range(v, a):
                        keys, values = self.synthesise_kv(index + 1, p, position_ids)
                        cache.update(keys.transpose(1, 2), values.transpose(1, 2), index)
            else:
                with phase("backbone"):
                    for index in range(v, a):
                        p = self.run_block(self.text.layers[index], 0, p, position_ids, att_2d, cache=cache, layer_idx=index)
        return cache

    @contextlib.contextmanager
    def expert_to_depth(self, a: int, exits, options: RunOptions):
        """Denoising with the expert limited to A layers, its output routed through ET_A."""
        with contextlib.ExitStack() as stack:
            stack.enter_context(self.limit_depth(a))
            if a < self.expert_depth and not options.truncate:
                block = exits.expert_exit(a)
                def route(_module, args):
                    with phase("expert_exit"):
                        return (self.expert_exit_forward(block, args[0]),)

                handle = self.expert.norm.register_forward_pre_hook(route)
                stack.callback(handle.remove)
            yield

    def budget_sampler(self, budget, exits, options: RunOptions):
        model, cfg = self.model, self.policy.config

        def sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise=None, **kwargs):
            if noise is None:
                noise = model.sample_noise((state.shape[0], cfg.chunk_size, cfg.max_action_dim), state.device)
            with phase("prefix"):
                embs, pad_masks, att_masks = model.embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
                att_2d = make_att_2d_masks(pad_masks, att_masks)
                position_ids = torch.cumsum(pad_masks, dim=1) - 1
                cache = self.prefix_pass(budget, exits, options, embs, pad_masks, att_2d, position_ids)

            def step(x_t, t):
                with phase("expert"):
                    return model.denoise_step(x_t=x_t, prefix_pad_masks=pad_masks, past_key_values=cache, timestep=t)

            with self.expert_to_depth(budget.A, exits, options), phase("denoising"):
                return euler_integrate(
                    step,
                    noise,
                    budget.D,
                    rtc_processor=model.rtc_processor,
                    rtc_enabled=model._rtc_enabled(),
                    inference_delay=kwargs.get("inference_delay"),
                    prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
                    execution_horizon=kwargs.get("execution_horizon"),
                )

        return sample_actions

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

    def install_sampler(self, sampler):
        return shadow_attribute(self.model, "sample_actions", sampler)

    # --- inputs ---
    def sample_batch(self, batch_size: int = 1, lang_tokens: int | None = None, seed: int = 0) -> dict:
        cfg = self.policy.config
        gen = torch.Generator().manual_seed(seed)
        device = next(self.policy.parameters()).device
        batch = {}
        for key, feature in cfg.image_features.items():
            batch[key] = torch.rand(batch_size, *feature.shape, generator=gen)
        batch[OBS_STATE] = torch.randn(batch_size, cfg.robot_state_feature.shape[0], generator=gen)
        n = lang_tokens or cfg.tokenizer_max_length
        vocab = self.text.get_input_embeddings().num_embeddings
        batch[OBS_LANGUAGE_TOKENS] = torch.randint(64, max(65, vocab), (batch_size, n), generator=gen)
        batch[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones(batch_size, n, dtype=torch.bool)
        return {k: v.to(device) for k, v in batch.items()}

    def noise_shape(self, batch_size: int) -> tuple[int, ...]:
        cfg = self.policy.config
        return (batch_size, cfg.chunk_size, cfg.max_action_dim)

    def prefix_inputs(self, batch: dict):
        """(embeddings, pad masks, 2-D attention mask, position ids) of the prefix, as lerobot builds them."""
        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        embs, pad_masks, att_masks = self.model.embed_prefix(
            images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state=state
        )
        return embs, pad_masks, make_att_2d_masks(pad_masks, att_masks), torch.cumsum(pad_masks, dim=1) - 1

    def prefix_states(self, batch: dict):
        embs, pad_masks, _, position_ids = self.prefix_inputs(batch)
        return embs, position_ids

    # --- distillation ---
    def distil_forward(self, batch, exits, noise, time, actions, truncate: bool = False) -> DistilOutputs:
        """Teacher and every exit at one (x_t, tau), the way inference runs (prefix cache, one step).

        The teacher pass records P_V at every VLM exit depth (pre-hooks on each layer's input norm)
        and S_A at every expert exit depth; students start from those detached states, so each
        exit's loss reaches only that exit's parameters. ``truncate=True``: layer truncation, the
        exits are skipped (K/V synthesised from P_V; final norm and head on S_A).
        """
        from transformers import DynamicCache  # noqa: F401  (the cache type lerobot fills)

        model, n = self.model, self.backbone_depth
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
        u = noise - actions
        embs, pad_masks, att_2d, position_ids = self.prefix_inputs(batch)

        vlm_depths, expert_depths = exits.vlm_depths, exits.expert_depths
        with torch.no_grad():
            with capture_layer_inputs(self.text.layers, vlm_depths) as p_states, capture_input(self.text.norm) as p_last:
                _, cache = self.vwe.forward(
                    attention_mask=att_2d, position_ids=position_ids, past_key_values=None,
                    inputs_embeds=[embs, None], use_cache=True,
                )
            with capture_layer_inputs(self.expert.layers, expert_depths) as s_states:
                v_teacher = model.denoise_step(x_t=x_t, prefix_pad_masks=pad_masks, past_key_values=cache, timestep=time)

        v_vlm, p_vlm = {}, {}
        for v in vlm_depths:
            p = p_states[v] if truncate else self.vlm_exit_forward(exits.vlm_exit(v), p_states[v], position_ids, pad_masks)
            student = truncated_cache(cache, v)
            for index in range(v, n):
                keys, values = self.synthesise_kv(index + 1, p, position_ids)
                student.update(keys.transpose(1, 2), values.transpose(1, 2), index)
            v_vlm[v] = model.denoise_step(x_t=x_t, prefix_pad_masks=pad_masks, past_key_values=student, timestep=time)
            p_vlm[v] = p

        v_expert = {}
        for a in expert_depths:
            s = s_states[a] if truncate else self.expert_exit_forward(exits.expert_exit(a), s_states[a])
            out = self.expert.norm(s)[:, -self.policy.config.chunk_size :].to(torch.float32)
            v_expert[a] = model.action_out_proj(out)

        return DistilOutputs(
            v_teacher=v_teacher, u_target=u, v_vlm=v_vlm, p_vlm=p_vlm, p_last=p_last.value,
            prefix_mask=pad_masks, v_expert=v_expert,
        )


def _trainable(module: nn.Module) -> nn.Module:
    for p in module.parameters():
        p.requires_grad_(True)
    return module
