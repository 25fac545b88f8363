"""`eebench testbed demos`: scripted experts -> a loadable LeRobotDataset in lerobot's Meta-World layout."""

import json
import os
import random

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
from typer.testing import CliRunner

from eebench.cli import app
from eebench.envs.metaworld import Look, task_description
from eebench.errors import EEBenchError
from eebench.testbed.demos import collect_demos, dataset_look


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("tb") / "demos"
    result = CliRunner().invoke(
        app,
        [
            "testbed",
            "demos",
            "--tasks",
            "reach,drawer-close",
            "--episodes-per-task",
            "2",
            "--out",
            str(out),
            "--workers",
            "2",
        ],
    )
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert "wrote" in result.output and "episodes/min" in result.output
    return out


def test_dataset_loads_with_lerobot_layout(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("eebench/metaworld-demos", root=demos)
    assert ds.num_episodes == 4
    assert ds.features["observation.image"]["shape"] == (64, 64, 3)
    assert ds.features["observation.state"]["shape"] == (4,) and ds.features["action"]["shape"] == (4,)
    assert ds.fps == 80
    side = json.loads((demos / "eebench.json").read_text())
    assert side["complete"] and side["look"] == "fast@64" and side["render"] == "fast" and side["image_size"] == 64
    assert all(s < 1000 for seeds in side["seeds"].values() for s in seeds)  # never an evaluation seed
    assert dataset_look(demos) == Look("fast", 64)
    tasks = set()
    for i in (0, ds.num_frames // 2, ds.num_frames - 1):
        item = ds[i]
        img = item["observation.image"]
        assert img.shape == (3, 64, 64) and float(img.max() - img.min()) > 0.1  # not a black frame
        assert item["action"].abs().max() <= 1.0
        tasks.add(item["task"])
    assert tasks == {task_description("reach"), task_description("drawer-close")}


def test_first_frame_is_the_env_observation(demos):
    """Recorded images/states are exactly what the eval env shows the policy at that seed."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eebench.envs.metaworld import cached_env

    ds = LeRobotDataset("eebench/metaworld-demos", root=demos)
    seed = json.loads((demos / "eebench.json").read_text())["seeds"]["reach-v3"][0]
    obs = cached_env("reach-v3", Look("fast", 64)).reset(seed=seed)[0]
    item = ds[0]
    np.testing.assert_allclose(item["observation.state"].numpy(), obs["agent_pos"].astype(np.float32))
    np.testing.assert_allclose(item["observation.image"].permute(1, 2, 0).numpy() * 255, obs["pixels"], atol=1)


def test_rerun_is_idempotent_and_different_args_refused(demos, capsys):
    info = collect_demos("reach,drawer-close", 2, out=demos, workers=1, show_progress=False)
    assert info["skipped"]
    with pytest.raises(EEBenchError, match="--overwrite"):
        collect_demos("reach", 3, out=demos, workers=1, show_progress=False)


def test_bad_task_is_one_line():
    result = CliRunner().invoke(app, ["testbed", "demos", "--tasks", "reach,pussh", "-n", "1"])
    assert isinstance(result.exception, EEBenchError) and "did you mean 'push-v3'" in str(result.exception)


def test_task_parts_make_collection_resumable(tmp_path):
    from eebench.envs.metaworld import resolve_tasks
    from eebench.testbed.demos import collect_task

    ref = resolve_tasks("reach")[0]
    first = collect_task(ref, 1, Look("fast", 64), parts_dir=tmp_path)
    assert (tmp_path / "reach-v3.npz").exists() and first["seeds"] == [0]
    events = []
    again = collect_task(ref, 1, Look("fast", 64), parts_dir=tmp_path, progress=events.append)
    assert events and events[0]["cached"]  # loaded, not simulated
    np.testing.assert_array_equal(again["demos"][0].images, first["demos"][0].images)
    np.testing.assert_array_equal(again["demos"][0].actions, first["demos"][0].actions)


def test_column_reader_gives_lerobots_samples_bit_for_bit(demos, monkeypatch):
    """eebench's window query (lerobot #4392 worked around) returns lerobot's own samples, every one."""
    import torch
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eebench import lerobot_reader

    stock = lerobot_reader._stock or DatasetReader._query_hf_dataset
    assert stock is not lerobot_reader._query_columns
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", stock)
    # a window on two keys, reaching before the episode's start and past its end (padding)
    delta = {"action": [i / 80 for i in range(10)], "observation.state": [-2 / 80, 0.0]}
    ds = LeRobotDataset("eebench/metaworld-demos", root=demos, delta_timestamps=delta)
    want = [ds[i] for i in range(len(ds))]
    lerobot_reader.read_queried_columns()
    assert DatasetReader._query_hf_dataset is lerobot_reader._query_columns
    got = [ds[i] for i in range(len(ds))]
    assert got[0]["action"].shape == (10, 4) and bool(got[0]["observation.state_is_pad"][0])
    for a, b in zip(want, got, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]) if isinstance(a[key], torch.Tensor) else a[key] == b[key], key


def test_column_reader_is_written_for_the_installed_lerobot():
    """Fails on a lerobot upgrade: check its DatasetReader._query_hf_dataset, then update KNOWN_LEROBOT
    (lerobot 0.7.1 fixed lerobot issue #4392 itself: eebench/lerobot_reader.py can go)."""
    from importlib.metadata import version

    from eebench import lerobot_reader

    assert version("lerobot") in lerobot_reader.KNOWN_LEROBOT


def test_column_reader_leaves_an_unknown_lerobots_reader_alone(monkeypatch):
    from lerobot.datasets.dataset_reader import DatasetReader

    from eebench import lerobot_reader

    stock = lerobot_reader._stock or DatasetReader._query_hf_dataset
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", stock)
    monkeypatch.setattr(lerobot_reader, "version", lambda name: "0.9.0")
    assert lerobot_reader.read_queried_columns() is False
    assert DatasetReader._query_hf_dataset is stock


def test_training_processes_are_seeded_apart(monkeypatch):
    """lerobot seeds every lerobot-train process alike; eebench.testbed.lerobot_train adds the rank,
    so each process draws its own flow-matching noise (rank 0 keeps the seed, and so the data order
    and the initial weights DDP copies to the others). Fails loudly if lerobot moves set_seed."""
    import lerobot.scripts.lerobot_train as train
    import torch

    from eebench.testbed import lerobot_train

    monkeypatch.setattr(train, "set_seed", train.set_seed)  # restored after the test
    lerobot_train.seed_per_rank()
    lerobot_train.seed_per_rank()  # installing twice adds the rank once
    draws, states = {}, (random.getstate(), np.random.get_state())
    with torch.random.fork_rng():  # the random streams of later tests in this process stay theirs
        for rank in ("0", "1"):
            monkeypatch.setenv("RANK", rank)
            train.set_seed(7)
            draws[rank] = (torch.initial_seed(), torch.rand(3))
    random.setstate(states[0])
    np.random.set_state(states[1])
    assert draws["0"][0] == 7 and draws["1"][0] == 8
    assert not torch.equal(draws["0"][1], draws["1"][1])


def test_resuming_training_at_another_batch_is_one_line(tmp_path, demos):
    """lerobot resumes at the per-process batch its checkpoint saved: asking for another split is
    refused before lerobot-train starts, naming what the checkpoint was trained with."""
    from eebench.testbed.train import train_policy

    pretrained = tmp_path / "train" / "checkpoints" / "000010" / "pretrained_model"
    pretrained.mkdir(parents=True)
    (pretrained / "train_config.json").write_text(json.dumps({"batch_size": 32}))
    (tmp_path / "train" / "checkpoints" / "last").symlink_to("000010")
    with pytest.raises(EEBenchError, match=r"batch 32 per process, not 64 \(64 over 1\)"):
        train_policy(demos, tmp_path / "train", steps=20, batch_size=64, processes=1, resume=True)


def test_resuming_training_with_another_n_action_steps_is_one_line(tmp_path, demos):
    """lerobot resumes with the policy config its checkpoint saved: another ``n_action_steps`` is
    refused before lerobot-train starts (it would be ignored), and a new run writes the asked one."""
    from eebench.testbed.train import lerobot_train_args, train_policy

    pretrained = tmp_path / "train" / "checkpoints" / "000010" / "pretrained_model"
    pretrained.mkdir(parents=True)
    (pretrained / "train_config.json").write_text(json.dumps({"batch_size": 64, "policy": {"n_action_steps": 5}}))
    (tmp_path / "train" / "checkpoints" / "last").symlink_to("000010")
    with pytest.raises(EEBenchError, match=r"started with n_action_steps 5, not 10: resume with --n-action-steps 5"):
        train_policy(demos, tmp_path / "train", steps=20, batch_size=64, processes=1, n_action_steps=10, resume=True)
    args = lerobot_train_args(demos, tmp_path / "new", 20, 8, 5e-4, 1, 0, 20, 10, 0, "cpu", n_action_steps=10)
    assert "--policy.n_action_steps=10" in args and "--policy.chunk_size=10" in args
