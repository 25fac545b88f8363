"""One chunk's shared computation: cached runs equal fresh ones bit for bit (every family, mode and
built-in controller), each run's work by phase, and what a chunk then costs."""

from __future__ import annotations

import json
import subprocess

import forked
import pandas as pd
import pytest
import torch
from helpers import cli_env

from eebench.budget import Budget
from eebench.controllers import parse_controller


def _perturbed(ep):
    """Exits that are not copies of the layers they sit on, so an exit that ran shows."""
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in ep.exits.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=gen))
    return ep


def _sequence(ep):
    """Runs in an order that exercises every sharing path: a D ladder, exits deeper and shallower
    (the backbone continued from its deepest layer), synthesised K/V reused, a repeat."""
    n, d = ep.backbone_depth, ep.full_budget.D
    v, a = ep.vlm_exits, ep.expert_exits
    return [Budget(v[0], n, 1), Budget(v[0], n, 2), Budget(v[1], a[-1], 2), Budget(n, n, 1), Budget(n, n, d),
            Budget(n, a[0], 2), Budget(v[0], a[1], 3), Budget(n, n, 1)]


def _assert_cached_equals_fresh(ep, batch, noise, mode):
    seq = _sequence(ep)
    with ep.chunk(batch, noise, **mode) as c:
        got = [c.run(b) for b in seq]
    for budget, actions in zip(seq, got):
        assert torch.equal(actions, ep.predict_action_chunk(batch, budget, noise=noise, **mode)), (budget, mode)
    _assert_ledger_charges_what_was_computed(c, seq)
    return c.runs


def _assert_ledger_charges_what_was_computed(chunk, seq):
    """The ledger a batched controller's episode is charged by counts what the cache computed."""
    ledger = chunk.cache.ledger()
    assert [ledger.charge(b) for b in seq] == [r.computed for r in chunk.runs]


MODES = {m: {"mode": m} for m in ("exits", "no-kv-synthesis", "truncate")}


@pytest.fixture(scope="module")
def trained_like():
    """smolvla-tiny with perturbed exits (its own instance: the session's ``tiny`` keeps fresh copies)."""
    from eebench.policies.exited import ExitedPolicy

    return _perturbed(ExitedPolicy.load("smolvla-tiny"))


@pytest.mark.parametrize("mode", list(MODES))
def test_smolvla_cached_runs_equal_fresh_runs_bit_for_bit(trained_like, mode):
    ep = trained_like
    batch = ep.sample_batch(1, seed=4)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(5))
    runs = _assert_cached_equals_fresh(ep, batch, noise, MODES[mode])
    first, second = runs[0], runs[1]
    assert first.computed == first.needed  # the first run computes everything
    assert second.computed == {"prefix": 0, "backbone_layers": 0, "vlm_exit": 0, "kv_synthesis": 0, "denoising": 1}
    assert runs[3].computed["backbone_layers"] == ep.backbone_depth - ep.vlm_exits[1]  # continued from V=4
    assert runs[-1].computed == dict.fromkeys(first.computed, 0)  # a budget run twice: nothing to compute


@pytest.mark.parametrize("preset", ["pi05-tiny", "pi0-tiny"])
def test_gemma_families_cached_runs_equal_fresh_runs_bit_for_bit(preset):
    from eebench.policies.exited import ExitedPolicy

    ep = _perturbed(ExitedPolicy.load(preset))
    batch = ep.sample_batch(1, seed=2)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(3))
    runs = _assert_cached_equals_fresh(ep, batch, noise, {})
    assert runs[1].computed["denoising"] == 1 and runs[1].computed["prefix"] == 0


