"""An exits checkpoint's files (``exits.json`` beside ``exits.safetensors``) and the checks made on
them before any model is built; torch-free, so a cached answer (eebench.profiling.cache) needs no torch.

    >>> from eebench.policies.exits_files import read_exits_meta
    >>> read_exits_meta("/nonexistent")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: no exits checkpoint at /nonexistent (no exits.json and exits.safetensors): give ...
"""

from __future__ import annotations

import json
from pathlib import Path

from eebench.errors import EEBenchError, load_json

EXITS_WEIGHTS = "exits.safetensors"
EXITS_META = "exits.json"
EXITS_FORMAT = 1


def check_exits_base(meta: dict, family: str, structure_hash: str, directory, source: str) -> None:
    """Refuse exits (their ``exits.json`` ``meta``) made for another architecture than (family, structure)."""
    if meta.get("base_family") != family or meta.get("base_structure_hash") != structure_hash:
        raise EEBenchError(
            f"exits in {directory} were made for {meta.get('base_policy')!r} ({meta.get('base_family')}), "
            f"not for {source!r}: its architecture differs; distil exits for this policy"
        )


def exits_weight_names(directory: str | Path) -> list[str]:
    """The tensor names in an exits checkpoint's weights (read from its header: a corrupt file fails here, in one
    line)."""
    from safetensors import safe_open

    weights = Path(directory) / EXITS_WEIGHTS
    try:
        with safe_open(str(weights), framework="numpy") as f:
            return list(f.keys())
    except Exception as err:  # missing, truncated or not safetensors: the classes vary
        raise EEBenchError(f"cannot read exit weights {weights} ({type(err).__name__}); "
                           "distil the exits again or restore the checkpoint") from None


# safetensors' dtype codes as torch names them (what state_dict_hash hashes for a tensor's dtype)
_TORCH_DTYPES = {"F64": "torch.float64", "F32": "torch.float32", "F16": "torch.float16", "BF16": "torch.bfloat16",
                 "I64": "torch.int64", "I32": "torch.int32", "I16": "torch.int16", "I8": "torch.int8",
                 "U8": "torch.uint8", "BOOL": "torch.bool", "F8_E4M3": "torch.float8_e4m3fn",
                 "F8_E5M2": "torch.float8_e5m2"}
_MAX_HEADER = 100_000_000  # safetensors' own bound on the header


def exits_weights_hash(directory: str | Path) -> str:
    """The exits' identity from their weights file: the hash ``ExitSet.content_hash`` gives the same
    tensors (:func:`eebench.policies.load.state_dict_hash`: names in order, shape, torch dtype,
    bytes; 16 hex digits), read straight from ``exits.safetensors`` without torch.

    For a folder as ``distil`` wrote it this is the ``exits_hash`` its ``exits.json`` records, so
    the exits' id is unchanged; exit weights replaced beside the same ``exits.json`` get another.
    A file that is not safetensors fails in one line.
    """
    import hashlib
    import struct

    weights = Path(directory) / EXITS_WEIGHTS

    def bad(why: str) -> EEBenchError:
        return EEBenchError(f"cannot read exit weights {weights} ({why}); distil the exits again or restore the "
                            "checkpoint")

    try:
        with weights.open("rb") as f:
            size = f.seek(0, 2)
            f.seek(0)
            (length,) = struct.unpack("<Q", f.read(8).ljust(8, b"\0"))
            if not 0 < length <= min(_MAX_HEADER, size - 8):
                raise bad("not a safetensors file")
            try:
                header = json.loads(f.read(length))
            except (ValueError, UnicodeDecodeError, RecursionError):
                raise bad("its header is not JSON") from None
            if not isinstance(header, dict):
                raise bad("its header is not a table of tensors")
            header.pop("__metadata__", None)
            h = hashlib.sha256()
            for name in sorted(header):
                entry = header[name]
                try:
                    dtype, shape, (begin, end) = _TORCH_DTYPES[entry["dtype"]], entry["shape"], entry["data_offsets"]
                    if not (all(isinstance(n, int) for n in (*shape, begin, end)) and 0 <= begin <= end):
                        raise ValueError
                except (KeyError, TypeError, ValueError):
                    raise bad(f"tensor {name!r} is not described as safetensors describes one") from None
                h.update(name.encode())
                h.update(str(tuple(shape)).encode())
                h.update(dtype.encode())
                f.seek(8 + length + begin)
                left = end - begin
                while left:
                    block = f.read(min(left, 1 << 20))
                    if not block:
                        raise bad(f"it ends inside tensor {name!r}")
                    h.update(block)
                    left -= len(block)
    except OSError as err:
        raise bad(err.strerror or type(err).__name__) from None
    return h.hexdigest()[:16]


def exits_id(directory: str | Path | None) -> str:
    """The id of the exits in ``directory`` (``exits:`` and their weights' hash), ``untrained`` for none."""
    return "untrained" if directory is None else "exits:" + exits_weights_hash(directory)


def read_exits_meta(directory: str | Path) -> dict:
    path = Path(directory) / EXITS_META
    if not path.exists():
        raise EEBenchError(
            f"no exits checkpoint at {directory} (no {EXITS_META} and {EXITS_WEIGHTS}): give a folder "
            "`eebench distil --out` wrote, or distil one"
        )
    try:
        meta = load_json(path.read_text(), str(path))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise EEBenchError(
            f"{path} is not valid JSON ({err}); distil the exits again or restore the checkpoint"
        ) from None
    if not isinstance(meta, dict) or not {"vlm_exits", "expert_exits"} <= meta.keys():
        raise EEBenchError(f"{path} is not an exits description (no vlm_exits / expert_exits); distil the exits again")
    if meta.get("format") != EXITS_FORMAT:
        raise EEBenchError(
            f"exits checkpoint {directory} has format {meta.get('format')}, this eebench reads {EXITS_FORMAT}: "
            "distil the exits again with this eebench"
        )
    return meta
