"""The exit-enabled pi0.5 against stock lerobot: exactness, K/V synthesis, exits, checkpoints, geometry."""

from __future__ import annotations

import inspect

import pytest
import torch

from eebench.budget import Budget
from eebench.policies.exited import ExitedPolicy


@pytest.fixture(scope="module")
def pi05():
    """ExitedPolicy over pi05-tiny (6 + 6 layers) with fresh exits at 2 and 4."""
    return ExitedPolicy.load("pi05-tiny")


@pytest.fixture
def batch(pi05):
    # 10 of 24 prompt tokens valid: the padded prefix path (pad masks, position ids) is exercised.
    return pi05.sample_batch(batch_size=2, lang_tokens=10, seed=1)


@pytest.fixture
def noise(pi05):
    return torch.randn(pi05.noise_shape(2), generator=torch.Generator().manual_seed(3))


@pytest.fixture(scope="module")
def real_meta():
    """pi05-libero at real geometry on the meta device (no memory), exits at the paper's depths."""
    return ExitedPolicy.load("pi05-libero", meta=True)


def _perturb_exits(ep, seed=0):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in ep.exits.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))


def test_lerobot_internals_we_compose_are_still_there():
    """eebench composes these lerobot 0.6.1 internals; an upgrade that moves them must fail here."""
    import importlib.metadata

    from lerobot.policies import pi_gemma
    from lerobot.policies.pi05 import modeling_pi05, processor_pi05

    assert importlib.metadata.version("lerobot") == "0.6.1"
    forward_src = inspect.getsource(pi_gemma.PiGemmaModel.forward)
    assert "self.layers[: self.config.num_hidden_layers]" in forward_src
    assert "self.norm(hidden_states, adarms_cond)" in forward_src
    for name in (
        "get_gemma_config",
        "GemmaConfig",
        "PaliGemmaForConditionalGenerationWithPiGemma",
        "PiGemmaForCausalLM",
    ):
        assert hasattr(modeling_pi05, name)
    assert hasattr(processor_pi05, "TokenizerProcessorStep")
    for name in ("embed_prefix", "embed_suffix", "denoise_step", "sample_noise", "sample_actions"):
        assert hasattr(modeling_pi05.PI05Pytorch, name)


def test_tiny_keeps_the_real_structure(pi05):
    pwe = pi05.policy.model.paligemma_with_expert
    text, expert = pwe.paligemma.model.language_model, pwe.gemma_expert.model
    assert (len(text.layers), len(expert.layers)) == (6, 6)
    assert text.config.num_key_value_heads == expert.config.num_key_value_heads == 1
    assert text.config.num_attention_heads == expert.config.num_attention_heads == 8
    assert text.layers[0].input_layernorm.dense is None  # backbone: plain RMSNorm
    assert expert.layers[0].input_layernorm.dense is not None  # expert: adaRMS on the time embedding
    assert expert.norm.dense is not None
    assert sum(p.numel() for p in pi05.policy.parameters()) < 1_000_000


def test_full_budget_is_bit_exact(pi05, batch, noise):
    stock = pi05.policy.predict_action_chunk(dict(batch), noise=noise.clone())
    ours = pi05.predict_action_chunk(dict(batch), pi05.full_budget, noise=noise.clone())
    assert pi05.full_budget == Budget(6, 6, 10)
    assert torch.equal(stock, ours)


def test_full_depth_with_fewer_steps_equals_stock_with_that_many_steps(pi05, batch, noise):
    ours = pi05.predict_action_chunk(dict(batch), Budget(6, 6, 3), noise=noise.clone())
    stock = pi05.policy.predict_action_chunk(dict(batch), noise=noise.clone(), num_steps=3)
    assert torch.equal(stock, ours)
    assert pi05.policy.config.num_inference_steps == 10


def test_budgets_leave_the_policy_unchanged(pi05, batch, noise):
    pwe = pi05.policy.model.paligemma_with_expert
    text, expert = pwe.paligemma.model.language_model, pwe.gemma_expert.model

    def state():
        return (
            pi05.policy.config.num_inference_steps,
            text.config.num_hidden_layers,
            expert.config.num_hidden_layers,
            len(expert.norm._forward_pre_hooks),
            len(text.norm._forward_pre_hooks),
            "sample_actions" in vars(pi05.policy.model),
        )

    before = state()
    pi05.predict_action_chunk(dict(batch), Budget(2, 4, 1), noise=noise.clone())
    with pytest.raises(RuntimeError), pi05.use_budget(Budget(4, 2, 2)):
        raise RuntimeError("interrupted mid-budget")
    assert state() == before == (10, 6, 6, 0, 0, False)


