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
