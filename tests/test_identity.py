"""A result is keyed by what produced it: a checkpoint's weights and the config that drives them, the
exits' weights, a dataset's content (never its files' byte order, sizes or times)."""

from __future__ import annotations

import json
import shutil

import pytest
from helpers import ROOT, invoke


def eebench(*args, store):
    return invoke(*args, env={"EEBENCH_RESULTS": store}, cwd=ROOT)


@pytest.fixture(scope="module")
def saved_checkpoint(tmp_path_factory):
    """smolvla-tiny saved as a checkpoint directory (lerobot's files plus its vlm/), shared by the file."""
    from eebench.policies.load import load_policy, save_checkpoint

    return save_checkpoint(load_policy("smolvla-tiny"), tmp_path_factory.mktemp("ckpt") / "smolvla")


@pytest.fixture
def checkpoint(saved_checkpoint, tmp_path):
    """A copy of the saved checkpoint that a test may edit."""
    return shutil.copytree(saved_checkpoint, tmp_path / "ckpt")


def _rewrite_config(directory, indent=None, reverse=False, **changes) -> None:
    path = directory / "config.json"
    config = {**json.loads(path.read_text()), **changes}
    if reverse:
        config = dict(reversed(list(config.items())))
    path.write_text(json.dumps(config, indent=indent))


def _eval(checkpoint, store, *extra):
    out = eebench("eval", "--policy", checkpoint, "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "5",
                  "--render", "fast", "--json", *extra, store=store)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_a_checkpoints_config_json_is_part_of_its_identity(checkpoint, tmp_path):
    """Edited n_action_steps in the same folder: new episodes, not '1 already in'; a re-indented
    config.json with its keys in another order is the same policy."""
    store = tmp_path / "store.sqlite"
    first = _eval(checkpoint, store)
    assert first["written"] == 1 and first["policy_id"].startswith("sha256:") and "+config:" in first["policy_id"]
    _rewrite_config(checkpoint, indent=1, reverse=True)  # only whitespace and key order
    same = _eval(checkpoint, store)
    assert (same["written"], same["skipped"], same["policy_id"]) == (0, 1, first["policy_id"])
    _rewrite_config(checkpoint, n_action_steps=3)
    edited = _eval(checkpoint, store)
    assert edited["written"] == 1 and edited["skipped"] == 0 and edited["policy_id"] != first["policy_id"]
    weights = first["policy_id"].split("+")[0]
    assert edited["policy_id"].split("+")[0] == weights  # the same weights, another behaviour

    from eebench.store import ResultsStore

    rows = ResultsStore.open(store, create=False).episodes(benchmark="metaworld")
    assert sorted(rows["policy_id"]) == sorted([first["policy_id"], edited["policy_id"]])


def test_which_files_and_fields_make_a_checkpoints_identity(checkpoint):
    """Behaviour fields, processors and their state files count; hub and optimiser bookkeeping do not."""
    from safetensors.numpy import save_file

    from eebench.policies.load import checkpoint_revision

    base = checkpoint_revision(str(checkpoint))
    _rewrite_config(checkpoint, repo_id="someone/else", push_to_hub=True, tags=["x"], optimizer_lr=0.5,
                    scheduler_warmup_steps=3, device="cuda", pretrained_path="/elsewhere")
    assert checkpoint_revision(str(checkpoint)) == base
    for field, value in (("chunk_size", 8), ("num_steps", 4), ("n_action_steps", 3)):
        edited = shutil.copytree(checkpoint, checkpoint.parent / f"edited-{field}")
        _rewrite_config(edited, **{field: value})
        assert checkpoint_revision(str(edited)) != base, field

    processor = checkpoint / "policy_preprocessor.json"
    pipeline = json.loads(processor.read_text())
    pipeline["steps"][-1]["state_file"] = "policy_preprocessor_step_5_normalizer_processor.safetensors"
    processor.write_text(json.dumps(pipeline))
    named = checkpoint_revision(str(checkpoint))
    assert named != base
    stats = checkpoint / pipeline["steps"][-1]["state_file"]
    import numpy as np

    save_file({"observation.state.mean": np.zeros(4, np.float32)}, str(stats))
    with_stats = checkpoint_revision(str(checkpoint))
    save_file({"observation.state.mean": np.ones(4, np.float32)}, str(stats))  # other normalisation statistics
    other_stats = checkpoint_revision(str(checkpoint))
    assert len({named, with_stats, other_stats}) == 3
    processor.write_text(json.dumps(pipeline, indent=3))  # re-indented: the same processors
    assert checkpoint_revision(str(checkpoint)) == other_stats
    vlm = checkpoint / "vlm" / "config.json"  # the VLM's own config, which eebench loads from the checkpoint
    vlm.write_text(json.dumps({**json.loads(vlm.read_text()), "tie_word_embeddings": True}))
    assert checkpoint_revision(str(checkpoint)) != other_stats


