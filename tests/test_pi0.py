"""pi0 (lerobot's PI0Policy) through the family seam: exactness, K/V synthesis, exits, checkpoints, CLI."""

from __future__ import annotations

import inspect
import json

import pytest
import torch
from helpers import invoke as _cli

from eebench.budget import Budget
from eebench.policies.exited import ExitedPolicy


@pytest.fixture(scope="module")
def pi0():
    """ExitedPolicy over pi0-tiny (6 + 6 layers) with fresh exits at 2 and 4."""
    return ExitedPolicy.load("pi0-tiny")


@pytest.fixture
def batch(pi0):
    return pi0.sample_batch(batch_size=2, lang_tokens=10, seed=1)  # 10 of 24 prompt tokens valid


@pytest.fixture
def noise(pi0):
    return torch.randn(pi0.noise_shape(2), generator=torch.Generator().manual_seed(3))


def test_lerobot_internals_we_compose_are_still_there():
    from lerobot.policies.pi0 import modeling_pi0, processor_pi0

    for name in (
        "get_gemma_config",
        "GemmaConfig",
        "PaliGemmaForConditionalGenerationWithPiGemma",
        "PiGemmaForCausalLM",
    ):
        assert hasattr(modeling_pi0, name)
    assert hasattr(processor_pi0, "TokenizerProcessorStep")
    assert list(inspect.signature(modeling_pi0.PI0Pytorch.denoise_step).parameters)[1] == "state"
    assert "state_proj" in inspect.getsource(modeling_pi0.PI0Pytorch.embed_suffix)


def test_tiny_keeps_the_real_structure(pi0):
    model = pi0.policy.model
    expert = model.paligemma_with_expert.gemma_expert.model
    assert (pi0.backbone_depth, pi0.expert_depth) == (6, 6)
    assert expert.layers[0].input_layernorm.dense is None and expert.norm.dense is None  # no adaRMS in pi0
    assert model.state_proj.out_features == expert.config.hidden_size  # the state is a suffix token
    assert sum(p.numel() for p in pi0.policy.parameters()) < 1_000_000


def test_full_budget_is_bit_exact(pi0, batch, noise):
    stock = pi0.policy.predict_action_chunk(dict(batch), noise=noise.clone())
    assert pi0.full_budget == Budget(6, 6, 10)
    assert torch.equal(stock, pi0.predict_action_chunk(dict(batch), pi0.full_budget, noise=noise.clone()))
    fewer = pi0.policy.predict_action_chunk(dict(batch), noise=noise.clone(), num_steps=3)
    assert torch.equal(fewer, pi0.predict_action_chunk(dict(batch), Budget(6, 6, 3), noise=noise.clone()))


def test_kv_synthesis_equals_the_layers_own_kv(pi0, batch):
    adapter = pi0.adapter
    prefix = adapter.batch_prefix(dict(batch))
    assert not prefix.pad_masks.all() and prefix.state is not None
    for layer in range(1, pi0.backbone_depth + 1):
        k_syn, v_syn = adapter.synthesise_kv(layer, prefix.embs, prefix.position_ids)
        k_ref, v_ref = adapter.layer_kv(layer, prefix.embs, prefix.position_ids, prefix.pad_masks)
        assert k_syn.shape == k_ref.shape == (2, prefix.embs.shape[1], 1, 16)
        assert (k_syn - k_ref).abs().max().item() <= 1e-6 and (v_syn - v_ref).abs().max().item() <= 1e-6


def test_every_budget_runs_and_exits_matter(pi0, batch, noise):
    full = pi0.predict_action_chunk(dict(batch), noise=noise.clone())
    for budget in pi0.budgets("grid", steps=(2, 10)):
        actions = pi0.predict_action_chunk(dict(batch), budget, noise=noise.clone())
        assert actions.shape == (2, 10, 7) and torch.isfinite(actions).all(), budget
        if budget.D == 10 and (budget.V, budget.A) != (6, 6):
            assert not torch.equal(actions, full), budget
    ours = pi0.predict_action_chunk(dict(batch), Budget(2, 6, 3), noise=noise.clone())
    for mode in ("no-kv-synthesis", "truncate"):
        other = pi0.predict_action_chunk(dict(batch), Budget(2, 6, 3), noise=noise.clone(), mode=mode)
        assert torch.isfinite(other).all() and not torch.equal(ours, other)


