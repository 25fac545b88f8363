"""Serving a budgeted policy to other people's clients: one module per protocol.

* ``vla-eval`` (:mod:`eebench.serve.vlaeval`): a model server for allenai's vla-evaluation-harness
  (WebSocket + msgpack), on its ``PredictModelServer``; every episode the harness runs is stored.
* ``lerobot`` (:mod:`eebench.serve.lerobot_grpc`): lerobot's async-inference ``PolicyServer``
  (gRPC, pickled payloads) answering a robot client's observations with action chunks.

What both answer with (the exit-enabled policy at a budget, a budget map or a controller, each
episode's noise, per-request latency and GFLOPs) is :mod:`eebench.serve.policy`; where served
episodes and sessions go in the results store is :mod:`eebench.serve.record`.

    >>> from eebench.serve import PROTOCOLS, protocol_module
    >>> sorted(PROTOCOLS)
    ['lerobot', 'vla-eval']
    >>> protocol_module("vla-evl")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: unknown protocol 'vla-evl' (did you mean 'vla-eval'?); choose from: lerobot, vla-eval

Nothing here imports torch, vla-eval or grpc at import time.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

from eebench.errors import EEBenchError, unknown

# protocol name -> module that serves it (each has ``serve(request, host, port, ...)``)
PROTOCOLS = {"vla-eval": "eebench.serve.vlaeval", "lerobot": "eebench.serve.lerobot_grpc"}
LOOPBACK = "127.0.0.1"

log = logging.getLogger(__name__)


class InternalError(Exception):
    """What a client is told when the server itself failed (the details are in the server's log)."""


@contextmanager
def internal_errors(doing: str) -> Iterator[None]:
    """Let a client's own error (EEBenchError) through; anything else is logged with its traceback
    and answered as a generic :class:`InternalError`, so no server internals reach a client.

    >>> with internal_errors("answering an observation"):
    ...     1 / 0
    Traceback (most recent call last):
    ...
    eebench.serve.InternalError: internal error while answering an observation (the server's log has the details)
    """
    try:
        yield
    except EEBenchError:
        raise
    except Exception:
        log.exception("internal error while %s", doing)
        raise InternalError(f"internal error while {doing} (the server's log has the details)") from None


def protocol_module(name: str) -> ModuleType:
    """The module serving protocol ``name``; a one-line error with a suggestion otherwise."""
    if name not in PROTOCOLS:
        raise unknown("protocol", name, PROTOCOLS)
    return importlib.import_module(PROTOCOLS[name])


def check_bindable(host: str, port: int) -> None:
    """A one-line error now, before a model is loaded, when ``host:port`` cannot be listened on.

    >>> import socket
    >>> taken = socket.socket(); taken.bind(("127.0.0.1", 0)); taken.listen()
    >>> check_bindable("127.0.0.1", taken.getsockname()[1])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: cannot listen on 127.0.0.1:... (Address already in use): choose another ...
    >>> taken.close()
    """
    import socket

    from eebench.errors import EEBenchError

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        raise EEBenchError(
            f"--host {host} is not an address of this machine (use {LOOPBACK}, or one of its addresses)"
        ) from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as err:
            raise EEBenchError(
                f"cannot listen on {host}:{port} ({err.strerror}): choose another --port or --host"
            ) from None
