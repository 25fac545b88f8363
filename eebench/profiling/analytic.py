"""Analytic FLOPs of a budget from the policy's geometry (torchtitan style: 2 x multiply-adds).

Each family's formula lives with the family (``FamilyAdapter.analytic_flops``); it counts what
the complete count counts (matrix multiplies, the patch convolution, attention score and value
products over every query-key pair) and no element-wise arithmetic, so it should agree with
``FlopCounterMode`` to well under 1%: a check on the measured numbers.
"""

from __future__ import annotations


def analytic_flops(ep, budget, lang_tokens: int, kv_synthesis: bool = True) -> dict | None:
    """Per-phase analytic FLOPs (integers, with ``total``) of ``budget``; None for a family without a formula."""
    return ep.adapter.analytic_flops(budget, lang_tokens, kv_synthesis)


def mode_flops(ep, budget, lang_tokens: int, mode: str = "exits") -> dict | None:
    """:func:`analytic_flops` of ``budget`` run in ``mode`` (:mod:`eebench.mode`): truncation runs no exits."""
    from eebench import mode as modes

    count = analytic_flops(ep, budget, lang_tokens, modes.kv_synthesis(mode))
    if count is not None and modes.truncate(mode):  # the formula counts exits; truncation runs none
        count = {**count, "vlm_exit": 0, "expert_exit": 0}
        count["total"] = sum(v for k, v in count.items() if k != "total")
    return count
