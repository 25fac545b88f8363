"""Checkpoint directories: weights fully loaded or one error naming the tensors; broken files say so."""

from __future__ import annotations

import json

import forked
import pytest
from helpers import cli_env

from eebench.errors import EEBenchError


def _saved(name, directory):
    from eebench.policies.load import load_policy, save_checkpoint

    return save_checkpoint(load_policy(name), directory)


def _drop_tensor(directory):
    from safetensors.torch import load_file, save_file

    weights = directory / "model.safetensors"
    state = load_file(str(weights))
    name = sorted(state)[-1]
    del state[name]
    save_file(state, str(weights), metadata={"format": "pt"})
    return name


@pytest.mark.parametrize("name", ["smolvla-tiny", "pi05-tiny"])
def test_a_checkpoint_missing_one_tensor_fails_naming_it(name, tmp_path):
    """lerobot's pi0.5 from_pretrained keeps random weights with only a warning; eebench refuses."""
    from eebench.policies.load import load_policy

    directory = _saved(name, tmp_path / "ckpt")
    loaded = load_policy(str(directory))
    total = len(loaded.policy.state_dict())
    assert loaded.meta["tensors_loaded"] == (total, total)
    dropped = _drop_tensor(directory)
    proc = forked.run(["info", "--policy", str(directory)], env=cli_env(), timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("eebench: error:") and dropped in lines[0] and "missing" in lines[0]


def test_loading_a_checkpoint_leaves_no_temporary_file(tmp_path, monkeypatch):
    """lerobot's config loading writes a temporary JSON it never removes; loading through eebench leaves none."""
    import tempfile

    from eebench.policies.load import load_policy

    directory = _saved("smolvla-tiny", tmp_path / "ckpt")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    load_policy(str(directory))
    assert list(scratch.iterdir()) == [] and tempfile.tempdir == str(scratch)


def test_a_checkpoint_whose_weights_differ_from_the_policy_fails(tmp_path):
    """A tensor of another shape in model.safetensors is named, never silently skipped."""
    import torch
    from safetensors.torch import load_file, save_file

    from eebench.policies.load import load_policy

    directory = _saved("pi0-tiny", tmp_path / "ckpt")
    weights = directory / "model.safetensors"
    state = load_file(str(weights))
    name = "model.action_out_proj.bias"
    state[name] = torch.zeros(state[name].shape[0] + 1)
    save_file(state, str(weights), metadata={"format": "pt"})
    with pytest.raises(EEBenchError, match="action_out_proj.bias"):
        load_policy(str(directory))


def test_checkpoint_config_missing_or_broken_says_so(tmp_path):
    from eebench.policies.load import load_policy

    (tmp_path / "empty").mkdir()
    with pytest.raises(EEBenchError, match="has no config.json") as err:
        load_policy(str(tmp_path / "empty"))
    assert "hub" not in str(err.value)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text('{"type": "pi05", ')
    with pytest.raises(EEBenchError, match="is not valid JSON"):
        load_policy(str(broken))
    (broken / "config.json").write_text(json.dumps({"type": "pi05"}))
    with pytest.raises(EEBenchError, match="has no model.safetensors"):
        load_policy(str(broken))


def test_corrupt_exits_files_are_one_error(tiny, tmp_path):
    from eebench.policies.exited import ExitedPolicy

    tiny.save_exits(tmp_path / "exits")
    (tmp_path / "exits" / "exits.safetensors").write_bytes(b"\x00garbage")
    with pytest.raises(EEBenchError, match="cannot read exit weights"):
        ExitedPolicy.load("smolvla-tiny", exits=tmp_path / "exits")
    (tmp_path / "exits" / "exits.json").write_text("{not json")
    with pytest.raises(EEBenchError, match="not valid JSON"):
        ExitedPolicy.load("smolvla-tiny", exits=tmp_path / "exits")
