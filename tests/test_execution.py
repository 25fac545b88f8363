"""Execution modes without a simulator: delays, latency models, the stored key, the store's migration,
the protocol's executed segments (a scripted policy), and lerobot's RTC hookup."""

from __future__ import annotations

import json
import shutil
import sqlite3
from contextlib import closing
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from eebench import Budget
from eebench.errors import EEBenchError
from eebench.execution import RTC_FAMILIES, Execution, LatencyModel, delay_steps, parse_latency, read_latency_table

V4 = Path(__file__).resolve().parent / "fixtures" / "store_v4.sqlite"


def test_delay_is_the_ceiling_of_latency_times_rate_after_scale():
    ex = Execution("async", parse_latency("ms:100"), scale=0.5, control_hz=80, horizon=5)
    assert ex.delay(Budget(8, 8, 10)) == 4 and ex.latency_ms(Budget(8, 8, 10)) == 50.0
    assert [delay_steps(ms, 80) for ms in (0, 0.1, 12.5, 12.51, 397, 81)] == [0, 1, 1, 2, 32, 7]  # the paper's 32 and 7
    assert delay_steps(100, 20) == 2 and delay_steps(101, 20) == 3  # LIBERO's 20 Hz
    assert Execution().delay(Budget(8, 8, 10)) == 0


def test_every_part_of_the_condition_is_in_the_key_and_sync_has_none():
    base = Execution("async", parse_latency("ms:40"), 1.0, 80, 5)
    keys = {json.dumps(e.key(), sort_keys=True) for e in (
        base, Execution("rtc", base.latency, 1.0, 80, 5), Execution("async", parse_latency("ms:41"), 1.0, 80, 5),
        Execution("async", base.latency, 2.0, 80, 5), Execution("async", base.latency, 1.0, 40, 5),
        Execution("async", base.latency, 1.0, 80, 4), Execution())}
    assert len(keys) == 7
    assert Execution().key() == {"execution": "sync", "latency_model": "none", "latency_scale": 1.0,
                                 "control_hz": 0.0, "executed_horizon": 0}


def test_a_latency_table_is_read_strictly_and_keyed_by_its_values(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"8, 8,10": 80.5, "4,6,3": 20}))
    table = read_latency_table(str(path), "--latency")
    assert table == {"8,8,10": 80.5, "4,6,3": 20.0}
    model = parse_latency(f"table:{path}")
    assert model.ms(Budget(4, 6, 3)) == 20.0 and model.label.startswith("table:")
    path.write_text(json.dumps({"8,8,10": 80.5, "4,6,3": 21}))
    assert parse_latency(f"table:{path}").label != model.label  # an edited table is another model
    with pytest.raises(EEBenchError, match="no latency for budget 2,2,1"):
        model.ms(Budget(2, 2, 1))
    for content, words in [("[]", "non-empty JSON object"), ("{}", "non-empty JSON object"),
                           ('{"8,8,10": "fast"}', "latency of 8,8,10"), ('{"8,8,10": true}', "latency of 8,8,10"),
                           ('{"0,8,10": 1}', "not a budget"), ('{"8,8,10": 1, "8,8, 10": 2}', "appears twice"),
                           ('{"8,8,10": NaN}', "latency of 8,8,10")]:
        path.write_text(content)
        with pytest.raises(EEBenchError, match=words):
            read_latency_table(str(path), "--latency")
    path.write_bytes(b" " * (1 << 20) + b"{}")
    with pytest.raises(EEBenchError, match="KiB"):
        read_latency_table(str(path), "--latency")


