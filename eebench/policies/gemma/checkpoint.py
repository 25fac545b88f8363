"""Checkpoint directories of the Gemma families: lerobot's files plus the geometry and the tokenizer.

A directory saved by ``save_checkpoint`` is lerobot's ``save_pretrained`` output (config,
``model.safetensors``, processors) plus ``eebench_geometry.json`` (tiny presets are shrunk through
lerobot's constructors, so loading needs the geometry) and ``tokenizer/`` (lerobot's processor
otherwise asks the hub for ``google/paligemma-3b-pt-224``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

from eebench.policies.gemma.build import local_tokenizer_dir, preset_geometry, shrunk
from eebench.policies.gemma.geometry import REAL_PALIGEMMA, GemmaGeometry, PaliGemmaGeometry, SiglipGeometry

GEOMETRY_FILES = ("eebench_geometry.json", "eebench_pi05.json")  # written, and read (the older name too)
TOKENIZER_DIR = "tokenizer"  # beside a saved checkpoint: the local tokenizer its processor uses
BEHAVIOUR_FILES = (*GEOMETRY_FILES, TOKENIZER_DIR)  # what loading reads beside lerobot's files


def save_checkpoint(loaded, directory: str | Path) -> Path:
    """lerobot's ``save_pretrained`` for policy and processors, plus the geometry and the tokenizer."""
    directory = Path(directory)
    loaded.policy.save_pretrained(directory)
    loaded.preprocessor.save_pretrained(directory)
    loaded.postprocessor.save_pretrained(directory)
    shutil.copytree(local_tokenizer_dir(), directory / TOKENIZER_DIR, dirs_exist_ok=True)
    (directory / GEOMETRY_FILES[0]).write_text(json.dumps(asdict(preset_geometry(loaded.preset)), indent=2))
    return directory


def checkpoint_geometry(path_or_id: str) -> PaliGemmaGeometry:
    """The geometry of a checkpoint saved by eebench; real size otherwise."""
    from eebench.errors import EEBenchError

    file = next((Path(path_or_id) / name for name in GEOMETRY_FILES if (Path(path_or_id) / name).is_file()), None)
    if file is None:
        return REAL_PALIGEMMA
    try:
        data = json.loads(file.read_text())
        return PaliGemmaGeometry(
            backbone=GemmaGeometry(**data["backbone"]), expert=GemmaGeometry(**data["expert"]),
            vision=SiglipGeometry(**data["vision"]) if data.get("vision") else None, vocab=data.get("vocab"),
        )
    except (ValueError, KeyError, TypeError) as err:
        raise EEBenchError(
            f"{file} is not a geometry eebench wrote ({type(err).__name__}: {err}); restore it or delete it"
        ) from None


def loading(family: str, path_or_id: str):
    """(context to build the policy in, processor overrides) for a checkpoint of lerobot's ``family``."""
    from eebench.policies.gemma.build import lerobot_modules

    modeling = lerobot_modules(family)[0]
    local = Path(path_or_id) / TOKENIZER_DIR
    overrides = {"tokenizer_processor": {"tokenizer_name": str(local)}} if local.is_dir() else {}
    return shrunk(modeling, checkpoint_geometry(path_or_id)), overrides
