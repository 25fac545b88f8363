"""SmolVLA checkpoint directories: what eebench writes beside lerobot's files, and how it reads them.

A directory saved by ``save_checkpoint`` is lerobot's ``save_pretrained`` output (config,
``model.safetensors``, processors) plus the VLM model directory as ``vlm/`` (config, tokenizer,
processor), which lerobot's SmolVLA loads by name; ``loading`` points the config and the tokenizer
step at that copy, so the directory is self-contained.
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

LOCAL_VLM_DIR = "vlm"  # beside a saved checkpoint: the VLM model directory it was built with
BEHAVIOUR_FILES = (LOCAL_VLM_DIR,)  # what loading reads beside lerobot's files (its config and tokenizer)


def save_checkpoint(loaded, directory: str | Path) -> Path:
    """lerobot's ``save_pretrained`` for policy and processors, plus the local VLM directory."""
    directory = Path(directory)
    loaded.policy.save_pretrained(directory)
    loaded.preprocessor.save_pretrained(directory)
    loaded.postprocessor.save_pretrained(directory)
    shutil.copytree(loaded.policy.config.vlm_model_name, directory / LOCAL_VLM_DIR, dirs_exist_ok=True)
    return directory


def loading(path_or_id: str, config):
    """(context to build the policy in, processor overrides) for a SmolVLA checkpoint.

    Checkpoints saved by eebench carry their VLM directory as ``vlm/``: the config's
    ``vlm_model_name`` and the saved tokenizer step (which names the directory it was trained
    with) are pointed at the copy inside.
    """
    local = Path(path_or_id) / LOCAL_VLM_DIR
    if not local.is_dir():
        return contextlib.nullcontext(), {}
    config.vlm_model_name = str(local)
    return contextlib.nullcontext(), {"tokenizer_processor": {"tokenizer_name": str(local)}}
