"""The run mode: how a budget's shallower layers stand in for the deeper ones.

* ``exits`` (default, the paper's method): Exit Transformers at V and A, K/V of backbone layers
  V < i <= A synthesised from the VLM exit's output.
* ``truncate`` (the paper's layer-truncation baseline, RQ3): no Exit Transformers; the state at
  depth V (and A) is used as it is, K/V of layers V < i <= A projected from it. It adds no
  parameters and no exit FLOPs.
* ``no-kv-synthesis`` (the KV-cache synthesis ablation): exits as in ``exits``, but the backbone
  layers V < i <= A run on the VLM exit's output instead of having their K/V synthesised.

The mode changes an episode's outcome and a profile's cost, so it is part of both stored keys.

    >>> from eebench import mode
    >>> mode.MODES, mode.DEFAULT_MODE
    (('exits', 'truncate', 'no-kv-synthesis'), 'exits')
    >>> [(m, mode.kv_synthesis(m), mode.truncate(m)) for m in mode.MODES]
    [('exits', True, False), ('truncate', True, True), ('no-kv-synthesis', False, False)]
    >>> mode.check("truncation")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: unknown --mode 'truncation' (did you mean 'truncate'?); choose from: exits, ...
"""

from __future__ import annotations

from typing import Literal, get_args

from eebench.errors import unknown

Mode = Literal["exits", "truncate", "no-kv-synthesis"]
MODES: tuple[str, ...] = get_args(Mode)
DEFAULT_MODE: Mode = "exits"


def check(m: str) -> Mode:
    """``m`` as a :data:`Mode`; anything else is a one-line error with a suggestion."""
    if m not in MODES:
        raise unknown("--mode", str(m), MODES)
    return m  # type: ignore[return-value]


def kv_synthesis(m: str) -> bool:
    """``kv_synthesis=`` for ``ExitedPolicy.use_budget``: off only in ``no-kv-synthesis``."""
    return check(m) != "no-kv-synthesis"


def truncate(m: str) -> bool:
    """``truncate=`` for ``ExitedPolicy.use_budget``: on only in ``truncate``."""
    return check(m) == "truncate"