def test_profile_latencies_come_from_the_store_as_medians_or_ratios_to_the_full_budget(tmp_path):
    from eebench.policies.exited import ExitedPolicy
    from eebench.request import EvalRequest, profile_latency
    from eebench.store import ProfileRecord, ResultsStore

    ep = ExitedPolicy.load("smolvla-tiny", meta=True)
    req = EvalRequest(policy="smolvla-tiny", execution="async", latency="profile")
    with ResultsStore.open(tmp_path / "s.sqlite") as store:
        busy = store.start_run("profile", policy="smolvla-tiny", device="cpu")
        for budget, ms in ((ep.full_budget, 400.0), (Budget(4, 6, 3), 100.0)):  # a busy machine: twice as slow
            store.add_profile(busy, ProfileRecord("smolvla-tiny", "none", budget, "cpu", "float32",
                                                  latency_median_ms=ms, latency_p10_ms=ms, latency_p90_ms=ms,
                                                  policy_id=ep.policy_id()))
        model = profile_latency(parse_latency("profile"), store, ep, req, [Budget(4, 6, 3)])
        assert model.table == {"4,6,3": 100.0} and model.label.startswith("profile:cpu:")
        scaled = profile_latency(parse_latency("profile:200"), store, ep, req, [Budget(4, 6, 3), ep.full_budget])
        assert scaled.table == {"4,6,3": 50.0, "8,8,10": 200.0} and scaled.label != model.label
        other_run = store.start_run("profile", policy="smolvla-tiny", device="cpu")  # a budget profiled alone
        store.add_profile(other_run, ProfileRecord("smolvla-tiny", "none", Budget(2, 4, 1), "cpu", "float32",
                                                   latency_median_ms=20.0, policy_id=ep.policy_id()))
        alone = profile_latency(parse_latency("profile:200"), store, ep, req, [Budget(2, 4, 1)])
        assert alone.table == {"2,4,1": 10.0}  # its ratio to the newest full budget's median
        with pytest.raises(EEBenchError, match="eebench profile --policy smolvla-tiny --vad 2,2,1"):
            profile_latency(parse_latency("profile"), store, ep, req, [Budget(2, 2, 1)])
        other = EvalRequest(policy="smolvla-tiny", execution="async", latency="profile", device="cuda")
        with pytest.raises(EEBenchError, match="no cuda latency"):
            profile_latency(parse_latency("profile"), store, ep, other, [Budget(4, 6, 3)])


def test_rtc_families_are_those_lerobot_supports():
    from lerobot.policies.factory import get_policy_class

    from eebench.policies.adapter import families

    for family in families():
        assert get_policy_class(family).supports_rtc(None) == (family in RTC_FAMILIES), family
    assert get_policy_class("act").supports_rtc(None) is False


def test_rtc_with_a_family_lerobot_does_not_support_is_one_line(tmp_path):
    from eebench.request import check_execution_request

    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(EEBenchError, match="does not support act policies"):
        check_execution_request("rtc", "ms:10", 1.0, None, str(tmp_path))
    check_execution_request("async", "ms:10", 1.0, None, str(tmp_path))  # naive async needs no guidance


def test_benchmark_control_rates_are_lerobots_env_fps():
    from eebench.envs.registry import BENCHMARKS, benchmark_spec

    for name in BENCHMARKS:
        spec = benchmark_spec(name)
        assert spec.control_hz == spec.lerobot_config().fps, name


# ---- the store: old rows read as sync, each condition is its own key -----------------------------

def test_a_v4_store_migrates_to_sync_rows_that_resume_and_an_async_row_is_its_own(tmp_path):
    from eebench.store import EpisodeRecord, ResultsStore

    path = tmp_path / "v4.sqlite"
    shutil.copyfile(V4, path)
    with closing(sqlite3.connect(path)) as conn:
        before = conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    store = ResultsStore.open(path)
    rows = store.episodes(controller=None, mode=None)
    assert len(rows) == before > 0 and set(rows["execution"]) == {"sync"} and set(rows["latency_model"]) == {"none"}
    assert rows["chunk_delays"].isna().all() and rows["stale_chunks"].isna().all()
    first = rows[rows["controller"] == "static"].iloc[0]
    budget = Budget(int(first["V"]), int(first["A"]), int(first["D"]))
    where = dict(policy=first["policy"], exits_id=first["exits_id"], benchmark=first["benchmark"], task=first["task"],
                 budget=budget, render=first["render"], mode=first["mode"], step_limit=int(first["step_limit"]),
                 policy_id=first["policy_id"], group=first["group"])
    done = store.finished_episodes(**where)
    assert (int(first["episode"]), int(first["seed"])) in done
    assert store.finished_episodes(**where, execution=Execution().key()) == done  # sync is the stored default
    ex = Execution("async", parse_latency("ms:40"), 1.0, 80, 5)
    assert store.finished_episodes(**where, execution=ex.key()) == set()
    run = store.start_run("eval", policy=first["policy"])
    record = EpisodeRecord(first["policy"], first["exits_id"], first["benchmark"], first["group"], first["task"],
                           budget, int(first["episode"]), int(first["seed"]), True, render=first["render"],
                           mode=first["mode"], step_limit=int(first["step_limit"]), policy_id=first["policy_id"],
                           **ex.key(), chunk_delays=[0, 4, 4], stale_chunks=0)
    assert store.add_episode(run, record) and not store.add_episode(run, record)  # new, then idempotent
    assert store.finished_episodes(**where, execution=ex.key()) == {(int(first["episode"]), int(first["seed"]))}
    assert len(store.episodes(controller=None, mode=None)) == before  # reports read sync rows unless asked
    stored = store.episodes(controller=None, mode=None, execution="async")
    assert len(stored) == 1 and json.loads(stored.iloc[0]["chunk_delays"]) == [0, 4, 4]
    store.close()


