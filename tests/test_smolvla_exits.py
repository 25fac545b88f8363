"""The exit-enabled SmolVLA against stock lerobot: exactness, K/V synthesis, exits, checkpoints."""

from __future__ import annotations

import inspect

import pytest
import torch

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.policies.exited import ExitedPolicy


def test_lerobot_internals_we_compose_are_still_there():
    """eebench composes these lerobot 0.6.1 internals; an upgrade that moves them must fail here."""
    import importlib.metadata

    from lerobot.policies.common.flow_matching import euler_integrate
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching
    from lerobot.policies.smolvla.smolvlm_with_expert import SmolVLMWithExpertModel

    assert importlib.metadata.version("lerobot") == "0.6.1"
    assert list(inspect.signature(SmolVLMWithExpertModel.forward_attn_layer).parameters)[1:] == [
        "model_layers", "inputs_embeds", "layer_idx", "position_ids", "attention_mask", "batch_size",
        "head_dim", "use_cache", "past_key_values",
    ]
    forward_src = inspect.getsource(SmolVLMWithExpertModel.forward)
    assert "num_layers = self.num_vlm_layers" in forward_src and "models[i].norm(hidden_states)" in forward_src
    for name in ("embed_prefix", "denoise_step", "sample_noise", "sample_actions"):
        assert hasattr(VLAFlowMatching, name)
    assert {"denoise_fn", "noise", "num_steps"} <= set(inspect.signature(euler_integrate).parameters)


def test_full_budget_is_bit_exact(tiny, tiny_batch, tiny_noise):
    stock = tiny.policy.predict_action_chunk(dict(tiny_batch), noise=tiny_noise.clone())
    ours = tiny.predict_action_chunk(dict(tiny_batch), tiny.full_budget, noise=tiny_noise.clone())
    assert torch.equal(stock, ours)


def test_full_depth_with_fewer_steps_equals_stock_with_that_many_steps(tiny, tiny_batch, tiny_noise):
    ours = tiny.predict_action_chunk(dict(tiny_batch), Budget(8, 8, 3), noise=tiny_noise.clone())
    config = tiny.policy.config
    saved = config.num_steps
    config.num_steps = 3
    try:
        stock = tiny.policy.predict_action_chunk(dict(tiny_batch), noise=tiny_noise.clone())
    finally:
        config.num_steps = saved
    assert torch.equal(stock, ours)


def test_budgets_leave_the_policy_unchanged(tiny, tiny_batch, tiny_noise):
    vwe = tiny.policy.model.vlm_with_expert
    before = (
        tiny.policy.config.num_steps,
        vwe.num_vlm_layers,
        vwe.num_expert_layers,
        len(vwe.lm_expert.norm._forward_pre_hooks),
    )
    tiny.predict_action_chunk(dict(tiny_batch), Budget(2, 6, 1), noise=tiny_noise.clone())
    with pytest.raises(RuntimeError):
        with tiny.use_budget(Budget(4, 4, 2)):
            raise RuntimeError("interrupted mid-budget")
    after = (
        tiny.policy.config.num_steps,
        vwe.num_vlm_layers,
        vwe.num_expert_layers,
        len(vwe.lm_expert.norm._forward_pre_hooks),
    )
    assert before == after
    assert "sample_actions" not in tiny.policy.model.__dict__
    stock = tiny.policy.predict_action_chunk(dict(tiny_batch), noise=tiny_noise.clone())
    assert torch.equal(stock, tiny.predict_action_chunk(dict(tiny_batch), noise=tiny_noise.clone()))


def test_run_block_reproduces_lerobots_layer_loop(tiny, tiny_batch):
    """The block used for exits is lerobot's layer computation: stacking it gives lerobot's P_N."""
    adapter = tiny.adapter
    prefix = adapter.batch_prefix(dict(tiny_batch))
    embs, att_2d, pos = prefix.embs, prefix.attention, prefix.position_ids
    captured = {}
    handle = adapter.text.norm.register_forward_pre_hook(lambda m, args: captured.setdefault("p_n", args[0]))
    try:
        adapter.vwe.forward(attention_mask=att_2d, position_ids=pos, past_key_values=None,
                            inputs_embeds=[embs, None], use_cache=True)
    finally:
        handle.remove()
    h = embs
    for layer in adapter.text.layers:
        h = adapter.run_block(layer, 0, h, pos, att_2d)
    assert torch.equal(h, captured["p_n"])


def test_kv_synthesis_equals_the_skipped_layers_own_projection(tiny, tiny_batch):
    adapter = tiny.adapter
    prefix = adapter.batch_prefix(dict(tiny_batch))
    embs, pad, pos = prefix.embs, prefix.pad_masks, prefix.position_ids
    for v in tiny.vlm_exits:
        # the state synthesis actually propagates: the VLM exit's output at depth v
        state = adapter.vlm_exit_forward(tiny.exits.vlm_exit(v), embs, prefix)
        for layer in range(v + 1, tiny.backbone_depth + 1):
            k_syn, v_syn = adapter.synthesise_kv(layer, state, pos)
            k_ref, v_ref = adapter.layer_kv(layer, state, pos, pad)
            assert (k_syn - k_ref).abs().max() <= 1e-6
            assert (v_syn - v_ref).abs().max() <= 1e-6