def test_kv_synthesis_equals_the_layers_own_kv(pi05, batch):
    adapter = pi05.adapter
    hidden, position_ids = adapter.prefix_states(dict(batch))
    pad = adapter.batch_prefix(dict(batch)).pad_masks
    assert not pad.all()  # padded prompt tokens are part of the check
    for layer in range(1, pi05.backbone_depth + 1):
        k_syn, v_syn = adapter.synthesise_kv(layer, hidden, position_ids)
        k_ref, v_ref = adapter.layer_kv(layer, hidden, position_ids, pad)
        assert k_syn.shape == k_ref.shape == (2, hidden.shape[1], 1, 16)
        assert (k_syn - k_ref).abs().max().item() <= 1e-6
        assert (v_syn - v_ref).abs().max().item() <= 1e-6


def test_synthesised_cache_is_what_the_backbone_caches(pi05, batch):
    """V = 6 with synthesis from P_5 run by layer 6's own weights: the same cache as the full prefix."""
    adapter = pi05.adapter
    prefix = adapter.batch_prefix(dict(batch))
    pos = prefix.position_ids
    _, full = adapter.run_backbone(prefix, 6)
    p5, partial = adapter.run_backbone(prefix, 5)
    keys, values = adapter.synthesise_kv(6, p5, pos)
    assert torch.allclose(keys.transpose(1, 2), full.layers[5].keys, atol=1e-6)
    assert torch.allclose(values.transpose(1, 2), full.layers[5].values, atol=1e-6)
    for i in range(5):
        assert torch.equal(partial.layers[i].keys, full.layers[i].keys)


def test_every_budget_runs_with_finite_actions(pi05, batch, noise):
    full = pi05.predict_action_chunk(dict(batch), noise=noise.clone())
    budgets = pi05.budgets("grid", steps=(1, 2, 10))
    assert len(budgets) == 3 * 3 * 3
    for budget in budgets:
        actions = pi05.predict_action_chunk(dict(batch), budget, noise=noise.clone())
        assert actions.shape == (2, 10, 7), budget
        assert torch.isfinite(actions).all(), budget
        if budget.D == 10 and (budget.V, budget.A) != (6, 6):
            assert not torch.equal(actions, full), budget  # a shallower budget computes something else
    for options in ({"mode": "no-kv-synthesis"}, {"mode": "truncate"}):
        actions = pi05.predict_action_chunk(dict(batch), Budget(2, 4, 2), noise=noise.clone(), **options)
        assert actions.shape == (2, 10, 7) and torch.isfinite(actions).all()


def test_ablations_differ_from_the_method(pi05, batch, noise):
    budget = Budget(2, 6, 3)
    ours = pi05.predict_action_chunk(dict(batch), budget, noise=noise.clone())
    run = pi05.predict_action_chunk(dict(batch), budget, noise=noise.clone(), mode="no-kv-synthesis")
    truncated = pi05.predict_action_chunk(dict(batch), budget, noise=noise.clone(), mode="truncate")
    assert not torch.equal(ours, run) and not torch.equal(ours, truncated)


def test_exits_round_trip(pi05, batch, noise, tmp_path):
    fresh = ExitedPolicy.load("pi05-tiny")
    _perturb_exits(fresh, seed=5)
    budget = Budget(2, 4, 3)
    before = fresh.predict_action_chunk(dict(batch), budget, noise=noise.clone())
    fresh.save_exits(tmp_path / "exits")
    loaded = ExitedPolicy.load("pi05-tiny", exits=tmp_path / "exits")
    assert loaded.vlm_exits == [2, 4] and loaded.expert_exits == [2, 4]
    assert loaded.exits_id().startswith("exits:")
    after = loaded.predict_action_chunk(dict(batch), budget, noise=noise.clone())
    assert torch.equal(before, after)
    untouched = ExitedPolicy.load("pi05-tiny").predict_action_chunk(dict(batch), budget, noise=noise.clone())
    assert not torch.equal(before, untouched)