# ---- the protocol, step by step, on a scripted policy ----------------------------------------------

class Scripted:
    """A chunk policy whose chunk k holds actions (k, i): recognisable in what executes."""

    def __init__(self, chunk_size=10, n_action_steps=5):
        self.config = SimpleNamespace(chunk_size=chunk_size, n_action_steps=n_action_steps)
        self.calls = []

    def predict_action_chunk(self, batch, noise=None, **kwargs):
        k = len(self.calls)
        self.calls.append(kwargs)
        i = torch.arange(self.config.chunk_size, dtype=torch.float32)
        return torch.stack([torch.full_like(i, k), i], dim=-1)[None]  # (1, H, 2)


def _executed(delay, steps, rtc=False, chunk_size=10, horizon=5):
    from eebench.envs.realtime import HOLD, RealtimeActions

    policy = Scripted(chunk_size, horizon)
    act = RealtimeActions(policy, SimpleNamespace(draw=lambda rows=None: None), delay, rtc=rtc)
    out = []
    for _ in range(steps):
        action = act({}, [0], 1)
        out.append("hold" if action is HOLD else tuple(int(x) for x in action[0]))
    return out, policy, act


def chunk(k, lo, hi):
    return [(k, i) for i in range(lo, hi)]


def test_zero_delay_is_sync_the_first_s_actions_of_each_chunk():
    out, policy, _ = _executed(0, 15)
    assert out == chunk(0, 0, 5) + chunk(1, 0, 5) + chunk(2, 0, 5) and len(policy.calls) == 3


def test_the_executed_segment_is_the_leftover_then_the_new_chunk_from_d():
    out, policy, act = _executed(3, 20)
    # the first chunk with the world waiting; then at each boundary prev[:3] + new[3:5]
    assert out == (chunk(0, 0, 5) + chunk(0, 5, 8) + chunk(1, 3, 5) + chunk(1, 5, 8) + chunk(2, 3, 5)
                   + chunk(2, 5, 8) + chunk(3, 3, 5))
    assert [d for _, d in act.delays] == [0, 3, 3, 3] and [at for at, _ in act.delays] == [0, 5, 10, 15]
    assert act.report(20) == {"chunk_delays": [0, 3, 3, 3], "stale_chunks": 0}
    assert act.report(11) == {"chunk_delays": [0, 3, 3], "stale_chunks": 0}  # an episode that ended at step 11


def test_a_delay_past_the_leftover_holds_and_past_the_chunk_is_stale():
    out, _, act = _executed(7, 22)  # d > s: the leftover (5 actions) runs out, then the hold action
    assert out == (chunk(0, 0, 5) + chunk(0, 5, 10) + ["hold"] * 2 + chunk(1, 7, 10) + ["hold"] * 4
                   + chunk(2, 7, 10))
    out, _, act = _executed(12, 30)  # d >= H: nothing of any later chunk ever runs
    assert out == chunk(0, 0, 5) + chunk(0, 5, 10) + ["hold"] * 7 + ["hold"] * 12 + ["hold"]
    assert act.report(30) == {"chunk_delays": [0, 12, 12, 12], "stale_chunks": 3}  # boundaries at 0, 5, 17, 29


