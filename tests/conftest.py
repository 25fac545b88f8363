"""Fixtures: stores populated through the real write path (see storedata.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from storedata import populate


@pytest.fixture
def small_store(tmp_path: Path) -> Path:
    return populate(tmp_path / "small.sqlite", n_tasks=8)
