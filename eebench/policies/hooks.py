"""Forward hooks and cache helpers shared by the family adapters.

    >>> import torch
    >>> from torch import nn
    >>> from eebench.policies.hooks import capture_input
    >>> norm = nn.LayerNorm(4)
    >>> with capture_input(norm) as seen:
    ...     _ = norm(torch.ones(1, 4))
    >>> seen.value.shape
    torch.Size([1, 4])
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn


class Captured:
    value: torch.Tensor | None = None


@contextlib.contextmanager
def capture_input(module: nn.Module):
    """Record the first positional input of ``module``'s next call (a forward pre-hook)."""
    box = Captured()

    def hook(_module, args):
        box.value = args[0]

    handle = module.register_forward_pre_hook(hook)
    try:
        yield box
    finally:
        handle.remove()


@contextlib.contextmanager
def capture_layer_inputs(layers, depths):
    """{depth: output of 1-based layer ``depth``} = the input of layer index ``depth``'s norm.

    The depth equal to the stack's length reads the final norm's input instead (handled by the
    caller passing only depths < len(layers)).
    """
    states: dict[int, torch.Tensor] = {}
    handles = []
    for depth in depths:
        def hook(_module, args, depth=depth):
            states[depth] = args[0]

        handles.append(layers[depth].input_layernorm.register_forward_pre_hook(hook))
    try:
        yield states
    finally:
        for h in handles:
            h.remove()


@contextlib.contextmanager
def setting(obj, **values):
    """Within the block, ``obj``'s attributes have ``values`` (how layer counts are limited); restored after."""
    saved = {name: getattr(obj, name) for name in values}
    for name, value in values.items():
        setattr(obj, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(obj, name, value)


def causal_positions(tokens: torch.Tensor):
    """(positions 0..S-1, causal boolean mask (B, S, S)) for an exit over the S tokens of ``tokens`` (B, S, d).

    RoPE is relative, so positions from 0 give the same attention as the tokens' own positions.
    """
    b, s = tokens.shape[:2]
    positions = torch.arange(s, device=tokens.device)[None].expand(b, s)
    causal = torch.ones(s, s, dtype=torch.bool, device=tokens.device).tril()[None].expand(b, s, s)
    return positions, causal


def truncated_cache(cache, depth: int):
    """A new cache holding only layers 1..depth of ``cache`` (the student's real prefix K/V)."""
    from transformers import DynamicCache

    student = DynamicCache()
    for index in range(depth):
        layer = cache.layers[index]
        student.update(layer.keys, layer.values, index)
    return student


def shadow_attribute(obj, name: str, value):
    """Set an instance attribute that shadows a method; return a function restoring what was there.

    This is how a budgeted ``sample_actions`` is installed on a lerobot model, the same mechanism
    lerobot's own ``compile_model`` option uses.
    """
    previous = obj.__dict__.get(name)
    setattr(obj, name, value)

    def restore() -> None:
        if previous is None:
            delattr(obj, name)
        else:
            setattr(obj, name, previous)

    return restore


@contextlib.contextmanager
def phase_marks(modules, model, method: str = "embed_suffix", method_phase: str = "action_io"):
    """Mark ``(module, phase)`` pairs with push/pop hooks, and ``model.<method>`` calls as ``method_phase``.

    For the parts of a budgeted call that lerobot runs itself (vision tower, final norm, action
    projections), so profilers can attribute them.
    """
    from eebench.phases import phase, pop, push

    handles = []
    for module, name in modules:
        handles.append(module.register_forward_pre_hook(lambda _m, _a, name=name: push(name)))
        handles.append(module.register_forward_hook(lambda _m, _a, _o, name=name: pop(name)))
    stock = getattr(model, method)

    def marked(*args, **kwargs):
        with phase(method_phase):
            return stock(*args, **kwargs)

    restore = shadow_attribute(model, method, marked) if method not in model.__dict__ else (lambda: None)
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()
        restore()
