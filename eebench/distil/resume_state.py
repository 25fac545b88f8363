"""A distillation run's resume state without pickle: tensors in safetensors, the rest in JSON.

The state (optimizer and scheduler state dicts, RNG states, step, sampler position, the policy's
weights hash) is a tree of dicts, lists, tuples, numbers, strings, torch tensors and numpy arrays.
:func:`save_state` writes its tensors to ``training_state.safetensors`` and the tree, with each
tensor replaced by a reference, to ``training_state.json``; :func:`load_state` reads them back and
refuses, in one line, anything that is not such a pair (a torn write, a hand edit, another
program's file, an older eebench's pickled ``training_state.pt``): nothing in a run folder is ever
unpickled, so a planted file cannot run code.

    >>> import tempfile, torch, numpy as np
    >>> from pathlib import Path
    >>> d = Path(tempfile.mkdtemp())
    >>> save_state(d, {"step": 3, "betas": (0.9, 0.95), "state": {0: {"m": torch.ones(2)}},
    ...                "rng": np.arange(3, dtype=np.uint32)})
    >>> back = load_state(d)
    >>> back["step"], back["betas"], back["state"][0]["m"].tolist(), back["rng"].dtype.name
    (3, (0.9, 0.95), [1.0, 1.0], 'uint32')
    >>> _ = (d / JSON_FILE).write_text('{"format": 1}')
    >>> load_state(d)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: ... is not an eebench training state ...
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from eebench.errors import EEBenchError, load_json

FORMAT = "eebench-distil-state/1"
TENSOR_FILE = "training_state.safetensors"
JSON_FILE = "training_state.json"
OLD_PICKLE_FILE = "training_state.pt"  # what older eebench wrote: never loaded

# markers of non-JSON values in the tree (plain dicts whose keys are all strings stay dicts)
_TENSOR, _NDARRAY, _TUPLE, _ITEMS = "__tensor__", "__ndarray__", "__tuple__", "__items__"
_MARKERS = {_TENSOR, _NDARRAY, _TUPLE, _ITEMS}
_NDARRAY_DTYPES = {"uint32", "int64", "float64", "uint8"}


class _Bad(Exception):
    """The state files are not a pair this module wrote (the message says where)."""


def save_state(directory: Path, state: dict) -> None:
    """Write ``state`` as ``training_state.safetensors`` + ``training_state.json`` in ``directory``
    (each through a temporary file and a rename; the JSON, written last, names the tensors)."""
    from safetensors.torch import save_file

    tensors: dict[str, Any] = {}
    tree = _encode(state, tensors)
    directory = Path(directory)
    for name, write in (
        (TENSOR_FILE, lambda p: save_file(tensors, str(p))),
        (JSON_FILE, lambda p: p.write_text(json.dumps({"format": FORMAT, "state": tree}))),
    ):
        tmp = directory / (name + ".tmp")
        write(tmp)
        os.replace(tmp, directory / name)


def load_state(directory: Path, device: Any = "cpu") -> dict:
    """The state :func:`save_state` wrote in ``directory``; a one-line EEBenchError otherwise."""
    directory = Path(directory)
    where = directory / JSON_FILE
    if not where.is_file() or not (directory / TENSOR_FILE).is_file():
        old = directory / OLD_PICKLE_FILE
        if old.exists():
            raise EEBenchError(
                f"{old} is an older eebench's pickled training state, which eebench no longer loads (a pickle "
                f"can run code): start the run again with another --out (its exits in {directory} stay usable "
                "with --exits)"
            )
        raise EEBenchError(
            f"{directory} lacks {JSON_FILE} and {TENSOR_FILE}: it is not a checkpoint eebench distil wrote "
            "(start a new run with another --out)"
        )
    try:
        doc = load_json(where.read_text(), str(where), max_depth=32)
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or "state" not in doc:
            raise _Bad(f"its format is not {FORMAT}")
        tensors = _load_tensors(directory / TENSOR_FILE, device)
        state = _decode(doc["state"], tensors)
    except (_Bad, EEBenchError, OSError, ValueError) as err:  # ValueError: not JSON, not UTF-8
        raise EEBenchError(
            f"{where} is not an eebench training state ({_reason(err)}): start a new run with another --out"
        ) from None
    return state


def _reason(err: BaseException) -> str:
    text = str(err).removeprefix("eebench: error: ")
    return text.splitlines()[0][:200] if text else type(err).__name__


def _load_tensors(path: Path, device: Any) -> dict:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise _Bad(f"{path.name} is not a safetensors file: {err}") from None


def _encode(value: Any, tensors: dict) -> Any:
    import numpy as np
    import torch

    if isinstance(value, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = value.detach().to("cpu").contiguous().clone()
        return {_TENSOR: key}
    if isinstance(value, np.ndarray):
        if value.dtype.name not in _NDARRAY_DTYPES:
            raise TypeError(f"cannot store a numpy array of {value.dtype} in a training state")
        return {_NDARRAY: value.ravel().tolist(), "dtype": value.dtype.name, "shape": list(value.shape)}
    if isinstance(value, tuple):
        return {_TUPLE: [_encode(v, tensors) for v in value]}
    if isinstance(value, list):
        return [_encode(v, tensors) for v in value]
    if isinstance(value, dict):
        if all(isinstance(k, str) and k not in _MARKERS for k in value):
            return {k: _encode(v, tensors) for k, v in value.items()}
        return {_ITEMS: [[_encode(k, tensors), _encode(v, tensors)] for k, v in value.items()]}
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot store a {type(value).__name__} in a training state")


def _decode(value: Any, tensors: dict) -> Any:
    import numpy as np

    if isinstance(value, list):
        return [_decode(v, tensors) for v in value]
    if not isinstance(value, dict):
        if value is None or isinstance(value, (bool, int, float, str)):
            return value
        raise _Bad(f"unexpected {type(value).__name__}")
    marker = _MARKERS.intersection(value)
    if not marker:
        return {k: _decode(v, tensors) for k, v in value.items()}
    if len(marker) > 1:
        raise _Bad(f"an entry with several markers {sorted(marker)}")
    [kind] = marker
    body = value[kind]
    if kind == _TENSOR:
        if not isinstance(body, str) or body not in tensors:
            raise _Bad(f"tensor {body!r} is missing from {TENSOR_FILE}")
        return tensors[body]
    if kind == _NDARRAY:
        dtype, shape = value.get("dtype"), value.get("shape")
        if (
            dtype not in _NDARRAY_DTYPES
            or not isinstance(body, list)
            or not isinstance(shape, list)
            or not all(isinstance(n, int) and n >= 0 for n in shape)
            or int(np.prod(shape)) != len(body)
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in body)
        ):
            raise _Bad("a malformed array")
        try:
            return np.asarray(body, dtype=dtype).reshape(shape)
        except (OverflowError, ValueError) as err:
            raise _Bad(f"a malformed array ({err})") from None
    if not isinstance(body, list):
        raise _Bad(f"{kind} holds {type(body).__name__}, not a list")
    if kind == _TUPLE:
        return tuple(_decode(v, tensors) for v in body)
    if not all(isinstance(pair, list) and len(pair) == 2 for pair in body):
        raise _Bad("a malformed mapping")
    try:
        return {_hashable(_decode(k, tensors)): _decode(v, tensors) for k, v in body}
    except TypeError as err:
        raise _Bad(f"a malformed mapping ({err})") from None


def _hashable(key: Any) -> Any:
    hash(key)
    return key
