"""The policy the evaluation benchmarks run: the testbed checkpoint when ``eebench testbed build``
made one, else a preset (``fallback``: smolvla-tiny, or the testbed's own architecture smolvla-testbed;
random weights: rates, not success, are what is measured)."""

from __future__ import annotations

import json
from pathlib import Path


def default_policy(root: str = "results/testbed", config: str = "full", fallback: str = "smolvla-tiny") -> str:
    manifest = Path(root) / config / "build.json"
    if manifest.exists():
        checkpoint = json.loads(manifest.read_text()).get("checkpoint")
        if checkpoint and Path(checkpoint).exists():
            return checkpoint
    return fallback
