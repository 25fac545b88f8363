"""fvcore's convention and per-module view (eebench.profiling.modules), against the complete count and
through ``eebench profile --by-module`` / ``eebench info --by-module``."""

from __future__ import annotations

import json
import sqlite3

import pytest
from helpers import invoke

TEXT = "policy.model.vlm_with_expert.vlm.model.text_model.layers"  # smolvla's backbone layers (0-based)
EXPERT = "policy.model.vlm_with_expert.lm_expert.layers"


@pytest.fixture(scope="module")
def tiny():
    from eebench.policies.exited import ExitedPolicy

    return ExitedPolicy.load("smolvla-tiny", meta=True)


@pytest.fixture(scope="module")
def counts(tiny):
    from eebench.profiling.modules import count_modules

    return {(vad, mode): count_modules(tiny, tiny.budget(vad), mode=mode)
            for vad, mode in (("4,6,3", "exits"), ("8,8,3", "truncate"), ("4,4,3", "truncate"))}


def _children(by_module: dict, name: str) -> list[str]:
    depth = 0 if not name else name.count(".") + 1
    prefix = f"{name}." if name else ""
    return [n for n in by_module if n.startswith(prefix) and n and n.count(".") == depth]


def test_the_module_tree_sums_to_fvcore_total(counts):
    c = counts[("4,6,3", "exits")]
    assert c.total == c.by_module[""] == c.breakdown.total > 0
    own = 0
    for name, flops in c.by_module.items():
        inside = sum(c.by_module[k] for k in _children(c.by_module, name))
        assert flops >= inside, name  # a module holds its children, plus its own glue
        own += flops - inside
    assert own == c.total
    def check(node):  # every shown level sums to its parent, the call's own operators in "call.(own)"
        if node["children"]:
            assert sum(ch["flops"] for ch in node["children"]) == node["flops"], node["module"]
        for ch in node["children"]:
            check(ch)

    tree = c.tree(depth=4)
    assert tree["flops"] == c.total and tree["children"][0]["module"] == "call.(own)"
    check(tree)


def _fvcore_and_complete(ep, budget):
    """fvcore's count of one call at ``budget`` on meta, the call's linear layers, and the complete count
    (``FlopCounterMode``) per module of the same call."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from eebench.profiling.flops import meta_device
    from eebench.profiling.modules import _Call, count_modules

    batch = ep.sample_batch(1, seed=0)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0)).to("meta")
    fv = count_modules(ep, budget, batch, noise)
    module, inputs = _Call(ep, budget, batch, noise, "exits")
    counter = FlopCounterMode(display=False)
    with meta_device(), torch.no_grad(), counter:
        module(*inputs)
    complete = {name.split(".", 1)[1]: sum(ops.values()) for name, ops in counter.get_flop_counts().items()
                if "." in name}
    linears = [n for n, m in module.named_modules() if isinstance(m, torch.nn.Linear) and complete.get(n)]
    return fv, linears, complete


def test_linear_layers_count_half_the_complete_count(tiny):
    """One multiply-add is one FLOP in fvcore's convention and two in the complete count."""
    fv, linears, complete = _fvcore_and_complete(tiny, tiny.budget("4,6,3"))
    assert len(linears) > 50
    for name in linears:
        assert 2 * fv.by_module[name] == complete[name], name


def test_fvcore_leaves_out_work_nothing_reads_on_pi05():
    """torch.jit's trace drops dead code: pi0.5 runs its last backbone layer's attention output and MLP
    over the prefix, which nothing reads; the complete count has them, fvcore's has not. Every other
    linear layer counts exactly half."""
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load("pi05-tiny", meta=True)
    fv, linears, complete = _fvcore_and_complete(ep, ep.full_budget)
    differ = {n for n in linears if 2 * fv.by_module.get(n, 0) != complete[n]}
    last = f"policy.model.paligemma_with_expert.paligemma.model.language_model.layers.{ep.backbone_depth - 1}"
    assert differ == {f"{last}.self_attn.q_proj", f"{last}.self_attn.o_proj", f"{last}.mlp.gate_proj",
                      f"{last}.mlp.up_proj", f"{last}.mlp.down_proj"}
    assert all(fv.by_module.get(n, 0) == 0 for n in differ)
    assert fv.by_module[f"{last}.self_attn.k_proj"] * 2 == complete[f"{last}.self_attn.k_proj"] > 0


