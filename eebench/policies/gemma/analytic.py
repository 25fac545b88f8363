"""Analytic FLOPs of a PaliGemma + Gemma-expert budget (pi0, pi0.5), 2 x multiply-adds.

Counts what the complete count counts (matrix multiplies, the patch convolution, attention score
and value products over every query-key pair) and no element-wise arithmetic. Per camera (empty
slots included: lerobot runs them through SigLIP), P = (image/patch)^2 image tokens; the prefix is
M = cameras * P + tokenizer_max_length (the prompt is padded); the suffix is S = H action tokens
(+1 state token for pi0).

    vision layer    2P(4d^2 + 2 d ff) + 4 P^2 d, patch conv 2P(3 p^2)d, projector 2P d w
    backbone layer  2M(w q + 2 w kv + q w + 3 w I) + 4 M^2 q       (q = heads*hd, kv = kv_heads*hd)
    KV synthesis    2M(2 w kv) per synthesised layer
    expert layer    2S(e qe + 2 e kve + qe e + 3 e Ie) + 4 S (M + S) qe  (+ 2 adaRMS denses 2 e 3e, pi0.5)
    action io       pi0.5: time MLP 2(2 e^2), in/out 2H(2 a e), final adaRMS 2 e 3e;
                    pi0: state_proj 2 s e, in/out 2H(2 a e), action_time_mlp 2H(2e e + e e)
"""

from __future__ import annotations


def gemma_geometry(policy, suffix: dict) -> dict:
    """The numbers the formula needs, read from the lerobot policy's HF configs (not its layers)."""
    cfg = policy.config
    pwe = policy.model.paligemma_with_expert
    text = pwe.paligemma.config.text_config
    vision = pwe.paligemma.config.vision_config
    expert = pwe.gemma_expert.config
    patches = (cfg.image_resolution[0] // vision.patch_size) ** 2
    cameras = len(cfg.image_features)  # lerobot adds the empty slots to image_features
    return {
        "cameras": cameras, "patches": patches, "patch": vision.patch_size, "vision_width": vision.hidden_size,
        "vision_layers": vision.num_hidden_layers, "vision_ff": vision.intermediate_size,
        "hidden": text.hidden_size, "heads": text.num_attention_heads, "kv_heads": text.num_key_value_heads,
        "head_dim": text.head_dim, "intermediate": text.intermediate_size,
        "expert_hidden": expert.hidden_size, "expert_heads": expert.num_attention_heads,
        "expert_kv_heads": expert.num_key_value_heads, "expert_head_dim": expert.head_dim,
        "expert_intermediate": expert.intermediate_size,
        "prefix": cameras * patches + cfg.tokenizer_max_length, "chunk": cfg.chunk_size,
        "max_action_dim": cfg.max_action_dim, "max_state_dim": cfg.max_state_dim, **suffix,
    }


def gemma_flops(g: dict, V: int, A: int, D: int, backbone_depth: int, kv_synthesis: bool = True) -> dict:
    """FLOPs per phase (integers) of budget (V, A, D)."""
    P, d, ff = g["patches"], g["vision_width"], g["vision_ff"]
    w, I, M = g["hidden"], g["intermediate"], g["prefix"]
    vision_one = 2 * P * 3 * g["patch"] ** 2 * d + g["vision_layers"] * (
        2 * P * (4 * d * d + 2 * d * ff) + 4 * P * P * d
    )
    vision_one += 2 * P * d * w  # multi-modal projector
    q, kv = g["heads"] * g["head_dim"], g["kv_heads"] * g["head_dim"]
    layer = 2 * M * (w * q + 2 * w * kv + q * w + 3 * w * I) + 4 * M * M * q
    H, e, Ie = g["chunk"], g["expert_hidden"], g["expert_intermediate"]
    S = H + g["state_tokens"]
    qe, kve = g["expert_heads"] * g["expert_head_dim"], g["expert_kv_heads"] * g["expert_head_dim"]
    adarms = 2 * e * 3 * e if g["adarms"] else 0  # one norm's dense on the time embedding (one row per sample)
    dense_e = 2 * S * (e * qe + 2 * e * kve + qe * e + 3 * e * Ie) + 2 * adarms
    expert_layer = dense_e + 4 * S * (M + S) * qe
    exit_layer = dense_e + 4 * S * S * qe
    a = g["max_action_dim"]
    if g["adarms"]:
        io_step = 2 * 2 * e * e + 2 * H * 2 * a * e + adarms
    else:
        io_step = 2 * g["max_state_dim"] * e + 2 * H * 2 * a * e + 2 * H * (2 * e * e + e * e)
    out = {
        "vision": g["cameras"] * vision_one,
        "backbone_layers": (V if kv_synthesis else max(V, A)) * layer,
        "vlm_exit": layer if V < A else 0,
        "kv_synthesis": max(0, A - V) * 2 * M * 2 * w * kv if kv_synthesis else 0,
        "expert_layers": D * A * expert_layer,
        "expert_exit": D * exit_layer if A < backbone_depth else 0,
        "action_io": D * io_step,
        "other": 0,
    }
    out["total"] = sum(out.values())
    return out
