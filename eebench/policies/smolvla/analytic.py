"""Analytic FLOPs of a SmolVLA budget from its geometry (torchtitan style: 2 x multiply-adds).

Counts what the complete count counts (matrix multiplies, the patch convolution, attention
score and value products over every query-key pair) and no element-wise arithmetic, so it
should agree with ``FlopCounterMode`` to well under 1%: a check on the measured numbers.

Per camera, P = (image/patch)^2 patches, T = P / scale^2 image tokens; the prefix is
M = cameras * T + language + 1 (state); the suffix is H = chunk_size action tokens.

    vision layer    2P(4d^2 + 2 d ff) + 4 P^2 d          (SigLIP, width d)
    backbone layer  2M(h q + 2 h kv + q h + 3 h I) + 4 M^2 q   (q = heads*hd, kv = kv_heads*hd)
    KV synthesis    2M(2 h kv) per synthesised layer
    expert self     2H(e q + 2 e kv + q e + 3 e I_e) + 4 H (M + H) q
    expert cross    2H(e q + q e + 3 e I_e) + 2M(2 kv kv) + 4 H M q
"""

from __future__ import annotations


def smolvla_geometry(policy, lang_tokens: int) -> dict:
    """The numbers the formula needs, read from the lerobot policy's configs (not from its layers)."""
    cfg = policy.config
    vwe = policy.model.vlm_with_expert
    text = vwe.config.text_config
    vision = vwe.config.vision_config
    expert = vwe.lm_expert.config
    scale = vwe.config.scale_factor
    patches = (cfg.resize_imgs_with_padding[0] // vision.patch_size) * (
        cfg.resize_imgs_with_padding[1] // vision.patch_size
    )
    cameras = len(cfg.image_features) + cfg.empty_cameras
    tokens_per_image = patches // scale**2
    return {
        "cameras": cameras,
        "patches": patches,
        "patch": vision.patch_size,
        "tokens_per_image": tokens_per_image,
        "vision_width": vision.hidden_size,
        "vision_layers": vision.num_hidden_layers,
        "vision_ff": vision.intermediate_size,
        "scale": scale,
        "hidden": text.hidden_size,
        "heads": text.num_attention_heads,
        "kv_heads": text.num_key_value_heads,
        "head_dim": text.head_dim,
        "intermediate": text.intermediate_size,
        "expert_hidden": expert.hidden_size,
        "expert_intermediate": expert.intermediate_size,
        "expert_heads": expert.num_attention_heads,
        "expert_kv_heads": expert.num_key_value_heads,
        "prefix": cameras * tokens_per_image + lang_tokens + 1,
        "chunk": cfg.chunk_size,
        "max_action_dim": cfg.max_action_dim,
        "max_state_dim": cfg.max_state_dim,
        "self_attn_every_n_layers": vwe.self_attn_every_n_layers,
        "cross": "cross" in vwe.attention_mode,
    }


def smolvla_flops(g: dict, V: int, A: int, D: int, backbone_depth: int, kv_synthesis: bool = True) -> dict:
    """FLOPs per phase (integers) of budget (V, A, D)."""
    P, d, ff = g["patches"], g["vision_width"], g["vision_ff"]
    vision_one = 2 * P * 3 * g["patch"] ** 2 * d + g["vision_layers"] * (
        2 * P * (4 * d * d + 2 * d * ff) + 4 * P * P * d
    )
    vision_one += 2 * g["tokens_per_image"] * d * g["scale"] ** 2 * g["hidden"]  # connector
    M, h, I = g["prefix"], g["hidden"], g["intermediate"]
    q, kv = g["heads"] * g["head_dim"], g["kv_heads"] * g["head_dim"]
    layer = 2 * M * (h * q + 2 * h * kv + q * h + 3 * h * I) + 4 * M * M * q
    H, e, Ie = g["chunk"], g["expert_hidden"], g["expert_intermediate"]
    qe, kve = g["expert_heads"] * g["head_dim"], g["expert_kv_heads"] * g["head_dim"]
    dense_e = 2 * H * (e * qe + qe * e + 3 * e * Ie)
    self_layer = dense_e + 2 * H * 2 * e * kve + 4 * H * (M + H) * qe
    cross_layer = dense_e + 2 * M * 2 * kv * kve + 4 * H * M * qe
    n = g["self_attn_every_n_layers"]

    def is_cross(i):
        return g["cross"] and not (n > 0 and i % n == 0)

    expert_step = sum(cross_layer if is_cross(i) else self_layer for i in range(A))
    io_step = 2 * H * (g["max_action_dim"] * e + 2 * e * e + e * e + e * g["max_action_dim"])
    exit_step = (dense_e + 2 * H * 2 * e * kve + 4 * H * H * qe) if A < backbone_depth else 0
    synth_layers = max(0, A - V)
    out = {
        "vision": g["cameras"] * vision_one,
        "backbone_layers": (V if kv_synthesis else max(V, A)) * layer,
        "vlm_exit": layer if V < A else 0,
        "kv_synthesis": synth_layers * 2 * M * 2 * h * kv if kv_synthesis else 0,
        "expert_layers": D * expert_step,
        "expert_exit": D * exit_step,
        "action_io": D * io_step,
        "other": 2 * g["max_state_dim"] * h,
    }
    out["total"] = sum(out.values())
    return out