def test_a_cut_budget_is_cheaper_in_exactly_the_layers_it_skips(counts):
    full, cut = counts[("8,8,3", "truncate")], counts[("4,4,3", "truncate")]
    skipped = [f"{TEXT}.{i}" for i in range(4, 8)] + [f"{EXPERT}.{i}" for i in range(4, 8)]
    for name in skipped:
        assert full.by_module[name] > 0 and cut.by_module.get(name, 0) == 0 and name not in cut.run, name
        assert cut.role(name) == "not run"
    # lerobot's last backbone layer computes only its K/V (its output is never read): at V=4 that is layer 4
    last = f"{TEXT}.3"
    assert cut.by_module[last] == full.by_module[f"{TEXT}.7"] < full.by_module[last]
    changed = {n for n in full.by_module if full.by_module[n] != cut.by_module.get(n, 0)}
    inside = {n for n in changed if any(n == s or n.startswith(s + ".") for s in [*skipped, last])}
    ancestors = {n for n in changed if any(s.startswith(n + ".") for s in skipped) or n == ""}
    assert changed == inside | ancestors


def test_exit_heads_and_kv_synthesis_are_named(counts):
    c = counts[("4,6,3", "exits")]
    assert c.role("exits.vlm.4") == "VLM exit V=4" and c.role("exits.expert.6") == "expert exit A=6"
    assert c.role("exits.vlm.2") == "not run" and c.by_module.get("exits.vlm.2", 0) == 0
    # layers 5 and 6 (0-based 4, 5) are skipped by V=4 but have their K/V synthesised for A=6
    for i in (4, 5):
        assert c.role(f"{TEXT}.{i}.self_attn.k_proj") == "KV synthesis"
        assert c.role(f"{TEXT}.{i}.self_attn.v_proj") == "KV synthesis"
        assert c.role(f"{TEXT}.{i}.mlp") == "not run"
    assert c.role(f"{TEXT}.6") == "not run"
    assert c.breakdown.kv_synthesis > 0 and c.breakdown.vlm_exit > 0 and c.breakdown.expert_exit > 0


def test_what_fvcore_cannot_count_is_listed(counts):
    c = counts[("4,6,3", "exits")]
    assert c.unsupported.get("aten::scaled_dot_product_attention", 0) >= 1  # SigLIP's attention
    assert "aten::linear" not in c.unsupported and c.by_op["linear"] == c.breakdown.by_op["aten::linear"] > 0


def test_meta_and_cpu_give_the_same_fvcore_count(tiny, counts):
    from eebench.policies.exited import ExitedPolicy
    from eebench.profiling.modules import count_modules

    cpu = ExitedPolicy.load("smolvla-tiny")
    c = count_modules(cpu, cpu.budget("4,6,3"))
    meta = counts[("4,6,3", "exits")]
    assert c.by_module == meta.by_module and c.run == meta.run and c.breakdown.as_dict() == meta.breakdown.as_dict()


def test_profile_by_module_through_the_cli(tmp_path):
    store = tmp_path / "r.sqlite"
    args = ["profile", "--policy", "smolvla-tiny", "--vad", "4,6,3", "--device", "meta", "--results", store]
    out = invoke(*args, "--by-module", "--depth", "2", "--json")
    assert out.returncode == 0, out.stderr
    records = json.loads(out.stdout)["records"]
    cut = records[1]
    assert cut["vad"] == [4, 6, 3] and cut["flops_fvcore"] > 0
    tree = cut["modules"]["tree"]
    assert tree["flops"] == cut["flops_fvcore"]
    assert [c["module"] for c in tree["children"]] == ["call.(own)", "call.policy", "call.exits"]
    assert cut["gflops_breakdown"]["fvcore"]["total"] == pytest.approx(cut["gflops_fvcore"])
    assert cut["fvcore_unsupported"]["aten::scaled_dot_product_attention"] >= 1
    stored = sqlite3.connect(store).execute("SELECT V, A, D, gflops_fvcore FROM profile_records ORDER BY id").fetchall()
    assert stored[1] == (4, 6, 3, pytest.approx(cut["gflops_fvcore"]))
    text = invoke(*args, "--by-module", env={"COLUMNS": "80"})
    assert text.returncode == 0, text.stderr
    assert "fvcore FLOPs per module at (4,6,3)" in text.stdout and "VLM exit V=4" in text.stdout
    said = " ".join(text.stdout.split())
    assert "fvcore counts as 0: " in said and "aten::scaled_dot_product_attention x" in said
    assert max(len(line) for line in text.stdout.splitlines()) <= 80


def test_info_by_module_prints_fvcore_parameter_table():
    out = invoke("info", "--policy", "smolvla-tiny", "--by-module", "--depth", "1")
    assert out.returncode == 0, out.stderr
    assert "| policy " in out.stdout and "| exits " in out.stdout and "#elements or shape" in out.stdout