@pytest.mark.parametrize("mode", list(MODES))
def test_the_ledger_charges_what_the_cache_computes_in_any_order(tiny, mode):
    import random

    ep = tiny
    batch = ep.sample_batch(1, seed=4)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(5))
    budgets = _sequence(ep)[:-1] + [Budget(v, a, d) for v in ep.vlm_exits for a in ep.expert_exits[:1] for d in (1, 2)]
    for seed in range(3):
        seq = random.Random(seed).sample(budgets, 7)
        seq.insert(3, seq[1])  # a repeat in the middle
        with ep.chunk(batch, noise, **MODES[mode]) as c:
            for budget in seq:
                c.run(budget)
        _assert_ledger_charges_what_was_computed(c, seq)


def _controllers(tmp_path):
    from eebench.controllers.router import Router, RouterFit

    path = tmp_path / "map.json"
    path.write_text(json.dumps({"policy": "p", "benchmark": "metaworld", "budgets": {"reach-v3": [4, 6, 3]}}))
    rates = pd.DataFrame(
        {"task": ["reach-v3"] * 2, "V": [8, 2], "A": [8, 4], "D": [10, 2], "n": [4, 4], "successes": [1, 3]}
    )
    router = Router(fit=RouterFit.build(rates, pd.DataFrame(), {"reach-v3": "Reach a goal position"}))
    return [
        parse_controller("static:4,6,3"),
        parse_controller(f"task-map:{path}"),
        router,
        parse_controller("adaptive-steps:threshold=0.3"),
        parse_controller("adaptive-steps:threshold=0.3,rule=look-ahead"),
        parse_controller("adaptive-steps:threshold=0,steps=1-3-10"),
        parse_controller("consistency-exit:threshold=0.3"),
        parse_controller("consistency-exit:threshold=0,v=4"),
        parse_controller("consistency-exit:threshold=0.3,rule=probe"),
        parse_controller("consistency-exit:threshold=0,rule=probe,v=4,d=3"),
    ]


def test_every_controller_through_the_cache_executes_what_fresh_runs_give(trained_like, tmp_path):
    from eebench.controllers.base import ChunkContext

    ep = trained_like
    batch = ep.sample_batch(1, seed=7)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(8))
    ctx = ChunkContext(task="reach-v3", instruction="Reach a goal position", observation=batch)
    for controller in _controllers(tmp_path):
        controller = controller.bind(ep) if controller.name != "router" else controller
        controller.reset()
        fresh_runs = []

        def fresh(budget):
            fresh_runs.append(budget)
            return ep.predict_action_chunk(batch, budget, noise=noise)

        want, want_budget = controller.act(ctx, fresh)
        with ep.chunk(batch, noise) as c:
            got, got_budget = controller.act(ctx, c.run)
        assert got_budget == want_budget and torch.equal(got, want), controller.spec
        assert [r.budget for r in c.runs] == fresh_runs, controller.spec  # the same runs, each paid


def test_look_ahead_rule_picks_d_from_the_two_velocities(tiny):
    from eebench.controllers.adaptive_steps import look_ahead_steps
    from eebench.controllers.base import rms_difference

    ep = tiny
    batch = ep.sample_batch(1, seed=1)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(2))
    with ep.chunk(batch, noise) as c:
        a1, a2 = c.run(Budget(8, 8, 1)), c.run(Budget(8, 8, 2))
    e = rms_difference(a1, a2)
    assert look_ahead_steps(e, 2 * e, (1, 2, 10)) == 1 and look_ahead_steps(e, e, (1, 2, 10)) == 2
    assert look_ahead_steps(e, 0.0, (1, 2, 10)) == 10 and look_ahead_steps(e, e / 2, (1, 2, 3, 5, 10)) == 5
    c = parse_controller(f"adaptive-steps:rule=look-ahead,threshold={e}").bind(ep)
    with ep.chunk(batch, noise) as chunk:
        _, budget = c.act(None, chunk.run)
    assert budget == Budget(8, 8, 2) and [r.budget for r in chunk.runs] == [
        Budget(8, 8, 1),
        Budget(8, 8, 2),
        Budget(8, 8, 2),
    ]
    assert chunk.runs[-1].computed["denoising"] == 0  # the chosen D=2 was the look-ahead itself


