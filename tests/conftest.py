"""Shared fixtures: one tiny real lerobot SmolVLA per session (built offline, random weights)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest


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
