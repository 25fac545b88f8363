"""Phase marks: adapters say which part of a budgeted call is running; profilers listen.

An adapter wraps the parts of one action-generation call in ``with phase(name):`` (and reports
parts that lerobot runs itself, e.g. the vision tower, with module hooks calling ``push``/``pop``).
Nobody listens by default and a mark then costs one integer test, so the marks stay in the
production path. Profilers enable tracking with ``tracking(listener)``: the FLOP counters read
``current()`` (the innermost phase) for each operator, the latency timer gets ``enter``/``exit``.

The phase vocabulary (what ``eebench.profiling`` attributes; see ``LEAF_BUCKETS`` there):

* ``prefix``: everything before the first denoising step (embeddings, masks) not marked below
* ``vision``: the vision encoder and connector (nested in ``prefix``)
* ``backbone``: backbone layers that run (1..V, or 1..A without KV synthesis)
* ``backbone_norm``: the backbone's final norm (counted as "other", so layers stay per-layer)
* ``vlm_exit``: the VLM Exit Transformer; ``kv_synthesis``: synthesised K/V of layers V < i <= A
* ``denoising``: the Euler loop (its own arithmetic is the integration update)
* ``expert``: one denoising step's expert layers (nested in ``denoising``)
* ``expert_exit``: the expert Exit Transformer (nested in ``expert``)
* ``action_io``: time embedding, action in/out projections (nested in ``expert``)

    >>> from eebench import phases
    >>> with phases.tracking():
    ...     with phases.phase("prefix"):
    ...         with phases.phase("vision"):
    ...             phases.current(), phases.stack()
    ('vision', ('prefix', 'vision'))
    >>> phases.current() is None
    True
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Protocol


class Listener(Protocol):
    def enter(self, name: str) -> None: ...

    def exit(self, name: str) -> None: ...


_active = 0
_stack: list[str] = []
_listeners: list[Listener] = []


def push(name: str) -> None:
    """Enter phase ``name`` (for module pre-hooks; prefer ``phase``)."""
    if not _active:
        return
    _stack.append(name)
    for listener in _listeners:
        listener.enter(name)


def pop(name: str) -> None:
    """Leave phase ``name`` (for module forward hooks)."""
    if not _active or not _stack or _stack[-1] != name:
        return
    for listener in reversed(_listeners):
        listener.exit(name)
    _stack.pop()


@contextlib.contextmanager
def phase(name: str) -> Iterator[None]:
    if not _active:
        yield
        return
    push(name)
    try:
        yield
    finally:
        pop(name)


def current() -> str | None:
    """The innermost phase running now, or None outside every phase (or when not tracking)."""
    return _stack[-1] if _stack else None


def stack() -> tuple[str, ...]:
    return tuple(_stack)


@contextlib.contextmanager
def tracking(listener: Listener | None = None) -> Iterator[None]:
    """Record phases (and tell ``listener``) within the block."""
    global _active
    _active += 1
    if listener is not None:
        _listeners.append(listener)
    try:
        yield
    finally:
        if listener is not None:
            _listeners.remove(listener)
        _active -= 1
        if not _active:
            _stack.clear()