@pytest.fixture(scope="module")
def tiny_prices(tiny):
    """Per-phase GFLOPs of the budgets below, from profile records (the counts the store keeps)."""
    from eebench.controllers.cost import PhaseCost
    from eebench.profiling.record import profile_budgets

    vads = ["8,8,1", "8,8,2", "8,2,10", "8,4,10", "8,2,1", "8,4,1"]  # the full budget (8,8,10) comes first anyway
    recs = profile_budgets("smolvla-tiny", vads, device="cpu", repeats=1, warmup=0, ep=tiny)
    return {tuple(r.vad): (PhaseCost.of(r.store_record().breakdown), r.gflops_profiler) for r in recs}


def _chunk_gflops(runs, prices) -> float:
    """What the chunk's runs computed, priced per phase (eebench.controllers.cost)."""
    return sum(prices[tuple(r.budget.as_list())][0].price(r.fractions(), "gflops") for r in runs)


def test_a_chunk_accepted_at_d2_costs_the_static_d2_budget(tiny, tiny_prices):
    ep = tiny
    batch = ep.sample_batch(1, seed=3)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(4))
    accept = parse_controller("adaptive-steps:threshold=1e9").bind(ep)  # every chunk stops at D=2
    with ep.chunk(batch, noise) as c:
        assert accept.act(None, c.run)[1] == Budget(8, 8, 2)
    shared = _chunk_gflops(c.runs, tiny_prices)
    static_d2 = tiny_prices[(8, 8, 2)][1]
    naive = tiny_prices[(8, 8, 1)][1] + static_d2
    assert shared == pytest.approx(static_d2, rel=0.01) and naive > 1.3 * static_d2


def test_consistency_exits_cost_floor_is_below_the_full_budget(tiny, tiny_prices):
    ep = tiny
    batch = ep.sample_batch(1, seed=3)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(4))
    full = tiny_prices[(8, 8, 10)][1]
    floors = {}
    for rule in ("agreement", "probe"):
        stop = parse_controller(f"consistency-exit:threshold=1e9,rule={rule}").bind(ep)  # stops at the second exit
        with ep.chunk(batch, noise) as c:
            assert stop.act(None, c.run)[1] == Budget(8, 4, 10)
        floors[rule] = _chunk_gflops(c.runs, tiny_prices) / full
    # agreement pays two whole denoising passes (A = 2 and 4, each with its exit): on this tiny
    # policy about the full budget's (a shared prefix is all it saves); the probe rule pays one
    # expert evaluation at A = 2 and one pass at A = 4
    assert floors["probe"] < 0.8 and floors["agreement"] < 1.05
    naive = (tiny_prices[(8, 2, 10)][1] + tiny_prices[(8, 4, 10)][1]) / full
    assert floors["agreement"] < naive - 0.2


