"""FLOP counting: meta == real compute, monotone in V, A, D, linear in D, KV synthesis scaling."""

import pytest
import torch

from eebench import Budget
from eebench.policies.exited import ExitedPolicy
from eebench.profiling import analytic, flops


def _setup(name, meta):
    ep = ExitedPolicy.load(name, meta=meta)
    batch = ep.sample_batch(lang_tokens=ep.loaded.preset.lang_tokens)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    return ep, batch, noise.to(next(ep.policy.parameters()).device)


@pytest.fixture(scope="module")
def tiny():
    return _setup("smolvla-tiny", meta=False)


@pytest.fixture(scope="module")
def tiny_meta():
    return _setup("smolvla-tiny", meta=True)


def count(setup, vad, kv_synthesis=True):
    ep, batch, noise = setup
    return flops.count_budget(ep, Budget.parse(vad), batch, noise, mode="exits" if kv_synthesis else "no-kv-synthesis")


def complete_only(setup, vad, kv_synthesis=True):
    ep, batch, noise = setup
    b = ep.budget(vad)
    ctx = flops.meta_device() if flops.on_meta(ep) else torch.no_grad()
    with ctx, torch.no_grad():
        return flops.count_complete(
            flops.budget_call(ep, b, batch, noise, "exits" if kv_synthesis else "no-kv-synthesis"), b.D
        )


@pytest.mark.parametrize("vad", ["8,8,10", "4,6,3", "2,8,2"])
def test_meta_equals_real_to_the_last_digit(tiny, tiny_meta, vad):
    real, meta = count(tiny, vad), count(tiny_meta, vad)
    assert real.profiler.as_dict() == meta.profiler.as_dict()  # every phase and every operator
    # complete count: equal per phase; per operator SigLIP's SDPA is the CPU flash kernel for real
    # and its math decomposition (two bmm of the same FLOPs) on meta
    strip = lambda d: {k: v for k, v in d.items() if k != "by_op"}  # noqa: E731
    assert strip(real.complete.as_dict()) == strip(meta.complete.as_dict())
    assert real.profiler.total > 0 and real.complete.total > 0


def test_meta_adjustments_are_undone(tiny_meta):
    import torch.fx.experimental._config as fx_config
    import transformers.masking_utils as masking

    before = (fx_config.meta_nonzero_assume_all_nonzero, masking._ignore_bidirectional_mask_sdpa)
    with flops.meta_device():
        assert fx_config.meta_nonzero_assume_all_nonzero is True
    assert (fx_config.meta_nonzero_assume_all_nonzero, masking._ignore_bidirectional_mask_sdpa) == before


def test_breakdown_sums_to_total(tiny):
    c = count(tiny, "4,6,3")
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
        assert b.vlm_exit > 0 and b.kv_synthesis > 0 and b.expert_exit > 0 and b.vision > 0


def _monotone_and_linear(setup, n, counter):
    q = n // 4
    vs = [counter(setup, f"{v},{n},2").total for v in (q, 2 * q, 3 * q, n)]
    assert vs == sorted(vs) and len(set(vs)) == 4
    as_ = [counter(setup, f"{n},{a},2").total for a in (q, 2 * q, 3 * q, n)]
    assert as_ == sorted(as_) and len(set(as_)) == 4
    ds = [counter(setup, f"{n},{n},{d}") for d in (1, 2, 3)]
    t = [d.total for d in ds]
    assert t[0] < t[1] < t[2] and t[2] - t[1] == t[1] - t[0]  # exactly linear in D
    assert ds[0].denoising * 3 == ds[2].denoising


def test_monotone_and_linear_real_tiny(tiny):
    _monotone_and_linear(tiny, 8, lambda s, v: count(s, v).profiler)
    _monotone_and_linear(tiny, 8, lambda s, v: count(s, v).complete)


def _kv_synthesis_scaling(setup, n, counter):
    full = counter(setup, f"{n},{n},1")
    quarter = counter(setup, f"{n // 4},{n},1")
    assert quarter.backbone_layers * 4 == full.backbone_layers
    assert quarter.kv_synthesis > 0
    no_synth = counter(setup, f"{n // 4},{n},1", kv_synthesis=False)
    assert no_synth.backbone_layers == full.backbone_layers and no_synth.kv_synthesis == 0


def test_kv_synthesis_scaling_real_tiny(tiny):
    _kv_synthesis_scaling(tiny, 8, lambda s, v, kv_synthesis=True: count(s, v, kv_synthesis).profiler)
    _kv_synthesis_scaling(tiny, 8, lambda s, v, kv_synthesis=True: count(s, v, kv_synthesis).complete)


def test_analytic_matches_complete_count(tiny_meta):
    ep = tiny_meta[0]
    for vad in ("8,8,2", "4,6,3", "2,8,1"):
        c = complete_only(tiny_meta, vad)
        a = analytic.analytic_flops(ep, Budget.parse(vad), ep.loaded.preset.lang_tokens)
        assert a["total"] == c.total


@pytest.fixture(scope="module")
def metaworld_meta():
    return _setup("smolvla-metaworld", meta=True)


@pytest.mark.slow
def test_real_size_meta_monotone_and_kv_scaling(metaworld_meta):
    _monotone_and_linear(metaworld_meta, 16, complete_only)
    _kv_synthesis_scaling(metaworld_meta, 16, complete_only)


# The paper's smolvla-libero full-budget figures (556.6 and 636.1 GFLOPs) are counted once, through
# the command line: tests/test_cli_profile.py::test_libero_default_on_meta.
