"""Profiling (V, A, D) budgets: FLOPs (two conventions, per phase), latency, memory, parameters.

    >>> from eebench.profiling import profile_budgets
    >>> records = profile_budgets("smolvla-tiny", ["4,6,3"], device="meta")  # doctest: +SKIP

(Not run here: :mod:`eebench.profiling.record`'s example makes the same call and checks it.)

Modules: ``flops`` (counting, meta device, breakdown), ``latency`` (timing), ``analytic``
(geometry formula), ``peak`` (GPU peak TFLOP/s), ``record`` (``BudgetProfile``, one budget's measurement, and the
runner; the stored row is
:class:`eebench.store.ProfileRecord`).
"""

from __future__ import annotations

__all__ = ["profile_budgets", "BudgetProfile"]


def __getattr__(name):
    if name in __all__:
        from eebench.profiling import record

        return getattr(record, name)
    raise AttributeError(name)