def test_exits_are_identified_by_their_weights_not_their_json(tmp_path):
    """An untouched exits folder keeps the id its exits.json records (old stores' ids hold); exit
    weights replaced beside the same exits.json are other exits, with new episodes."""
    import torch
    from safetensors.torch import load_file, save_file

    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load("smolvla-tiny")
    folder = ep.save_exits(tmp_path / "exits")
    recorded = json.loads((folder / "exits.json").read_text())["exits_hash"]
    assert ExitedPolicy.load("smolvla-tiny", exits=folder).exits_id() == f"exits:{recorded}"
    assert ExitedPolicy.load("smolvla-tiny", exits=folder, meta=True).exits_id() == f"exits:{recorded}"

    store = tmp_path / "store.sqlite"
    args = ["eval", "--policy", "smolvla-tiny", "--exits", folder, "--vad", "4,6,3", "--tasks", "reach-v3",
            "--episodes", "1", "--max-steps", "5", "--render", "fast", "--json"]
    first = json.loads(eebench(*args, store=store).stdout)
    assert first["written"] == 1 and first["exits_id"] == f"exits:{recorded}"
    weights = folder / "exits.safetensors"
    state = load_file(str(weights))
    save_file({name: torch.full_like(t, 0.01) for name, t in state.items()}, str(weights))
    replaced = eebench(*args, store=store)
    assert replaced.returncode == 0, replaced.stderr
    again = json.loads(replaced.stdout)
    assert again["written"] == 1 and again["skipped"] == 0 and again["exits_id"] != first["exits_id"]
    assert again["exits_id"] == ExitedPolicy.load("smolvla-tiny", exits=folder, meta=True).exits_id()


def test_the_exits_file_hash_is_the_state_dicts_for_every_dtype(tmp_path):
    """Read without torch from the file, it equals state_dict_hash of the tensors (bf16 included)."""
    import torch
    from safetensors.torch import save_file

    from eebench.errors import EEBenchError
    from eebench.policies.exits_files import exits_weights_hash
    from eebench.policies.load import state_dict_hash

    state = {"vlm.2.w": torch.randn(3, 5), "expert.4.b": torch.randn(7).to(torch.bfloat16),
             "expert.4.n": torch.arange(4), "half": torch.tensor([2.5], dtype=torch.float16)}
    save_file(state, str(tmp_path / "exits.safetensors"))
    assert exits_weights_hash(tmp_path) == state_dict_hash(state)
    (tmp_path / "exits.safetensors").write_bytes((tmp_path / "exits.safetensors").read_bytes()[:-3])
    with pytest.raises(EEBenchError, match="cannot read exit weights .*ends inside"):
        exits_weights_hash(tmp_path)
    for garbage in (b"", b"\x00garbage", (8).to_bytes(8, "little") + b"[1,2,3]!"):
        (tmp_path / "exits.safetensors").write_bytes(garbage)
        with pytest.raises(EEBenchError, match="cannot read exit weights"):
            exits_weights_hash(tmp_path)


def test_one_dataset_one_id_whatever_the_hash_seed(tmp_path):
    """`testbed demos` under PYTHONHASHSEED 1 and 2 writes the same data (lerobot's meta/stats.json in
    another key order) and gets one dataset id. The expert's episodes come from the same saved task
    parts (the command resumes from them), so no simulator runs: what is under test is the writing."""
    import os
    import subprocess

    import numpy as np
    from helpers import CLI, cli_env

    from eebench.controllers.calibrate import dataset_identity
    from eebench.testbed.demos import Demo, save_part

    rng = np.random.default_rng(0)
    demos = [Demo("reach-v3", seed, rng.integers(0, 255, (6, 64, 64, 3), dtype=np.uint8),
                  rng.standard_normal((6, 4), dtype=np.float32), rng.uniform(-1, 1, (6, 4)).astype(np.float32))
             for seed in (0, 1)]
    runs = {}
    for seed in (1, 2):
        out = tmp_path / f"hashseed-{seed}" / "demos"
        save_part(out.with_name("demos.parts") / "reach-v3.npz", demos, tried=2)
        env = {**cli_env(), "PYTHONHASHSEED": str(seed), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        runs[seed] = (out, subprocess.Popen([*CLI, "testbed", "demos", "--tasks", "reach", "-n", "2", "--workers",
                                             "1", "--out", str(out)], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                            stderr=subprocess.PIPE, text=True))
    for _, proc in runs.values():
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
    (one, _), (two, _) = runs.values()
    stats = [json.loads((root / "meta" / "stats.json").read_text()) for root in (one, two)]
    assert stats[0] == stats[1]
    assert dataset_identity(one, [0, 5, 11]) == dataset_identity(two, [0, 5, 11])
    assert dataset_identity(one, [0, 5, 11]) != dataset_identity(one, [0, 5])


def test_other_weights_of_the_same_size_and_time_are_another_policy_to_the_flop_cache(checkpoint, tmp_path):
    """`profile --device meta` answers a checkpoint from the FLOP cache only for the same content:
    weights replaced by others of the same size, their modification time restored, are counted as
    the new weights (their id), never filed under the old one."""
    import os

    env = {"EEBENCH_HOME": tmp_path / "home"}
    args = ["profile", "--policy", checkpoint, "--device", "meta", "--vad", "4,6,3", "--json",
            "--results", tmp_path / "p.sqlite"]
    first = invoke(*args, env=env)
    assert first.returncode == 0, first.stderr
    old_id = {r["policy_id"] for r in json.loads(first.stdout)["records"]}
    weights = checkpoint / "model.safetensors"
    stamp, size = weights.stat(), weights.stat().st_size
    data = bytearray(weights.read_bytes())
    data[-2] ^= 0x01  # another value in the last tensor: other weights, the same header and size
    weights.write_bytes(bytes(data))
    os.utime(weights, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    assert (weights.stat().st_size, weights.stat().st_mtime_ns) == (size, stamp.st_mtime_ns)
    again = invoke(*args, env=env)
    assert again.returncode == 0, again.stderr
    new_id = {r["policy_id"] for r in json.loads(again.stdout)["records"]}
    from eebench.policies.load import checkpoint_revision

    assert len(old_id) == len(new_id) == 1 and new_id != old_id and new_id == {checkpoint_revision(str(checkpoint))}
