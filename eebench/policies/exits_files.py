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
