"""Distillation losses of the Exit Transformers (paper, Method, "Training", Eqs. loss_vlm and loss_ae).

Small pure functions on tensors; no policy, no state.

    >>> import torch
    >>> v = torch.zeros(2, 3, 8); pad = torch.tensor([[False, False, True]] * 2)
    >>> float(masked_mse(v + 1, v, action_dim=4, action_is_pad=pad))
    1.0
    >>> p = torch.ones(1, 2, 4); m = torch.tensor([[True, False]])
    >>> float(cosine_distance(p, p, m))
    0.0

Weights (the paper's grid search): lambda_a = 1, lambda_d = 0.2 for a VLM exit (Eq. loss_vlm);
lambda_f = 1, lambda_a = 0.5 for an expert exit (Eq. loss_ae).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch import Tensor

VLM_LAMBDA_A = 1.0
VLM_LAMBDA_D = 0.2
EXPERT_LAMBDA_F = 1.0
EXPERT_LAMBDA_A = 0.5


def masked_mse(pred: Tensor, target: Tensor, action_dim: int, action_is_pad: Tensor | None = None) -> Tensor:
    """MSE over the real action dims (``[..., :action_dim]``) of the in-episode chunk steps.

    The MSE of Eqs. (fm), (loss_vlm), (loss_ae). Like lerobot's SmolVLA loss it drops the padded
    action dims (``max_action_dim`` > the policy's action dim) and the chunk steps past the episode
    end (``action_is_pad``, (B, H)); unlike lerobot's, it averages over the valid entries only
    (lerobot zeroes padded steps and divides by all entries).
    """
    err = (pred[..., :action_dim].float() - target[..., :action_dim].float()).square()
    if action_is_pad is None:
        return err.mean()
    valid = (~action_is_pad.bool())[..., None].expand_as(err).to(err.dtype)
    return (err * valid).sum() / valid.sum().clamp_min(1.0)


def cosine_distance(p_exit: Tensor, p_last: Tensor, mask: Tensor) -> Tensor:
    """d(P~_V, P_N) of Eq. (loss_vlm): 1 - cos per prefix token, averaged over valid tokens.

    ``p_exit``, ``p_last``: (B, M, d); ``mask``: (B, M) bool, True for real (non-padded) prefix tokens.
    """
    import torch.nn.functional as F

    dist = 1.0 - F.cosine_similarity(p_exit.float(), p_last.float(), dim=-1, eps=1e-8)
    m = mask.to(dist.dtype)
    return (dist * m).sum() / m.sum().clamp_min(1.0)


def vlm_exit_loss(v_exit: Tensor, v_teacher: Tensor, p_exit: Tensor, p_last: Tensor, prefix_mask: Tensor,
                  action_dim: int, action_is_pad: Tensor | None = None,
                  lambda_a: float = VLM_LAMBDA_A, lambda_d: float = VLM_LAMBDA_D) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. (loss_vlm): L_V = lambda_a MSE(v^(V), v) + lambda_d d(P~_V, P_N).

    Returns (L_V, {"velocity": MSE term, "feature": cosine term}) (unweighted terms, for logging).
    """
    velocity = masked_mse(v_exit, v_teacher, action_dim, action_is_pad)
    feature = cosine_distance(p_exit, p_last, prefix_mask)
    return lambda_a * velocity + lambda_d * feature, {"velocity": velocity, "feature": feature}


def expert_exit_loss(
    v_exit: Tensor,
    u_target: Tensor,
    v_teacher: Tensor,
    action_dim: int,
    action_is_pad: Tensor | None = None,
    lambda_f: float = EXPERT_LAMBDA_F,
    lambda_a: float = EXPERT_LAMBDA_A,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. (loss_ae): L_A = lambda_f MSE(v^(A), u) + lambda_a MSE(v^(A), v), u = eps - A_t (Eq. fm).

    Returns (L_A, {"flow": MSE to u, "velocity": MSE to the teacher}) (unweighted terms).
    """
    flow = masked_mse(v_exit, u_target, action_dim, action_is_pad)
    velocity = masked_mse(v_exit, v_teacher, action_dim, action_is_pad)
    return lambda_f * flow + lambda_a * velocity, {"flow": flow, "velocity": velocity}


def axis_mean(losses: list[Tensor]) -> Tensor | float:
    """Exits of one axis train jointly on the mean of their losses (paper: "averaging their losses").

    Each exit's loss depends only on that exit's parameters (its input is the detached teacher
    state), so the mean gives every exit the gradient of its own term, scaled by 1/#exits.
    """
    if not losses:
        return 0.0
    return sum(losses) / len(losses)
