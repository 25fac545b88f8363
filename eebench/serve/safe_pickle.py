"""Reading lerobot's async-inference payloads without running what a client planted in them.

lerobot's protocol is pickle: a ``RemotePolicyConfig`` and ``TimedObservation`` objects (their
observation dicts hold numbers, strings, numpy arrays and sometimes torch tensors). A pickle names
the callables that rebuild it, so unpickling a hostile one runs anything (``os.system``,
``builtins.exec``). :func:`loads` unpickles with :class:`ProtocolUnpickler`, whose ``find_class``
admits only what that protocol carries and refuses every other global before anything is built;
a torch tensor's storage (which torch pickles as a nested ``torch.save`` blob, loaded with the
unrestricted ``torch.load``) is read by ``torch.load(..., weights_only=True)`` instead.

    >>> import pickle, numpy as np
    >>> loads(pickle.dumps({"joint0.pos": 0.5, "image": np.zeros((2, 2, 3), np.uint8)}))["image"].shape
    (2, 2, 3)
    >>> import os
    >>> class Payload:
    ...     def __reduce__(self):
    ...         return (os.system, ("echo ran",))
    >>> loads(pickle.dumps(Payload()))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    eebench.serve.safe_pickle.RefusedPickle: the payload names posix.system, which lerobot's async-inference ...
"""

from __future__ import annotations

import io
import pickle  # nosec B403: only through ProtocolUnpickler's allowlist
from typing import Any

HELPERS = "lerobot.async_inference.helpers"

# (module, name) -> what may be rebuilt: lerobot's protocol objects, numpy arrays, dtypes and
# scalars (numpy 1 pickles name ``numpy.core``, numpy 2 ``numpy._core``), torch tensors' rebuild
# helper and the OrderedDict it takes for backward hooks.
ALLOWED = {
    (HELPERS, "TimedObservation"),
    (HELPERS, "TimedAction"),
    (HELPERS, "RemotePolicyConfig"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("collections", "OrderedDict"),
}
STORAGE = ("torch.storage", "_load_from_bytes")  # torch's nested unrestricted torch.load: replaced
ADMITS = (
    "lerobot's TimedObservation, TimedAction and RemotePolicyConfig, numpy arrays, torch tensors and plain containers"
)


class RefusedPickle(pickle.UnpicklingError):
    """A payload that names a global the protocol does not carry (nothing of it was built)."""


def _storage_from_bytes(blob: Any):
    """A torch storage from its ``torch.save`` bytes, read with torch's restricted loader."""
    import torch

    if not isinstance(blob, (bytes, bytearray)):
        raise RefusedPickle(f"a tensor storage must be bytes, not {type(blob).__name__}")
    return torch.load(io.BytesIO(bytes(blob)), weights_only=True)


class ProtocolUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only the globals in :data:`ALLOWED`."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == STORAGE:
            return _storage_from_bytes
        if (module, name) not in ALLOWED:
            raise RefusedPickle(
                f"the payload names {module}.{name}, which lerobot's async-inference protocol does not carry "
                f"(it admits {ADMITS})"
            )
        if module == "numpy.core.multiarray":  # numpy 1's name; numpy 2 warns on importing numpy.core
            module = "numpy._core.multiarray"
        return super().find_class(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise RefusedPickle("the payload holds a persistent id, which lerobot's protocol never sends")


def loads(data: bytes) -> Any:
    """Unpickle ``data`` admitting only what lerobot's protocol carries (:class:`RefusedPickle` else)."""
    return ProtocolUnpickler(io.BytesIO(data)).load()