def test_distil_forward_gradients_reach_only_the_exits(pi0, batch):
    ep = ExitedPolicy.load("pi0-tiny")
    gen = torch.Generator().manual_seed(0)
    shape = ep.noise_shape(2)
    noise, actions = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)
    out = ep.adapter.distil_forward(dict(batch), ep.exits, noise, torch.tensor([0.3, 0.8]), actions)
    assert out.v_teacher.shape == shape and sorted(out.v_vlm) == sorted(out.v_expert) == [2, 4]
    # the teacher is lerobot's own denoise_step at tau on the full prefix cache
    loss = sum(((v - out.v_teacher) ** 2).mean() for v in [*out.v_vlm.values(), *out.v_expert.values()])
    loss.backward()
    assert all(p.grad is None for p in ep.policy.parameters())
    assert all(any(p.grad is not None and p.grad.abs().sum() > 0 for p in block.parameters())
               for block in [*ep.exits.vlm.values(), *ep.exits.expert.values()])


def test_checkpoint_round_trip_and_verify_through_the_cli(pi0, batch, noise, tmp_path):
    from eebench.policies.load import load_policy, save_checkpoint

    save_checkpoint(pi0.loaded, tmp_path / "ckpt")
    loaded = load_policy(str(tmp_path / "ckpt"))
    assert loaded.family == "pi0" and loaded.weights_hash() == pi0.loaded.weights_hash()
    ep = ExitedPolicy(loaded, vlm_exits=[2], expert_exits=[4])
    assert torch.equal(ep.predict_action_chunk(dict(batch), noise=noise.clone()),
                       pi0.policy.predict_action_chunk(dict(batch), noise=noise.clone()))
    result = _cli("verify", "--policy", tmp_path / "ckpt", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["passed"] and report["full_budget_max_abs_diff"] == 0.0 and report["family"] == "pi0"
    assert report["tensors_loaded"][0] == report["tensors_loaded"][1] == len(loaded.policy.state_dict())
    assert len(report["budgets"]) == 4 * 4  # default exits of a 6-layer checkpoint: 2, 3, 4 (+ full depth)


def test_info_at_real_geometry_counts_every_exit():
    result = _cli("info", "--policy", "pi0-libero", "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["backbone_depth"] == info["expert_depth"] == 18
    assert info["vlm_exits"] == info["expert_exits"] == [6, 9, 12, 14, 16]
    # a VLM exit is one gemma_2b layer (110.1 M, as pi0.5's); an expert exit one gemma_300m layer
    # without adaRMS: q/o 2 x 1024 x 2048, k/v 2 x 1024 x 256, GeGLU 3 x 1024 x 4096, 2 norms = 17.30 M
    expert_layer = 2 * 1024 * 2048 + 2 * 1024 * 256 + 3 * 1024 * 4096 + 2 * 1024
    assert all(abs(n - 110.1e6) <= 0.2e6 for n in info["params"]["vlm_exits"].values())
    assert all(n == expert_layer for n in info["params"]["expert_exits"].values())
    assert abs(info["params"]["base"] - 4.028e9) < 0.001e9  # lerobot's PI0Policy at gemma_2b + gemma_300m


@pytest.mark.slow
def test_real_geometry_profile_on_meta_agrees_with_the_formula():
    result = _cli("profile", "--policy", "pi0-libero", "--device", "meta", "--vad", "6,16,2", "--json")
    assert result.returncode == 0, result.stderr
    try:  # one JSON document (a list or {"records": [...]}) or, in older CLIs, one record per line
        records = json.loads(result.stdout)
    except json.JSONDecodeError:
        records = [json.loads(line) for line in result.stdout.splitlines() if line.strip()]
    records = records if isinstance(records, list) else records.get("records", [records])
    assert records
    for record in records:
        assert record["gflops_full"] > 2000  # the real geometry's complete count (6,16,2: 2301.0 GFLOPs)
        assert abs(record["gflops_analytic"] / record["gflops_full"] - 1) < 0.01
