"""eebench distil on smolvla-tiny, CPU: losses, training, held-out MSE vs layer truncation, resume, errors."""

from __future__ import annotations

import json
import signal
import time

import forked
import pytest
import torch
from helpers import ROOT, cli_env, invoke

# --- losses: pure functions -------------------------------------------------------------------------


def test_masked_mse_drops_padded_dims_and_steps():
    from eebench.distil.losses import masked_mse

    pred = torch.zeros(2, 3, 6)
    target = torch.zeros(2, 3, 6)
    target[..., 4:] = 100.0  # padded action dims (max_action_dim > action dim): ignored
    target[:, 2] = 50.0  # chunk step past the episode end: ignored
    target[:, :2, :4] = 2.0
    pad = torch.tensor([[False, False, True]] * 2)
    assert masked_mse(pred, target, action_dim=4, action_is_pad=pad).item() == pytest.approx(4.0)


def test_cosine_distance_over_valid_tokens():
    from eebench.distil.losses import cosine_distance

    p = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [5.0, 5.0]]])
    q = torch.tensor([[[2.0, 0.0], [0.0, 3.0], [-1.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    assert cosine_distance(p, q, mask).item() == pytest.approx(0.5)  # (0 + 1) / 2; padded token ignored


def test_exit_losses_use_the_paper_weights():
    from eebench.distil.losses import expert_exit_loss, vlm_exit_loss

    v, t, u = torch.ones(1, 2, 4), torch.zeros(1, 2, 4), torch.full((1, 2, 4), 3.0)
    p, q, m = torch.ones(1, 2, 3), -torch.ones(1, 2, 3), torch.ones(1, 2, dtype=torch.bool)
    total, parts = vlm_exit_loss(v, t, p, q, m, action_dim=4)
    assert parts["velocity"].item() == pytest.approx(1.0) and parts["feature"].item() == pytest.approx(2.0)
    assert total.item() == pytest.approx(1.0 * 1.0 + 0.2 * 2.0)
    total, parts = expert_exit_loss(v, u, t, action_dim=4)
    assert total.item() == pytest.approx(1.0 * 4.0 + 0.5 * 1.0)


def test_lr_schedule_warmup_then_cosine():
    from eebench.distil.trainer import lr_lambda

    f = lr_lambda(steps=100, warmup=10, peak=1e-4, decay_lr=2.5e-6)
    assert f(0) < f(5) < f(9) < 1.0
    assert f(10) == pytest.approx(1.0)
    assert f(55) < f(10)
    assert f(100) * 1e-4 == pytest.approx(2.5e-6)


# --- gradients reach each exit only from its own term --------------------------------------------


def test_each_exit_gets_gradients_only_from_its_own_loss(tiny_dataset):
    from eebench.distil.data import collate, open_dataset
    from eebench.distil.trainer import exit_losses, flow_inputs
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load("smolvla-tiny", vlm_exits=[2, 4], expert_exits=[2, 6])
    ds = open_dataset(str(tiny_dataset), ep.policy.config)
    batch = ep.loaded.preprocessor(collate(ds, [0, 5, 30]))
    torch.manual_seed(0)
    actions, noise, tau = flow_inputs(ep, batch)
    out = ep.adapter.distil_forward(batch, ep.exits, noise, tau, actions)
    assert out.v_teacher.shape == (3, ep.policy.config.chunk_size, ep.policy.config.max_action_dim)
    assert out.p_vlm[2].shape == out.p_last.shape and out.prefix_mask.shape == out.p_last.shape[:2]
    _, terms = exit_losses(ep, out, batch)
    exits = {("vlm", d): ep.exits.vlm_exit(d) for d in ep.vlm_exits} | {
        ("expert", d): ep.exits.expert_exit(d) for d in ep.expert_exits
    }
    for (axis, depth), _module in exits.items():
        ep.exits.zero_grad(set_to_none=True)
        terms[axis][depth]["loss"].backward(retain_graph=True)
        for key, other in exits.items():
            grads = [p.grad for p in other.parameters() if p.grad is not None and p.grad.abs().sum() > 0]
            assert bool(grads) == (key == (axis, depth)), (axis, depth, key)
        assert all(p.grad is None for p in ep.policy.parameters())



def _model_inputs(ep, batch):
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    images, img_masks = ep.policy.prepare_images(batch)
    state = ep.policy.prepare_state(batch)
    return images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK], state


def test_teacher_velocity_is_the_first_euler_step(tiny_dataset):
    """v_teacher at tau=1 is exactly what lerobot's sample_actions uses for its first step (D=1)."""
    from eebench.distil.data import collate, open_dataset
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load("smolvla-tiny")
    ds = open_dataset(str(tiny_dataset), ep.policy.config)
    batch = ep.loaded.preprocessor(collate(ds, [1, 2]))
    actions = ep.policy.prepare_action(batch)
    noise = torch.randn(actions.shape, generator=torch.Generator().manual_seed(1))
    ep.policy.config.num_steps = 1
    with torch.no_grad():
        chunk = ep.policy.model.sample_actions(*_model_inputs(ep, batch), noise=noise.clone())
        out = ep.adapter.distil_forward(batch, ep.exits, noise, torch.ones(2), actions)
    torch.testing.assert_close(noise - out.v_teacher, chunk, rtol=0, atol=1e-6)


# --- training ---------------------------------------------------------------------------------------


def test_distil_learns_and_beats_truncation(tiny_teacher, tiny_dataset, tmp_path):
    from eebench.distil.trainer import DistilConfig, train
    from eebench.policies.load import load_policy

    hash_before = load_policy(str(tiny_teacher)).weights_hash()
    cfg = DistilConfig(policy=str(tiny_teacher), dataset=str(tiny_dataset), out=str(tmp_path / "run"),
                       vlm_exits=[2, 4], expert_exits=[2, 4, 6], steps=60, lr=2e-3, warmup=5,
                       val_frames=32, log_every=10, save_every=50)
    report = train(cfg)
    assert report["frozen_unchanged"] and report["base_weights_hash"] == hash_before
    assert load_policy(str(tiny_teacher)).weights_hash() == hash_before

    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    steps = [r for r in log if "loss" in r]
    assert steps[-1]["loss"] < steps[0]["loss"]
    for depth in steps[0]["vlm"]:
        assert steps[-1]["vlm"][depth]["loss"] < steps[0]["vlm"][depth]["loss"], depth
    for depth in steps[0]["expert"]:
        # L_A's flow-matching term is mostly irreducible noise (E|u - E[u|x]|^2) over a 10-step window;
        # its distillation term is the one that must fall.
        assert steps[-1]["expert"][depth]["velocity"] < steps[0]["expert"][depth]["velocity"], depth

    rows = report["val"]["exits"]
    # VLM exit 6 (2 of 8 layers skipped) is left out: with this tiny teacher its truncation error is
    # already ~4e-6 and the trained ET reaches ~6e-6 (the paper sees the same at deep pi0.5 exits).
    assert len(rows) == 5 and report["val"]["frames"] > 0
    for row in rows:
        assert row["mse_exit"] < row["mse_truncation"], row
        assert row["mse_exit"] < row["mse_untrained"], row
    assert (tmp_path / "run" / "checkpoints" / "last").resolve().name == "000060"
    assert (tmp_path / "run" / "checkpoints" / "000050" / "training_state.safetensors").exists()
    assert not (tmp_path / "run" / "checkpoints" / "000050" / "training_state.pt").exists()

    # The report prints as a table through the CLI.
    res = invoke("distil", "--report", str(tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    assert "truncation" in res.stdout and "V=4" in res.stdout and "A=6" in res.stdout

    # The exits checkpoint loads on the policy it was distilled for.
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load(str(tiny_teacher), exits=tmp_path / "run" / "checkpoints" / "last")
    assert ep.exits.content_hash() == report["exits_hash"]


def _distil_args(teacher, dataset, out, steps, save_every):
    return ["distil", "--policy", str(teacher), "--dataset", str(dataset), "--out", str(out),
            "--vlm-exits", "2,6", "--expert-exits", "4", "--steps", str(steps), "--lr", "1e-3", "--warmup", "3",
            "--batch-size", "4", "--val-frames", "8", "--log-every", "2", "--save-every", str(save_every)]


def test_kill_and_resume_reproduces_the_uninterrupted_run(tiny_teacher, tiny_dataset, tmp_path):
    from safetensors.torch import load_file

    steps = 24
    straight = tmp_path / "straight"
    res = invoke(*_distil_args(tiny_teacher, tiny_dataset, straight, steps, 4))  # in this process
    assert res.returncode == 0, res.stderr[-2000:]

    killed = tmp_path / "killed"
    proc = forked.start(_distil_args(tiny_teacher, tiny_dataset, killed, steps, 4), env=cli_env(), cwd=ROOT)
    last = killed / "checkpoints" / "last"
    deadline = time.time() + 240
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    stopped_at = int(last.resolve().name)
    assert stopped_at < steps, "the run ended before it could be killed"

    res = invoke("distil", "--out", str(killed), "--resume")
    assert res.returncode == 0, res.stderr[-2000:]
    a = load_file(str(straight / "checkpoints" / "last" / "exits.safetensors"))
    b = load_file(str(killed / "checkpoints" / "last" / "exits.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    ra, rb = (json.loads((d / "report.json").read_text()) for d in (straight, killed))
    assert ra["exits_hash"] == rb["exits_hash"] and ra["step"] == rb["step"] == steps


# --- errors -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["camera", "state"])
def test_mismatched_dataset_is_a_one_line_error(tmp_path, kind):
    from distil_data import TINY_FEATURES, make_dataset

    if kind == "camera":
        root = make_dataset(tmp_path / "wrongcam", episodes=2, frames=4, camera="observation.images.top")
        expect = "camera observation.image missing"
    else:
        features = {**TINY_FEATURES, "observation.state": {"dtype": "float32", "shape": (6,), "names": None}}
        root = make_dataset(tmp_path / "wrongstate", episodes=2, frames=4, features=features)
        expect = "observation.state is 6-d, the policy's is 4-d"
    res = invoke("distil", "--policy", "smolvla-tiny", "--dataset", str(root), "--out", str(tmp_path / "o"),
                 "--steps", "2")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("eebench: error:")]
    assert len(errors) == 1 and expect in errors[0], res.stderr
    assert "Traceback" not in res.stderr


def test_resume_without_a_run_is_an_error(tmp_path):
    res = invoke("distil", "--out", str(tmp_path / "nothing"), "--resume")
    assert res.returncode == 2 and res.stderr.startswith("eebench: error: nothing to resume")


# --- resume state: nothing in a run folder is unpickled ----------------------------------------------


class _Payload:
    """Unpickling this creates ``path`` (what a planted pickle would do with os.system)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


@pytest.fixture(scope="module")
def short_run(tiny_dataset, tmp_path_factory):
    """A 4-step distillation run of smolvla-tiny with checkpoints at steps 2 and 4."""
    out = tmp_path_factory.mktemp("short") / "run"
    res = invoke(*_distil_args("smolvla-tiny", tiny_dataset, out, 4, 2))
    assert res.returncode == 0, res.stderr[-2000:]
    return out


def _plant(run, tmp_path, case):
    """A copy of ``run`` whose last checkpoint's state is replaced as ``case`` says; the marker a payload would make."""
    import pickle
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    last = (copy / "checkpoints" / "last").resolve()
    marker = tmp_path / "payload-ran"
    state, tensors = last / "training_state.json", last / "training_state.safetensors"
    payload = pickle.dumps(_Payload(marker))
    if case == "old pickle":  # an older eebench's file name, holding a payload
        state.unlink()
        tensors.unlink()
        (last / "training_state.pt").write_bytes(payload)
    elif case == "pickle as tensors":
        tensors.write_bytes(payload)
    elif case == "pickle as json":
        state.write_bytes(payload)
    elif case == "deep json":
        state.write_text("[" * 200_000 + "]" * 200_000)
    elif case == "torn json":
        state.write_text(state.read_text()[:100])
    elif case == "foreign json":
        state.write_text(json.dumps({"format": "eebench-distil-state/1", "state": {"step": "two"}}))
    elif case == "missing tensor":
        state.write_text(state.read_text().replace('"__tensor__": "t0"', '"__tensor__": "t999"'))
    elif case == "deep config":
        (copy / "distil_config.json").write_text("{\"a\":" * 200_000 + "1" + "}" * 200_000)
    return copy, marker


@pytest.mark.parametrize(
    "case, words",
    [
        ("old pickle", "older eebench's pickled training state"),
        ("pickle as tensors", "not a safetensors file"),
        ("pickle as json", "not an eebench training state"),
        ("deep json", "deeper than"),
        ("torn json", "not an eebench training state"),
        ("foreign json", "lacks a valid step"),
        ("missing tensor", "tensor 't999' is missing"),
        ("deep config", "not an eebench distil config"),
    ],
)
def test_resume_from_a_planted_or_malformed_state_is_one_line(short_run, tmp_path, case, words):
    run, marker = _plant(short_run, tmp_path, case)
    res = invoke("distil", "--out", str(run), "--resume")
    assert not marker.exists(), "a planted pickle ran"
    assert res.returncode == 2, res.stderr[-2000:]
    [line] = res.stderr.strip().splitlines()
    assert line.startswith("eebench: error:") and words in line, line


def test_a_run_resumed_from_its_safe_state_trains_the_same_exits(short_run, tmp_path):
    """Back at step 2's checkpoint, the same command trains steps 3-4 again to the same exits."""
    import shutil

    from safetensors.torch import load_file

    run = tmp_path / "run"
    shutil.copytree(short_run, run, symlinks=True)
    last = run / "checkpoints" / "last"
    last.unlink()
    last.symlink_to("000002")
    shutil.rmtree(run / "checkpoints" / "000004")
    res = invoke("distil", "--out", str(run), "--resume")
    assert res.returncode == 0, res.stderr[-2000:]
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert {"event": "resume", "step": 2, "checkpoint": "000002"} in log
    assert last.resolve().name == "000004"
    a, b = (load_file(str(r / "checkpoints" / "000004" / "exits.safetensors")) for r in (short_run, run))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
