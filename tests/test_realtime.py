"""Execution modes on the Meta-World simulator: the rollout (``async`` at d = 0 is ``sync``; the
executed actions step by step; lerobot's guidance called on every chunk after the first) and the
real ``eebench eval`` (each condition its own rows, reruns bit for bit, stale chunks visible,
profile latencies)."""

from __future__ import annotations

import json
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from helpers import ROOT, invoke

from eebench import Budget
from eebench.envs.metaworld import Look
from eebench.envs.rollout import run_task
from eebench.execution import Execution, parse_latency

FAST = dict(look=Look("fast", 64), max_steps=23, record_actions=True)
BUDGET = Budget(4, 6, 3)


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # a shared 2-core machine: one thread per process
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny():
    from eebench.policies.exited import ExitedPolicy

    return ExitedPolicy.load("smolvla-tiny")


def _async(latency: str, mode: str = "async", hz: float = 80) -> Execution:
    return Execution(mode, parse_latency(latency), 1.0, hz, 5)


def test_async_at_zero_delay_is_sync_bit_for_bit(tiny):
    sync = run_task(tiny, "reach-v3", 3, budgets=[BUDGET], batch_size=2, **FAST)
    zero = run_task(tiny, "reach-v3", 3, budgets=[BUDGET], batch_size=2, execution=_async("ms:0"), **FAST)
    late = run_task(tiny, "reach-v3", 3, budgets=[BUDGET], batch_size=2, execution=_async("ms:40"), **FAST)
    for a, b, c in zip(sync, zero, late, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        assert (a.steps, a.reward, a.success, a.chunk_calls) == (b.steps, b.reward, b.success, b.chunk_calls)
        assert a.report is None and b.report == {"chunk_delays": [0] * 5, "stale_chunks": 0}
        assert c.report == {"chunk_delays": [0, 4, 4, 4, 4], "stale_chunks": 0}  # 40 ms at 80 Hz
        np.testing.assert_array_equal(a.actions[:5], c.actions[:5])  # the first chunk: the world waited
        assert not np.array_equal(a.actions, c.actions)


class _Identity:
    def __call__(self, x):
        return x


def test_the_executed_actions_are_the_leftover_then_the_new_chunk_from_d(tiny, monkeypatch):
    """Chunk k's action i is (0.1 k, 0.01 i, 0.3, 0.5 + 0.01 k): what the simulator is given, step by
    step, names the chunk and the index it came from; the hold action is (0, 0, 0, last gripper)."""
    calls = []

    def scripted(batch, noise=None, **kwargs):
        k, n = len(calls), batch["observation.state"].shape[0]
        calls.append(kwargs)
        i = torch.arange(10, dtype=torch.float32)
        one = torch.stack([0.1 * k + 0 * i, 0.01 * i, 0.3 + 0 * i, 0.5 + 0.01 * k + 0 * i], dim=-1)
        return one.expand(n, -1, -1).clone()

    monkeypatch.setattr(tiny.policy, "predict_action_chunk", scripted)
    handle = SimpleNamespace(policy=tiny.policy, preprocessor=tiny.preprocessor, postprocessor=_Identity(),
                             full_budget=tiny.full_budget)

    def action(k, i):
        return [0.1 * k, 0.01 * i, 0.3, 0.5 + 0.01 * k]

    def hold(k):
        return [0.0, 0.0, 0.0, 0.5 + 0.01 * k]

    [ep] = run_task(handle, "reach-v3", 1, execution=_async("ms:87.5"), **FAST)  # 7 steps at 80 Hz
    expected = ([action(0, i) for i in range(10)] + [hold(0)] * 2 + [action(1, i) for i in range(7, 10)]
                + [hold(1)] * 4 + [action(2, i) for i in range(7, 10)] + [hold(2)])
    np.testing.assert_allclose(ep.actions, np.array(expected, dtype=np.float32), rtol=0, atol=1e-7)
    assert ep.report == {"chunk_delays": [0, 7, 7, 7], "stale_chunks": 0} and len(calls) == 4

    calls.clear()
    [ep] = run_task(handle, "reach-v3", 1, execution=_async("ms:37.5"), **FAST)  # 3 steps
    expected = ([action(0, i) for i in range(8)] + [action(1, i) for i in range(3, 8)]
                + [action(2, i) for i in range(3, 8)] + [action(3, i) for i in range(3, 8)])
    np.testing.assert_allclose(ep.actions, np.array(expected, dtype=np.float32), rtol=0, atol=1e-7)


def test_rtc_calls_lerobots_guidance_with_the_delay_and_the_leftover(tiny, monkeypatch):
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    chunks, guided = [], []
    plain_chunk = tiny.policy.predict_action_chunk

    def recording(batch, **kwargs):
        out = plain_chunk(batch, **kwargs)
        chunks.append((out.clone(), kwargs.get("inference_delay"), kwargs.get("prev_chunk_left_over")))
        return out

    denoise_step = RTCProcessor.denoise_step

    def spy(self, x_t, prev_chunk_left_over, inference_delay, time, original_denoise_step_partial, **kw):
        guided.append((len(chunks), inference_delay, prev_chunk_left_over, torch.is_inference_mode_enabled(),
                       self.rtc_config.max_guidance_weight, self.rtc_config.execution_horizon))
        return denoise_step(self, x_t, prev_chunk_left_over, inference_delay, time, original_denoise_step_partial,
                            **kw)

    monkeypatch.setattr(tiny.policy, "predict_action_chunk", recording)
    monkeypatch.setattr(RTCProcessor, "denoise_step", spy)
    [ep] = run_task(tiny, "reach-v3", 1, budgets=[BUDGET], execution=_async("ms:40", "rtc"), **FAST)
    assert ep.report["chunk_delays"] == [0, 4, 4, 4, 4] and len(chunks) == 5
    assert [g[0] for g in guided] == [k for k in range(5) for _ in range(BUDGET.D)]  # D velocities per chunk
    for k, delay, leftover, inference_mode, weight, horizon in guided:
        assert not inference_mode and weight == BUDGET.D and horizon == 10 - 5
        if k == 0:
            assert leftover is None  # the first chunk: no leftover, no guidance
            continue
        assert delay == 4
        assert torch.equal(leftover, chunks[k - 1][0][:, 5:])  # the previous chunk from the current step on
    assert tiny.policy.config.rtc_config is None  # lerobot's policy as it was


# ---- the real CLI ---------------------------------------------------------------------------------

def eebench(*args, store):
    return invoke(*args, env={"EEBENCH_RESULTS": store}, cwd=ROOT)


EVAL = ["eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--vad", "4,6,3", "--episodes", "2",
        "--max-steps", "12", "--render", "fast", "--json"]
OUTCOME = ["episode", "seed", "success", "steps", "reward"]


def _rows(store, **where):
    from eebench.store import ResultsStore

    with ResultsStore.open(store, create=False) as s:
        return s.episodes(benchmark="metaworld", execution=None, **where).sort_values(["id"])


def _run(store, *extra):
    res = eebench(*EVAL, *extra, store=store)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_each_condition_is_its_own_episodes_and_a_rerun_is_the_same_rows(tmp_path):
    store = tmp_path / "s.sqlite"
    sync = _run(store)
    zero = _run(store, "--execution", "async", "--latency", "ms:0")
    assert sync["written"] == zero["written"] == 2  # ms:0 is not sync's key, though its rows are sync's
    rows = _rows(store)
    by = {ex: rows[rows["execution"] == ex][OUTCOME].to_dict("records") for ex in ("sync", "async")}
    assert by["sync"] == by["async"]
    conditions = [("--execution", "async", "--latency", "ms:40"), ("--execution", "rtc", "--latency", "ms:40"),
                  ("--execution", "async", "--latency", "ms:40", "--latency-scale", "0.5"),
                  ("--execution", "async", "--latency", "ms:40", "--control-hz", "40"),
                  ("--execution", "async", "--latency", "ms:200")]
    for extra in conditions:
        done = _run(store, *extra)
        assert (done["written"], done["skipped"]) == (2, 0), extra  # never another condition's episodes
    for extra in [(), ("--execution", "async", "--latency", "ms:0"), conditions[0]]:
        done = _run(store, *extra)
        assert (done["written"], done["skipped"]) == (0, 2), extra  # the same condition: resumed, nothing new
    rows = _rows(store)
    delays = {(r.execution, r.latency_model, r.latency_scale, r.control_hz): json.loads(r.chunk_delays)
              for r in rows.itertuples() if r.execution != "sync"}
    assert delays == {("async", "ms:0", 1.0, 80.0): [0, 0, 0], ("async", "ms:40", 1.0, 80.0): [0, 4, 4],
                      ("rtc", "ms:40", 1.0, 80.0): [0, 4, 4], ("async", "ms:40", 0.5, 80.0): [0, 2, 2],
                      ("async", "ms:40", 1.0, 40.0): [0, 2, 2], ("async", "ms:200", 1.0, 80.0): [0, 16]}
    stale = rows[rows["latency_model"] == "ms:200"]
    assert set(stale["stale_chunks"]) == {1}  # d = 16 >= the chunk size 10: counted, not an error
    assert set(rows[rows["execution"] == "sync"]["executed_horizon"]) == {0}
    assert set(rows[rows["execution"] != "sync"]["executed_horizon"]) == {5}
    # the default report view is sync only: a run with latency never mixes into one without
    from eebench.store import ResultsStore

    with ResultsStore.open(store, create=False) as s:
        assert len(s.episodes(benchmark="metaworld")) == 2
    # the same command into another store gives the same rows, bit for bit
    other = tmp_path / "other.sqlite"
    _run(other, *conditions[1])
    mine = rows[rows["execution"] == "rtc"][[*OUTCOME, "chunk_delays", "stale_chunks"]].to_dict("records")
    theirs = _rows(other)[[*OUTCOME, "chunk_delays", "stale_chunks"]].to_dict("records")
    assert mine == theirs


def test_profile_latencies_price_each_budget_from_the_store(tmp_path):
    from eebench.policies.exited import ExitedPolicy
    from eebench.store import ProfileRecord, ResultsStore

    store = tmp_path / "s.sqlite"
    ep = ExitedPolicy.load("smolvla-tiny", meta=True)
    with ResultsStore.open(store) as s:
        run = s.start_run("profile", policy="smolvla-tiny", device="cpu")
        for budget, ms in ((ep.full_budget, 120.0), (BUDGET, 30.0)):
            s.add_profile(run, ProfileRecord("smolvla-tiny", "none", budget, "cpu", "float32", latency_median_ms=ms,
                                             latency_p10_ms=ms, latency_p90_ms=ms, policy_id=ep.policy_id()))
    done = _run(store, "--execution", "async", "--latency", "profile")
    assert done["execution"]["latency_table_ms"] == {"4,6,3": 30.0}
    scaled = _run(store, "--execution", "async", "--latency", "profile:400")  # 30/120 of 400 ms: 100 ms
    assert scaled["execution"]["latency_table_ms"] == {"4,6,3": 100.0} and scaled["written"] == 2
    rows = _rows(store)
    assert {r.latency_model.split(":")[1]: json.loads(r.chunk_delays)[1] for r in rows.itertuples()} == {
        "cpu": math.ceil(30 * 80 / 1000), "cpu@400": 100 * 80 // 1000}