def test_rtc_passes_the_delay_and_the_leftover_on_every_chunk_after_the_first():
    _, policy, _ = _executed(3, 16, rtc=True)
    assert policy.calls[0] == {}  # the first chunk: no leftover, no guidance
    for k, kwargs in enumerate(policy.calls[1:], start=1):
        assert kwargs["inference_delay"] == 3
        expected = torch.tensor([[k - 1, i] for i in range(5, 10)], dtype=torch.float32)[None]
        assert torch.equal(kwargs["prev_chunk_left_over"], expected)  # chunk k-1 from the current step on
    _, policy, _ = _executed(3, 16, rtc=False)
    assert all(kwargs == {} for kwargs in policy.calls)  # naive async: never


def test_episodes_that_ended_get_no_rows_and_the_running_ones_keep_their_own_leftover():
    from eebench.envs.realtime import RealtimeActions

    calls = []

    def predict(batch, noise=None, **kwargs):  # chunk k, row r: actions (k, r, i)
        k, rows = len(calls), batch["rows"]
        calls.append(kwargs)
        i = torch.arange(10, dtype=torch.float32)
        return torch.stack([torch.stack([torch.full_like(i, k), torch.full_like(i, r), i], -1) for r in rows])

    policy = SimpleNamespace(config=SimpleNamespace(chunk_size=10, n_action_steps=5), predict_action_chunk=predict)
    act = RealtimeActions(policy, SimpleNamespace(draw=lambda rows=None: None), 2, rtc=True)
    for _ in range(5):
        act({"rows": [0, 1]}, [0, 1], 2)
    first = act({"rows": [1]}, [1], 2)  # episode 0 ended: the model runs row 1 only
    assert first.tolist() == [[0, 0, 5], [0, 1, 5]]  # the leftover: each episode's own chunk 0
    assert calls[1]["prev_chunk_left_over"].tolist() == [[[0, 1, i] for i in range(5, 10)]]  # row 1's alone
    for _ in range(2):
        act({"rows": [1]}, [1], 2)
    new = act({"rows": [1]}, [1], 2)  # after d = 2 steps the new chunk from index 2, zeros for the ended row
    assert new.tolist() == [[0, 0, 0], [1, 1, 3]]


# ---- lerobot's guidance through eebench's budgets ------------------------------------------------

@pytest.mark.parametrize("preset", ["smolvla-tiny", "pi05-tiny", "pi0-tiny"])
def test_a_chunk_under_rtc_without_leftover_equals_a_plain_chunk(preset):
    from eebench.envs.realtime import realtime_chunking
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load(preset)
    batch = ep.sample_batch()
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    s = ep.policy.config.n_action_steps
    for budget in (ep.full_budget, ep.budget(f"{ep.vlm_exits[0]},{ep.expert_exits[-1]},2")):
        plain = ep.predict_action_chunk(batch, budget, noise=noise)
        leftover = torch.zeros_like(plain[:, s:]) + 0.5
        with realtime_chunking(ep.policy, budget.D, s) as processor, ep.use_budget(budget), torch.no_grad():
            assert ep.policy.model._rtc_enabled() and processor.rtc_config.execution_horizon == plain.shape[1] - s
            alone = ep.policy.predict_action_chunk(batch, noise=noise, inference_delay=3, prev_chunk_left_over=None)
            guided = ep.policy.predict_action_chunk(batch, noise=noise, inference_delay=3,
                                                    prev_chunk_left_over=leftover)
        assert torch.equal(alone, plain), (preset, budget)
        assert not torch.allclose(guided, plain), (preset, budget)  # the guidance does reach the chunk
        assert ep.policy.config.rtc_config is None and not ep.policy.model._rtc_enabled()  # restored


def test_rtc_needs_autograd_so_inference_mode_cannot_run_it():
    from eebench.envs.realtime import realtime_chunking
    from eebench.policies.exited import ExitedPolicy

    ep = ExitedPolicy.load("smolvla-tiny")
    batch, s = ep.sample_batch(), ep.policy.config.n_action_steps
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    leftover = torch.zeros(1, ep.policy.config.chunk_size - s, 4)
    with realtime_chunking(ep.policy, 10, s), ep.use_budget(ep.full_budget):
        with torch.inference_mode(), pytest.raises(RuntimeError):
            ep.policy.predict_action_chunk(batch, noise=noise, inference_delay=2, prev_chunk_left_over=leftover)
        with torch.no_grad():
            ep.policy.predict_action_chunk(batch, noise=noise, inference_delay=2, prev_chunk_left_over=leftover)


