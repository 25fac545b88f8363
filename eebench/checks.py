"""Checks of user input made before any model or env is built; each fails with one line.

    >>> check_device("cpu")
    'cpu'
    >>> check_device("gpu")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: unknown device 'gpu' (choose cpu, cuda or cuda:N)
    >>> check_seed(-1, "--seed")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: --seed -1: give a seed from 0 to 4294967295
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

from eebench.errors import EEBenchError

ENV_VAR = "EEBENCH_RESULTS"  # eebench.store.ENV_VAR, not imported: this module stays light
MAX_SEED = 2**32 - 1  # numpy's and gymnasium's seed range


def check_device(device: str, allow_meta: bool = False) -> str:
    """``cpu``, ``cuda``, ``cuda:N`` (a visible GPU), or ``meta`` where allowed."""
    device = str(device).strip()
    if device == "cpu" or (allow_meta and device == "meta"):
        return device
    if not re.fullmatch(r"cuda(:\d+)?", device):
        choices = "cpu, cuda, cuda:N or meta" if allow_meta else "cpu, cuda or cuda:N"
        raise EEBenchError(f"unknown device {device!r} (choose {choices})")
    if not _nvidia_driver():  # answers the common case without importing torch (seconds)
        raise EEBenchError(f"--device {device}: no CUDA GPU is visible on this machine (use --device cpu)")
    import torch

    if not torch.cuda.is_available():
        raise EEBenchError(f"--device {device}: no CUDA GPU is visible to torch on this machine (use --device cpu)")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise EEBenchError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s) "
                           f"(use cuda:0..cuda:{torch.cuda.device_count() - 1})")
    return device


def _nvidia_driver() -> bool:
    """Whether an NVIDIA driver is loaded (Linux: /proc/driver/nvidia or /dev/nvidia0); True
    elsewhere, where torch decides."""
    if not sys.platform.startswith("linux"):
        return True
    return (
        Path("/proc/driver/nvidia/version").exists() or Path("/dev/nvidia0").exists() or Path("/dev/nvidiactl").exists()
    )


def check_seed(seed: int, flag: str = "--seed") -> int:
    if not 0 <= int(seed) <= MAX_SEED:
        raise EEBenchError(f"{flag} {seed}: give a seed from 0 to {MAX_SEED}")
    return int(seed)


def check_output_file(path: str | os.PathLike, flag: str) -> Path:
    """A file the command will write: its folder exists and is writable, and it is not a folder."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise EEBenchError(f"{flag} {path} is a folder (give a file name inside it, e.g. {path / 'out.json'})")
    folder = path.parent
    if not folder.is_dir():
        raise EEBenchError(f"{flag} {path}: folder {folder} does not exist (create it, or choose another {flag})")
    if not os.access(folder, os.W_OK):
        raise EEBenchError(f"{flag} {path}: folder {folder} is not writable (choose another {flag})")
    return path


def check_output_dir(path: str | os.PathLike, flag: str, create: bool = True) -> Path:
    """A folder the command will write into: not a file, and writable; created if missing (with
    ``create``), else only checked to be creatable (its nearest existing parent is a writable folder)."""
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise EEBenchError(f"{flag} {path} is a file, not a folder (choose a folder)")
    if not create:
        parent = path
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise EEBenchError(f"{flag} {path}: cannot create a folder under {parent} (choose another {flag})")
        return path
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise EEBenchError(
            f"{flag} {path}: cannot create this folder ({err.strerror}; choose another {flag})"
        ) from None
    if not os.access(path, os.W_OK):
        raise EEBenchError(f"{flag} {path}: folder is not writable (choose another {flag})")
    return path


def check_results_path(path: str | os.PathLike | None, from_env: bool = False) -> None:
    """A results store given by --results or EEBENCH_RESULTS (``from_env``): its folder must exist
    (the default results/ folder is created by the store)."""
    given = path or os.environ.get(ENV_VAR)
    if not given:
        return
    p = Path(given).expanduser()
    where = ENV_VAR if from_env or not path else "--results"
    if p.is_dir():
        raise EEBenchError(f"{where} {p} is a folder (give a .sqlite file, e.g. {p / 'eebench.sqlite'})")
    if not p.parent.is_dir():
        raise EEBenchError(f"{where} {p}: folder {p.parent} does not exist (create it, or point {where} elsewhere)")
