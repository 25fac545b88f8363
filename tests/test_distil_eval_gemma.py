"""pi0.5 and pi0 distil end to end on a local LIBERO-layout dataset, then evaluate with those exits."""

from __future__ import annotations

import json

import pytest
from helpers import ROOT, invoke


@pytest.fixture(scope="module")
def libero_dataset(tmp_path_factory):
    from distil_data import LIBERO_FEATURES, make_dataset

    return make_dataset(
        tmp_path_factory.mktemp("data") / "libero_layout", episodes=3, frames=12, features=LIBERO_FEATURES
    )


def _eebench(*args, store=None):
    return invoke(*args, env={} if store is None else {"EEBENCH_RESULTS": store}, cwd=ROOT)


@pytest.mark.parametrize("policy", ["pi05-tiny", "pi0-tiny"])
def test_distil_then_eval(policy, libero_dataset, tmp_path):
    run = tmp_path / "run"
    result = _eebench("distil", "--policy", policy, "--dataset", libero_dataset, "--out", run, "--steps", 3,
                      "--batch-size", 2, "--warmup", 1, "--val-frames", 4, "--log-every", 1, "--json",
                      store=tmp_path / "store.sqlite")
    assert result.returncode == 0, result.stderr
    report = json.loads((run / "report.json").read_text())
    assert report["frozen_unchanged"]
    rows = report["val"]["exits"]
    assert len(rows) == 4 and all(row["mse_exit"] >= 0 and row["mse_truncation"] >= 0 for row in rows)
    steps = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if '"loss"' in line]
    assert len(steps) == 3 and all(s["loss"] > 0 for s in steps)

    pytest.importorskip("libero")
    result = _eebench("eval", "--policy", policy, "--exits", run / "checkpoints" / "last", "--benchmark", "libero",
                      "--tasks", "libero_spatial:0", "--vad", "2,4,2", "--episodes", 1, "--max-steps", 3,
                      "--render", "fast", "--json", store=tmp_path / "store.sqlite")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["written"] == 1