def test_a_latency_model_is_checked_against_every_budget_before_a_run():
    model = LatencyModel("table", "table:x", table={"8,8,10": 10.0})
    model.check_budgets([Budget(8, 8, 10)])
    with pytest.raises(EEBenchError, match="no latency for budget 4,6,3"):
        model.check_budgets([Budget(8, 8, 10), Budget(4, 6, 3)])


def test_a_sweep_spec_names_its_execution_and_never_reuses_another_conditions_episodes(tmp_path):
    from eebench.envs.rollout import EpisodeResult
    from eebench.episodes import EpisodeLog, Unit
    from eebench.store import ResultsStore
    from eebench.sweep.run import SweepRequest, plan_sweep
    from eebench.sweep.spec import builtin, from_dict

    path = tmp_path / "s.sqlite"
    smoke = builtin("smoke").replace(policy="smolvla-tiny")
    plan = plan_sweep(SweepRequest(smoke, results=str(path)))
    with ResultsStore.open(path) as store:  # the smoke sweep's episodes, stored as sync ones
        log = EpisodeLog(store, plan.identity, {r.name: r.group for r in plan.refs}, plan.limits)
        with log.recording(device="cpu") as rec:
            for u in plan.units:
                for i in u.episodes:
                    rec.record(Unit(u.task, u.budget, u.mode, (i,)), EpisodeResult(
                        u.task, "easy", i, 1000 + i, False, steps=20, reward=1.0, latency_ms=1.0, render="fast@64"))
    assert plan_sweep(SweepRequest(smoke, results=str(path))).summary()["to_run"] == 0
    late = smoke.replace(execution="async", latency="ms:40")
    planned = plan_sweep(SweepRequest(late, results=str(path)))
    assert planned.summary()["to_run"] == plan.summary()["episodes"] > 0
    assert planned.execution.key()["latency_model"] == "ms:40" and planned.execution.horizon == 5
    spec = from_dict({"policy": "smolvla-tiny", "execution": "rtc", "latency": "ms:10", "latency_scale": 2,
                      "control_hz": 40}, "x")
    assert (spec.execution, spec.latency_scale, spec.control_hz) == ("rtc", 2.0, 40.0)


# ---- the report ----------------------------------------------------------------------------------

def _realtime_store(path):
    """Two budgets on 4 (task, seed) episodes, under sync and one async condition: the full budget
    loses 2 of 4 successes to latency (d = 32, every chunk stale), the cheap one keeps its 3."""
    from eebench.store import EpisodeRecord, ResultsStore

    late = Execution("async", parse_latency("ms:397"), 1.0, 80, 5).key()
    outcomes = {  # (budget, condition) -> success per episode
        ((8, 8, 10), "sync"): [1, 1, 1, 0], ((8, 8, 10), "async"): [1, 0, 0, 0],
        ((4, 6, 3), "sync"): [1, 1, 1, 0], ((4, 6, 3), "async"): [1, 1, 1, 0],
    }
    delays = {(8, 8, 10): [0, 32, 32], (4, 6, 3): [0, 7, 7]}
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy="p")
        for (budget, condition), wins in outcomes.items():
            for i, ok in enumerate(wins):
                extra = {} if condition == "sync" else {**late, "chunk_delays": delays[budget],
                                                        "stale_chunks": 2 if budget == (8, 8, 10) else 0}
                store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(*budget),
                                                     i, 1000 + i, bool(ok), steps=20, render="fast@64",
                                                     step_limit=20, **extra))


