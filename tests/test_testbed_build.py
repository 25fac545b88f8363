"""The testbed pipeline on a sliver (``--config ci``): every stage runs and leaves its artefact."""

from __future__ import annotations

import json
import subprocess

import pytest

from helpers import CLI, ROOT, cli_env


@pytest.mark.slow
def test_ci_build_produces_checkpoint_exits_rows_and_plots(tmp_path):
    env = {**cli_env(), "MUJOCO_GL": "egl"}
    store, plots = tmp_path / "store.sqlite", tmp_path / "plots"
    args = [*CLI, "testbed", "build", "--config", "ci", "--root", str(tmp_path / "tb"), "--results", str(store),
            "--out", str(plots)]
    result = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=1200)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    manifest = json.loads((tmp_path / "tb" / "ci" / "build.json").read_text())
    assert set(manifest["stages"]) == {"demos", "train", "distil", "profile", "eval", "plots"}
    checkpoint = manifest["checkpoint"]
    assert (tmp_path / "tb" / "ci" / "train").exists() and checkpoint.endswith("pretrained_model")
    exits = json.loads((tmp_path / "tb" / "ci" / "distil" / "checkpoints" / "last" / "exits.json").read_text())
    assert exits["vlm_exits"] == [2, 4, 6]

    from eebench.store import ResultsStore

    db = ResultsStore.open(store, create=False)
    episodes = db.episodes(benchmark="metaworld", policy=checkpoint)
    assert len(episodes) == 2 * 3  # 2 tasks x 3 budgets x 1 episode
    assert len(db.profiles(policy=checkpoint)) == 3
    for path in manifest["plots"]:
        assert (plots / path.split("/")[-1]).stat().st_size > 10_000

    # a second build finds every stage done and adds nothing
    again = subprocess.run(args, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert len(ResultsStore.open(store, create=False).episodes(benchmark="metaworld", policy=checkpoint)) == 6
