"""Shared fixtures: a tiny real lerobot SmolVLA (built offline, random weights), results stores
populated through the real write path (storedata.py), and a small local LeRobotDataset with a
teacher fitted to it (distil_data.py)."""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

# One thread per process: the test machine has 2 cores, often shared; oversubscribed OpenMP
# threads make tiny models 10-30x slower. Must be set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# One eebench cache per test session (built presets' local files, FLOP counts), shared by every test
# and every CLI subprocess: nothing is read from or left in the user's ~/.cache/eebench.
os.environ["EEBENCH_HOME"] = tempfile.mkdtemp(prefix="eebench-tests-")
atexit.register(shutil.rmtree, os.environ["EEBENCH_HOME"], ignore_errors=True)

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pytest  # noqa: E402
from storedata import populate  # noqa: E402


@pytest.fixture(scope="session")
def tiny():
    """ExitedPolicy over the smolvla-tiny preset with fresh (untrained) exits at 2, 4, 6."""
    from eebench.policies.exited import ExitedPolicy

    return ExitedPolicy.load("smolvla-tiny")


@pytest.fixture
def tiny_batch(tiny):
    return tiny.sample_batch(batch_size=2, seed=1)


@pytest.fixture
def tiny_noise(tiny):
    import torch

    return torch.randn(tiny.noise_shape(2), generator=torch.Generator().manual_seed(3))


@pytest.fixture
def small_store(tmp_path: Path) -> Path:
    return populate(tmp_path / "small.sqlite", n_tasks=8)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    from distil_data import make_dataset

    return make_dataset(tmp_path_factory.mktemp("data") / "tiny")


@pytest.fixture(scope="session")
def tiny_teacher(tiny_dataset, tmp_path_factory) -> Path:
    """smolvla-tiny fitted to ``tiny_dataset`` briefly, saved as a lerobot checkpoint directory."""
    from distil_data import train_teacher

    return train_teacher(tiny_dataset, tmp_path_factory.mktemp("teacher") / "ckpt", steps=80, batch_size=8, lr=2e-3)


def pytest_collection_modifyitems(config, items):
    """Longest test files first. tests/durations.json holds seconds per file (the README's test
    command with ``--durations=0``, each test's setup, call and teardown summed per file); with one
    file per worker process (pytest-xdist's ``--dist loadfile``) the files started last are then
    short ones, and both cores finish together instead of one running a long file alone at the
    end (``--no-loadscope-reorder`` in pyproject.toml: xdist would otherwise hand out files by
    their number of tests, and the 95-s testbed build, one test, ran last while the other core
    idled). A file it does not list goes first (it may be long); files under 0.5 s are listed as
    0. Only the order of files changes: tests within a file keep theirs."""
    import json

    seconds = json.loads((Path(__file__).parent / "durations.json").read_text())
    items.sort(key=lambda item: -seconds.get(item.path.name, float("inf")))