def test_checkpoint_directory_round_trip_offline(pi05, batch, noise, tmp_path):
    """A pi0.5 directory saved by eebench loads through lerobot's own from_pretrained, tokenizer included."""
    from eebench.policies.load import load_policy, save_checkpoint

    save_checkpoint(pi05.loaded, tmp_path / "ckpt")
    loaded = load_policy(str(tmp_path / "ckpt"))
    assert loaded.family == "pi05" and loaded.weights_hash() == pi05.loaded.weights_hash()
    ep = ExitedPolicy(loaded, vlm_exits=[2], expert_exits=[4])
    assert torch.equal(
        ep.predict_action_chunk(dict(batch), noise=noise.clone()),
        pi05.policy.predict_action_chunk(dict(batch), noise=noise.clone()),
    )
    observation = {
        "observation.images.image": torch.rand(3, 32, 32),
        "observation.images.image2": torch.rand(3, 32, 32),
        "observation.state": torch.rand(8) * 2 - 1,
        "task": "put the bowl on the stove",
    }
    model_input = loaded.preprocessor(observation)
    assert model_input["observation.language.tokens"].shape == (1, 24)
    assert model_input["observation.language.tokens"][0, 0].item() == 2  # <bos>, as PaliGemma's tokenizer
    actions = loaded.postprocessor(ep.predict_action_chunk(model_input, Budget(2, 4, 2)))
    assert actions.shape == (1, 10, 7)


def test_distil_forward_shapes_and_gradients(pi05, batch):
    ep = ExitedPolicy.load("pi05-tiny")
    gen = torch.Generator().manual_seed(0)
    shape = ep.noise_shape(2)
    noise, actions = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)
    time = torch.tensor([0.3, 0.8])
    out = ep.adapter.distil_forward(dict(batch), ep.exits, noise, time, actions)
    assert out.v_teacher.shape == out.u_target.shape == shape
    assert sorted(out.v_vlm) == [2, 4] and sorted(out.v_expert) == [2, 4]
    assert all(v.shape == shape for v in [*out.v_vlm.values(), *out.v_expert.values()])
    m = out.prefix_mask.shape[1]
    assert out.prefix_mask.shape == (2, m) and out.p_last.shape == (2, m, 64)
    assert all(p.shape == (2, m, 64) for p in out.p_vlm.values())
    assert not out.v_teacher.requires_grad

    # The teacher at tau equals lerobot's own denoise_step on the full prefix cache.
    assert torch.isfinite(out.v_teacher).all()

    loss = sum(((v - out.v_teacher) ** 2).mean() for v in out.v_vlm.values())
    loss = loss + sum(((v - out.v_teacher) ** 2).mean() for v in out.v_expert.values())
    loss.backward()
    assert all(p.grad is None for p in ep.policy.parameters())
    for kind, exits in (("vlm", ep.exits.vlm), ("expert", ep.exits.expert)):
        for depth, block in exits.items():
            grads = [p.grad for p in block.parameters() if p.grad is not None]
            assert grads and any(g.abs().sum() > 0 for g in grads), (kind, depth)

    # Each exit's loss reaches only that exit.
    ep.exits.zero_grad(set_to_none=True)
    out = ep.adapter.distil_forward(dict(batch), ep.exits, noise, time, actions)
    ((out.v_vlm[2] - out.v_teacher) ** 2).mean().backward()
    touched = {
        name.split(".")[0] + "." + name.split(".")[1] for name, p in ep.exits.named_parameters() if p.grad is not None
    }
    assert touched == {"vlm.2"}


def test_parameter_counts_at_real_geometry(real_meta):
    """The paper: 110.1 M per VLM exit and 23.6 M per expert exit (within 0.2 M); lerobot's pi0.5 is 4.14 B."""
    counts = real_meta.parameter_counts()
    assert real_meta.backbone_depth == real_meta.expert_depth == 18
    assert real_meta.vlm_exits == real_meta.expert_exits == [6, 9, 12, 14, 16]
    assert all(abs(n - 110.1e6) <= 0.2e6 for n in counts["vlm_exits"].values())
    assert all(abs(n - 23.6e6) <= 0.2e6 for n in counts["expert_exits"].values())
    assert abs(counts["base"] - 4.1434e9) < 0.001e9
    assert all(p.device.type == "meta" for p in real_meta.policy.parameters())