def test_the_realtime_report_pairs_each_budget_against_sync_and_the_full_budget(tmp_path):
    from helpers import invoke

    path = tmp_path / "s.sqlite"
    _realtime_store(path)
    res = invoke("realtime", "metaworld", "--results", path, "--out", tmp_path / "plots", "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    rows = {(r["condition"], tuple(r["budget"])): r for r in doc["rows"]}
    assert set(rows) == {("sync", (8, 8, 10)), ("sync", (4, 6, 3)), ("async ms:397 x1 @80Hz s=5", (8, 8, 10)),
                         ("async ms:397 x1 @80Hz s=5", (4, 6, 3))}
    full, cheap = rows[("async ms:397 x1 @80Hz s=5", (8, 8, 10))], rows[("async ms:397 x1 @80Hz s=5", (4, 6, 3))]
    assert (full["rate"], full["median_delay"], full["stale_share"]) == (0.25, 32, 1.0)
    assert (cheap["rate"], cheap["median_delay"], cheap["stale_share"]) == (0.75, 7, 0.0)
    assert full["vs_sync"]["difference"] == -0.5 and full["vs_sync"]["pairs"] == 4
    assert cheap["vs_sync"]["difference"] == 0.0
    assert cheap["vs_full"]["difference"] == 0.5  # the cheap budget beats the full one once latency counts
    assert rows[("sync", (4, 6, 3))]["vs_full"]["difference"] == 0.0 and rows[("sync", (8, 8, 10))]["vs_sync"] is None
    assert sorted(Path(f).name for f in doc["files"]) == ["realtime_metaworld.pdf", "realtime_metaworld.png"]
    table = invoke("realtime", "metaworld", "--results", path, "--out", tmp_path / "plots")
    assert table.returncode == 0 and "async ms:397" in table.stdout and "+50" in table.stdout, table.stdout


def test_the_realtime_report_without_async_episodes_is_one_line(tmp_path):
    from helpers import invoke

    from eebench.store import EpisodeRecord, ResultsStore

    path = tmp_path / "s.sqlite"
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy="p")
        store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(8, 8, 10), 0, 1000,
                                             True, render="fast@64", step_limit=20))
    before = path.read_bytes()
    res = invoke("realtime", "metaworld", "--results", path, "--out", tmp_path / "plots")
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert "eebench eval --policy p --execution async" in lines[0]
    assert path.read_bytes() == before and not (tmp_path / "plots").exists()


def test_a_store_with_only_async_episodes_is_one_line_for_every_report(tmp_path):
    from helpers import invoke

    from eebench.store import EpisodeRecord, ResultsStore

    path = tmp_path / "s.sqlite"
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy="p")
        store.add_episode(run, EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(8, 8, 10), 0, 1000,
                                             True, render="fast@64", step_limit=20, chunk_delays=[0, 1],
                                             **Execution("async", parse_latency("ms:5"), 1.0, 80, 5).key()))
    for command in (["results", "summary", "metaworld"], ["pareto", "metaworld"], ["realtime", "metaworld"]):
        res = invoke(*command, "--results", path)
        lines = [line for line in res.stderr.splitlines() if line.strip()]
        assert res.returncode == 2 and len(lines) == 1, (command, res.stderr)
        assert "no sync episodes of metaworld" in lines[0] and "--execution sync" in lines[0]


def test_a_profile_measured_on_a_busy_machine_is_warned_about(tmp_path, caplog):
    from eebench.policies.exited import ExitedPolicy
    from eebench.request import EvalRequest, profile_latency
    from eebench.store import ProfileRecord, ResultsStore

    ep = ExitedPolicy.load("smolvla-tiny", meta=True)
    req = EvalRequest(policy="smolvla-tiny", execution="async", latency="profile")
    with ResultsStore.open(tmp_path / "s.sqlite") as store:
        run = store.start_run("profile", policy="smolvla-tiny", device="cpu")
        for budget, (p10, p90) in ((ep.full_budget, (90.0, 110.0)), (Budget(4, 6, 3), (25.0, 90.0))):
            store.add_profile(run, ProfileRecord("smolvla-tiny", "none", budget, "cpu", "float32",
                                                 latency_median_ms=p90, latency_p10_ms=p10, latency_p90_ms=p90,
                                                 policy_id=ep.policy_id()))
        with caplog.at_level("WARNING", logger="eebench.request"):
            profile_latency(parse_latency("profile"), store, ep, req, [ep.full_budget])
            assert not caplog.records  # a steady profile
            profile_latency(parse_latency("profile"), store, ep, req, [Budget(4, 6, 3)])
        assert len(caplog.records) == 1 and "(4,6,3)" in caplog.text and "busy" in caplog.text
