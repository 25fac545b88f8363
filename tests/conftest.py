import os
import sys
from pathlib import Path

# One thread per process: the test machine has 2 cores, often shared; oversubscribed OpenMP
# threads make tiny models 10-30x slower. Must be set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    from distil_data import make_dataset

    return make_dataset(tmp_path_factory.mktemp("data") / "tiny")


@pytest.fixture(scope="session")
def tiny_teacher(tiny_dataset, tmp_path_factory) -> Path:
    """smolvla-tiny fitted to ``tiny_dataset`` briefly, saved as a lerobot checkpoint directory."""
    from distil_data import train_teacher

    return train_teacher(tiny_dataset, tmp_path_factory.mktemp("teacher") / "ckpt", steps=80, batch_size=8, lr=2e-3)


def cli_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env["HF_HUB_OFFLINE"] = "1"
    return env


CLI = [sys.executable, "-c", "from eebench.cli import main; main()"]