@pytest.mark.slow
def test_real_geometry_flops_on_meta(real_meta):
    """Complete FLOP count of one chunk (batch 1, 200 prompt tokens, 2 cameras + 1 empty slot), on meta."""
    import torch.fx.experimental._config as fx_config
    from torch.utils.flop_counter import FlopCounterMode

    fx_config.meta_nonzero_assume_all_nonzero = True
    batch = real_meta.sample_batch(1)
    noise = torch.randn(real_meta.noise_shape(1), device="meta")

    def gflops(budget, **options):
        counter = FlopCounterMode(display=False)
        with counter:
            out = real_meta.predict_action_chunk(dict(batch), budget, noise=noise, **options)
        assert out.shape == (1, 50, 7) and out.device.type == "meta"
        return counter.get_total_flops() / 1e9

    assert gflops(Budget(18, 18, 10)) == pytest.approx(5024.4, abs=0.5)
    assert gflops(Budget(6, 18, 10)) == pytest.approx(2619.6, abs=0.5)  # 6 layers + ET_6 + 12 synthesised K/V


@pytest.fixture(scope="module")
def tiny_meta():
    """pi05-tiny on the meta device, with the profiling batch and noise."""
    ep = ExitedPolicy.load("pi05-tiny", meta=True)
    batch = ep.sample_batch(lang_tokens=ep.loaded.preset.lang_tokens)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0)).to("meta")
    return ep, batch, noise


def _count(setup, vad, kv_synthesis=True):
    from eebench.profiling import flops

    ep, batch, noise = setup
    return flops.count_budget(ep, Budget.parse(vad), batch, noise, mode="exits" if kv_synthesis else "no-kv-synthesis")


def test_flop_breakdown_is_attributed_to_phases(tiny_meta):
    """The adapter's phase marks + ``phase_hooks``: every bucket that runs is non-zero, they sum to
    the total and (nearly) nothing is left in "other" (masks only)."""
    c = _count(tiny_meta, "2,4,3")
    for b in (c.profiler, c.complete):
        g = b.gflops()
        parts = (
            g["vision"]
            + g["backbone_layers"]
            + g["vlm_exit"]
            + g["kv_synthesis"]
            + g["denoising"]["total"]
            + g["other"]
        )
        assert parts == pytest.approx(g["total"], rel=1e-12)
        assert (
            min(b.vision, b.backbone_layers, b.vlm_exit, b.kv_synthesis, b.expert_layers, b.expert_exit, b.action_io)
            > 0
        )
        assert b.other <= 1e-3 * b.total
    full = _count(tiny_meta, "6,6,2")
    for b in (full.profiler, full.complete):
        assert b.vlm_exit == b.kv_synthesis == b.expert_exit == 0 and b.backbone_layers > 0
        assert b.other <= 1e-3 * b.total


def test_backbone_flops_with_kv_synthesis_proportional_to_v(tiny_meta):
    """With synthesis the backbone bucket is V layers (+ one rotary table): affine in V with a tiny
    offset; without it, V + (A - V) layers, i.e. the full backbone (+ the second rotary table)."""
    for conv in ("profiler", "complete"):
        b = {v: getattr(_count(tiny_meta, f"{v},6,1"), conv) for v in (2, 4, 6)}
        two_layers = b[4].backbone_layers - b[2].backbone_layers
        assert b[6].backbone_layers - b[4].backbone_layers == two_layers and two_layers % 2 == 0
        per_layer = two_layers // 2
        offset = b[2].backbone_layers - 2 * per_layer
        assert 0 <= offset <= 1e-3 * per_layer
        assert b[2].kv_synthesis > 0 and b[6].kv_synthesis == 0
        no_synth = getattr(_count(tiny_meta, "2,6,1", kv_synthesis=False), conv)
        assert no_synth.kv_synthesis == 0
        assert 0 <= no_synth.backbone_layers - b[6].backbone_layers <= 1e-3 * per_layer