def test_synthesised_cache_matches_running_the_first_skipped_layer(tiny, tiny_batch):
    """Layer V+1's K/V: synthesis and the 'w/o' ablation (running layer V+1 on the exit output) agree."""
    from eebench.policies.adapter import RunOptions

    adapter = tiny.adapter
    prefix = adapter.batch_prefix(dict(tiny_batch))
    budget = Budget(4, 8, 1)
    with_syn = adapter.prefix_pass(budget, tiny.exits, RunOptions(kv_synthesis=True), prefix)
    without = adapter.prefix_pass(budget, tiny.exits, RunOptions(kv_synthesis=False), prefix)
    assert len(with_syn.layers) == len(without.layers) == 8
    for index in range(4):  # real layers 1..V: identical
        assert torch.equal(with_syn.layers[index].keys, without.layers[index].keys)
    assert (with_syn.layers[4].keys - without.layers[4].keys).abs().max() <= 1e-6
    assert (with_syn.layers[4].values - without.layers[4].values).abs().max() <= 1e-6
    # deeper layers differ: 'w/o' feeds them the outputs of the layers it ran
    assert not torch.allclose(with_syn.layers[7].keys, without.layers[7].keys)


def test_every_budget_runs_and_exits_change_the_output(tiny, tiny_batch, tiny_noise):
    full = tiny.predict_action_chunk(dict(tiny_batch), noise=tiny_noise.clone())
    for budget in tiny.budgets("grid", steps=(1, 2)):
        actions = tiny.predict_action_chunk(dict(tiny_batch), budget, noise=tiny_noise.clone())
        assert actions.shape == full.shape and torch.isfinite(actions).all()
        if budget.A < 8 or budget.V < budget.A or budget.D != 10:
            assert not torch.equal(actions, full), budget


def test_exit_blocks_copy_the_layer_at_their_depth(tiny):
    adapter = tiny.adapter
    for v in tiny.vlm_exits:
        exit_state = tiny.exits.vlm_exit(v).state_dict()
        layer_state = adapter.text.layers[v - 1].state_dict()
        assert exit_state.keys() == layer_state.keys()
        assert all(torch.equal(exit_state[k], layer_state[k]) for k in exit_state)
    for a in tiny.expert_exits:  # depths 2, 4, 6 are cross-attention layers (0-based 1, 3, 5)
        index = a - 1
        assert adapter.is_cross_layer(index)
        block, layer, source = tiny.exits.expert_exit(a), adapter.expert.layers[index], adapter.expert.layers[index - 1]
        assert torch.equal(block.self_attn.q_proj.weight, layer.self_attn.q_proj.weight)
        assert torch.equal(block.mlp.up_proj.weight, layer.mlp.up_proj.weight)
        assert torch.equal(block.self_attn.k_proj.weight, source.self_attn.k_proj.weight)
        assert block.self_attn.k_proj.in_features == adapter.vwe.expert_hidden_size


def test_only_exit_parameters_are_trainable(tiny):
    assert not any(p.requires_grad for p in tiny.policy.parameters())
    trainable = tiny.trainable_parameters()
    assert trainable and sum(p.numel() for p in trainable) == tiny.parameter_counts()["added"]
    policy_ids = {id(p) for p in tiny.policy.parameters()}
    assert not any(id(p) in policy_ids for p in trainable)


def test_exits_round_trip_through_their_checkpoint(tiny, tiny_batch, tiny_noise, tmp_path):
    trained = ExitedPolicy(tiny.loaded)
    with torch.no_grad():
        for p in trained.exits.parameters():
            p.add_(0.01 * torch.randn_like(p))
    trained.save_exits(tmp_path / "exits")
    assert sorted(f.name for f in (tmp_path / "exits").iterdir()) == ["exits.json", "exits.safetensors"]
    restored = ExitedPolicy(tiny.loaded)
    restored.load_exits(tmp_path / "exits")
    assert restored.exits_id() == "exits:" + trained.exits.content_hash()
    for budget in [Budget(2, 8, 2), Budget(8, 4, 2), Budget(4, 6, 2)]:
        a = trained.predict_action_chunk(dict(tiny_batch), budget, noise=tiny_noise.clone())
        b = restored.predict_action_chunk(dict(tiny_batch), budget, noise=tiny_noise.clone())
        assert torch.equal(a, b)
    meta = ExitedPolicy.load("smolvla-tiny", exits=tmp_path / "exits")
    assert meta.vlm_exits == [2, 4, 6]


def test_exits_refuse_another_base_policy(tiny, tmp_path):
    from dataclasses import replace

    from eebench.policies.load import build_preset
    from eebench.policies.presets import get_preset

    tiny.save_exits(tmp_path / "exits")
    other_weights = ExitedPolicy(build_preset(replace(get_preset("smolvla-tiny"), seed=1)))
    with pytest.raises(EEBenchError, match="weights") as err:
        other_weights.load_exits(tmp_path / "exits")
    assert "\n" not in str(err.value)
    other_arch = ExitedPolicy.load("smolvla-libero", meta=True, vlm_exits=[2, 4, 6], expert_exits=[2, 4, 6])
    with pytest.raises(EEBenchError, match="architecture differs"):
        other_arch.load_exits(tmp_path / "exits")


def test_impossible_exit_depths_are_refused(tiny):
    with pytest.raises(EEBenchError, match=r"exits go at depths 1..7 of 8"):
        ExitedPolicy(tiny.loaded, vlm_exits=[8])
    with pytest.raises(EEBenchError, match="impossible budget"):
        tiny.budget("3,8,10")


def test_paper_parameter_counts_for_smolvla_libero():
    """The paper: 9.8 M per VLM exit, 3.1 M per expert exit, 605 M frozen (SmolVLA/LIBERO)."""
    ep = ExitedPolicy.load("smolvla-libero", meta=True)
    counts = ep.parameter_counts()
    assert abs(counts["base"] / 1e6 - 605) < 1
    assert all(abs(n / 1e6 - 9.8) < 0.1 for n in counts["vlm_exits"].values())
    assert all(abs(n / 1e6 - 3.1) < 0.1 for n in counts["expert_exits"].values())