def test_calibrate_puts_threshold_target_and_dataset_in_the_spec(tiny_dataset):
    p = forked.run(
        [
            "controllers",
            "calibrate",
            "adaptive-steps",
            "--dataset",
            str(tiny_dataset),
            "--target-cost",
            "0.7",
            "--frames",
            "3",
            "--json",
        ],
        env=cli_env(),
        timeout=600,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.loads(p.stdout)
    c = parse_controller(doc["spec"])
    assert c.threshold == doc["threshold"] and c.target == 0.7 and c.dataset == doc["dataset"]
    assert doc["dataset"].startswith(tiny_dataset.name + "@") and doc["dataset"].endswith("/3")
    assert doc["achieved_cost"] <= 0.7 or doc["achieved_cost"] == doc["cost_floor"]
    assert doc["cost_floor"] <= doc["achieved_cost"] <= doc["cost_ceiling"]
    # priced on the inputs `eebench profile` counts, so a target is the fraction `eebench controllers`
    # reports (a frame's own instruction is shorter than the profile's 48 language tokens)
    from eebench.profiling.record import profile_budgets

    [full] = profile_budgets("smolvla-tiny", device="meta")
    assert doc["full_gflops"] == pytest.approx(full.gflops_profiler, rel=1e-9)
    for spec, bad, what in (
        ("adaptive-steps", ["--target-cost", "0"], "--target-cost 0.0 must be"),
        ("adaptive-steps", ["--dataset", "/nonexistent"], "not a local LeRobotDataset"),
        ("adaptive-steps:threshold=0.2", [], "gives threshold, which calibrate chooses"),
        ("adaptive-steps:threshold=0.2,target=0.3", [], "gives target, threshold, which calibrate chooses"),
        ("adaptive-steps", ["--device", "tpu"], "unknown device 'tpu'"),
        *([] if torch.cuda.is_available() else [("adaptive-steps", ["--device", "cuda"], "no CUDA GPU")]),
    ):
        args = [
            "controllers",
            "calibrate",
            spec,
            "--dataset",
            str(tiny_dataset),
            "--target-cost",
            "0.5",
            *bad,
        ]
        q = forked.run(args, env=cli_env(), timeout=120)
        assert q.returncode == 2 and q.stderr.count("\n") == 1 and what in q.stderr, q.stderr


def test_a_batch_of_controllers_chooses_what_each_chooses_alone(trained_like, tmp_path):
    """Three episodes of a batch, each with its own observation and noise: every controller's
    batched chunk (its runs batched, lockstep) gives each episode the budget, the runs and the
    charged work it gets alone, and its actions up to a batched matmul's round-off."""
    from eebench.controllers.base import ChunkContext
    from eebench.controllers.lockstep import choose

    ep = trained_like
    n = 3
    batch = ep.sample_batch(n, seed=9)
    noise = torch.randn(ep.noise_shape(n), generator=torch.Generator().manual_seed(10))
    rows = [{k: v[j : j + 1] for k, v in batch.items()} for j in range(n)]
    for controller in _controllers(tmp_path):
        controller = controller.bind(ep) if controller.name != "router" else controller
        contexts = [ChunkContext("reach-v3", "Reach a goal position", rows[j]) for j in range(n)]
        alone = []
        for j in range(n):
            with ep.chunk(rows[j], noise[j : j + 1]) as c:
                [one] = choose([controller], contexts[j : j + 1], c)
            assert [r.computed for r in one.runs] == [r.computed for r in c.runs], controller.spec
            alone.append(one)
        with ep.chunk(batch, noise) as c:
            together = choose([controller] * n, contexts, c)
        for a, b in zip(alone, together, strict=True):
            assert a.budget == b.budget, controller.spec
            assert [(r.budget, r.computed, r.needed) for r in a.runs] == [(r.budget, r.computed, r.needed)
                                                                          for r in b.runs], controller.spec
            torch.testing.assert_close(a.actions, b.actions, rtol=0, atol=1e-5)
            # its own time: its decisions' CPU time, not the batch's runs or the other rows' turns
            assert 0 <= b.overhead_s < min(0.05, sum(r.seconds for r in b.runs)), controller.spec


def test_an_error_in_one_episodes_controller_is_raised_and_no_thread_is_left(tiny):
    import threading

    from eebench.controllers.base import ChunkContext, Controller
    from eebench.controllers.lockstep import choose

    class Fails(Controller):
        name = "fails"

        def __init__(self, row):
            self.row = row

        def act(self, ctx, run):
            run(Budget(8, 8, 1))
            if self.row == 1:
                raise ValueError("row 1 cannot choose")
            return run(Budget(8, 8, 2)), Budget(8, 8, 2)

    ep = tiny
    batch = ep.sample_batch(3, seed=1)
    before = threading.active_count()
    with ep.chunk(batch, torch.zeros(ep.noise_shape(3))) as c, pytest.raises(ValueError, match="row 1 cannot"):
        choose([Fails(j) for j in range(3)], [ChunkContext("t", "i", {})] * 3, c)
    assert threading.active_count() == before
    assert [r.budget for r in c.runs] == [Budget(8, 8, 1), Budget(8, 8, 2)]  # the others finished their chunk


def test_an_ended_episode_of_a_batch_is_not_chosen_for_or_counted_any_more(tiny):
    """The rollout tells a controller's handle when a row's episode ends (the batch runs on): that
    row's controller chooses no more, its record stops there, its env gets idle actions."""
    from eebench.controllers.runtime import ControlledHandle

    handle = ControlledHandle(tiny, parse_controller("adaptive-steps:threshold=0").bind(tiny))
    batch = tiny.sample_batch(3, seed=2)
    noise = torch.randn(tiny.noise_shape(3), generator=torch.Generator().manual_seed(3))
    handle.start_episode()
    first = handle.next_chunk(batch, noise)
    handle.end_episode(1)
    second = handle.next_chunk(batch, noise)
    assert [stats.chunks for stats in handle.rows] == [2, 1, 2]
    twice, once = {"8,8,1": 2, "8,8,2": 2, "8,8,10": 2}, {"8,8,1": 1, "8,8,2": 1, "8,8,10": 1}
    assert [report["budget_counts"] for report in handle.episode_reports()] == [twice, once, twice]
    assert torch.equal(second[1], torch.zeros_like(second[1])) and torch.equal(second[0], first[0])
    handle.start_episode()  # the next batch starts with every row running
    handle.next_chunk(batch, noise)
    assert [stats.chunks for stats in handle.rows] == [1, 1, 1]


def test_the_rollout_tells_the_handle_when_each_episode_ends(tiny, monkeypatch):
    """Two episodes of a batch ending at different steps: each row's record stops at its own end."""
    from eebench.controllers.runtime import ControlledHandle
    from eebench.envs.metaworld import Look, _env_class, cached_env
    from eebench.envs.rollout import run_task

    n = tiny.policy.config.n_action_steps
    look = Look("fast", 64)
    cls = _env_class()
    original = cls.step

    def step(self, action):  # episode j terminates after its own number of steps
        out = original(self, action)
        self.taken += 1
        return out[0], out[1], self.taken >= self.lasts, *out[3:]

    monkeypatch.setattr(cls, "step", step)
    for j, lasts in enumerate((n + 1, 2 * n + 1)):  # two chunks, three chunks
        env = cached_env("reach-v3", look, j)
        monkeypatch.setattr(env, "taken", 0, raising=False)
        monkeypatch.setattr(env, "lasts", lasts, raising=False)
    ended = []

    class Spy(ControlledHandle):
        def end_episode(self, row):
            ended.append((row, self.rows[row].chunks))
            super().end_episode(row)

    handle = Spy(tiny, parse_controller("static:8,8,10").bind(tiny))
    results = run_task(handle, "reach", 2, batch_size=2, look=look, max_steps=3 * n)
    assert [r.steps for r in results] == [n + 1, 2 * n + 1]
    assert ended == [(0, 2), (1, 3)]
    assert [r.report["chunks"] for r in results] == [2, 3] == [r.chunk_calls for r in results]


def test_calibrate_prints_its_result_and_no_native_noise(tiny_dataset):
    """In a fresh interpreter (torch's native logging is set when it loads): no kineto
    ``gpuGetDeviceCount failed`` and no c10 conv2d FLOP warnings, only the result."""
    from helpers import CLI

    p = subprocess.run([*CLI, "controllers", "calibrate", "adaptive-steps", "--dataset", str(tiny_dataset),
                        "--target-cost", "0.7", "--frames", "1"], capture_output=True, text=True, env=cli_env(),
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "gpuGetDeviceCount" not in p.stderr and "compute flops" not in p.stderr, p.stderr
    assert p.stdout.splitlines()[-1].startswith("adaptive-steps:threshold=")
