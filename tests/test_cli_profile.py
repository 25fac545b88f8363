"""``eebench profile``: one JSON document (or JSON lines with --jsonl), the paper's figure, one-line errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import invoke

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args, cwd=None):
    # in this process (helpers.invoke): the same entry point without re-importing lerobot per call
    return invoke(*args, env={"HF_HUB_OFFLINE": "1"}, cwd=cwd or REPO)


def records(stdout):
    return json.loads(stdout)["records"]  # --json is one document


def test_help_lists_profile_without_torch():
    out = subprocess.run([sys.executable, "-c", "import sys, eebench.cli; print('torch' in sys.modules)"],
                         capture_output=True, text=True, cwd=REPO)
    assert out.stdout.strip() == "False"
    assert "profile" in run_cli("--help").stdout


def test_tiny_real_json_and_results_store(tmp_path):
    out = tmp_path / "store.sqlite"
    p = run_cli("profile", "--policy", "smolvla-tiny", "--vad", "4,6,3", "--repeats", "2", "--warmup", "1",
                "--json", "--results", str(out))
    assert p.returncode == 0, p.stderr
    recs = records(p.stdout)
    assert [r["vad"] for r in recs] == [[8, 8, 10], [4, 6, 3]]
    for r in recs:
        for key in ("gflops_profiler", "gflops_full", "gflops_breakdown", "latency_ms", "params_added", "device",
                    "dtype", "policy", "inputs"):
            assert key in r
        assert set(r["latency_ms"]) == {"median", "p10", "p90"}
        assert r["latency_ms"]["p10"] <= r["latency_ms"]["median"] <= r["latency_ms"]["p90"]
        assert r["inputs"]["lang_tokens"] == 8 and r["inputs"]["cameras"] == ["observation.image"]
    assert recs[1]["ratios"]["flops_profiler"] < 1 and recs[1]["params_added"]["budget"] > 0
    from eebench.store import ResultsStore

    stored = ResultsStore.open(out, create=False).profiles(policy="smolvla-tiny").sort_values(["V", "A", "D"])
    assert sorted(zip(stored["V"], stored["A"], stored["D"])) == [(4, 6, 3), (8, 8, 10)]
    assert list(stored["gflops_profiler"].round(6)) == [
        round(r["gflops_profiler"], 6) for r in sorted(recs, key=lambda r: tuple(r["vad"]))
    ]


@pytest.mark.slow
def test_metaworld_paper_figure_on_meta(tmp_path):
    p = run_cli("profile", "--policy", "smolvla-metaworld", "--vad", "16,16,10", "--device", "meta", "--json",
                "--results", str(tmp_path / "p.sqlite"))
    assert p.returncode == 0, p.stderr
    (rec,) = records(p.stdout)
    assert rec["vad"] == [16, 16, 10] and rec["latency_ms"] is None
    assert rec["gflops_profiler"] == pytest.approx(318.0, rel=0.01)
    assert rec["inputs"]["lang_tokens"] == 48


@pytest.mark.slow
def test_libero_default_on_meta(tmp_path):
    p = run_cli("profile", "--policy", "smolvla-libero", "--vad", "32,32,10", "--device", "meta", "--json",
                "--results", str(tmp_path / "p.sqlite"))
    assert p.returncode == 0, p.stderr
    (rec,) = records(p.stdout)
    assert rec["policy"] == "smolvla-libero" and rec["inputs"]["lang_tokens"] == 13
    assert rec["gflops_profiler"] == pytest.approx(556.6, rel=0.01)
    assert rec["gflops_full"] == pytest.approx(636.1, rel=0.01)  # every op counted (the complete convention)


def _one_line_error(p, *words):
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("eebench: error: "), p.stderr
    for w in words:
        assert w in lines[0]


def test_unknown_policy_is_one_line():
    _one_line_error(run_cli("profile", "--policy", "smolvla-tinny", "--vad", "4,6,3", "--device", "meta"),
                    "unknown policy", "smolvla-tiny")


def test_budget_beyond_depth_is_one_line():
    _one_line_error(run_cli("profile", "--policy", "smolvla-tiny", "--vad", "9,8,3", "--device", "meta"),
                    "impossible budget", "V=9")


def test_bad_sweep_and_device_are_one_line():
    _one_line_error(run_cli("profile", "--policy", "smolvla-tiny", "--sweep", "x"), "--sweep", "'grid'")
    _one_line_error(run_cli("profile", "--policy", "smolvla-tiny", "--device", "tpu"), "unknown device")


def test_jsonl_is_one_line_per_budget(tmp_path):
    p = run_cli("profile", "--vad", "4,6,3", "--device", "meta", "--jsonl", "--results", str(tmp_path / "p.sqlite"))
    assert p.returncode == 0, p.stderr
    assert [json.loads(line)["vad"] for line in p.stdout.splitlines()] == [[8, 8, 10], [4, 6, 3]]


def test_exits_for_another_model_are_one_line(tmp_path):
    from eebench.policies.exited import ExitedPolicy

    ExitedPolicy.load("smolvla-tiny").save_exits(tmp_path / "exits")
    _one_line_error(run_cli("profile", "--policy", "smolvla-metaworld", "--exits", str(tmp_path / "exits"),
                            "--vad", "8,8,3", "--device", "meta"), "were made for", "smolvla-tiny")


def profile_docs(stdout):
    """The profile records, whether --json prints JSON lines or one document (a list, or {"records": [...]})."""
    try:
        doc = json.loads(stdout)
    except ValueError:
        return records(stdout)
    return doc if isinstance(doc, list) else doc["records"]


def _backbone(rec):
    return rec["gflops_breakdown"]["profiler"]["backbone_layers"]


def test_modes_on_tiny_meta_against_an_independent_count(tmp_path):
    """no-kv-synthesis runs layers V<i<=A, exits synthesises their K/V, truncate adds no exit parameters or FLOPs."""
    store = tmp_path / "p.sqlite"
    recs, fulls = {}, {}
    for mode in ("exits", "no-kv-synthesis", "truncate"):
        p = run_cli("profile", "--policy", "smolvla-tiny", "--device", "meta", "--mode", mode, "--vad", "2,6,10",
                    "--json", "--results", str(store))
        assert p.returncode == 0, p.stderr
        full, budget = profile_docs(p.stdout)
        assert budget["vad"] == [2, 6, 10] and budget["mode"] == mode
        recs[mode], fulls[mode] = budget, full
    # the full budget skips nothing, so every mode counts the same (one cached count serves them)
    counted = {json.dumps([f["gflops_profiler"], f["gflops_full"], f["gflops_breakdown"]]) for f in fulls.values()}
    assert len(counted) == 1
    # every backbone layer costs the same (same prefix): 2 of 8 layers run with synthesis, 6 without
    assert _backbone(recs["no-kv-synthesis"]) == pytest.approx(_backbone(full) * 6 / 8)
    assert _backbone(recs["exits"]) == pytest.approx(_backbone(full) * 2 / 8)
    assert recs["no-kv-synthesis"]["gflops_breakdown"]["profiler"]["kv_synthesis"] == 0
    # truncation: the exits' cost and parameters are gone, everything else is the exits mode's
    ex, tr = recs["exits"]["gflops_breakdown"]["profiler"], recs["truncate"]["gflops_breakdown"]["profiler"]
    assert ex["vlm_exit"] > 0 and ex["denoising"]["expert_exit"] > 0
    assert tr["vlm_exit"] == 0 and tr["denoising"]["expert_exit"] == 0
    assert recs["truncate"]["gflops_profiler"] == pytest.approx(
        recs["exits"]["gflops_profiler"] - ex["vlm_exit"] - ex["denoising"]["expert_exit"])
    assert recs["truncate"]["params_added"]["budget"] == 0 < recs["exits"]["params_added"]["budget"]
    from eebench.store import ResultsStore

    stored = ResultsStore.open(store, create=False)
    for mode in recs:  # one row per mode and budget, each report sees its own
        prof = stored.profiles(policy="smolvla-tiny", mode=mode)
        assert set(prof["mode"]) == {mode} and len(prof) == 2
    assert stored.profiles(policy="smolvla-tiny", mode="truncate").set_index("V").loc[2, "params_added"] == 0


def test_no_kv_synthesis_flag_is_the_mode(tmp_path):
    p = run_cli("profile", "--policy", "smolvla-tiny", "--device", "meta", "--no-kv-synthesis", "--vad", "2,8,10",
                "--json", "--results", str(tmp_path / "p.sqlite"))
    assert p.returncode == 0, p.stderr
    assert [r["mode"] for r in profile_docs(p.stdout)] == ["no-kv-synthesis"] * 2
    p = run_cli("profile", "--policy", "smolvla-tiny", "--device", "meta", "--no-kv-synthesis", "--mode", "truncate",
                "--results", str(tmp_path / "p.sqlite"))
    _one_line_error(p, "--no-kv-synthesis", "--mode truncate")


@pytest.mark.slow
def test_kv_ablation_rows_of_paper_flops_from_the_command_line(tmp_path):
    """results/benchmarks/paper_flops.md: smolvla-libero V=8 (A=32, D=10), backbone layers 91.9 w/o and 23.0 w/."""
    got = {}
    for mode in ("no-kv-synthesis", "exits"):
        p = run_cli("profile", "--policy", "smolvla-libero", "--device", "meta", "--mode", mode, "--vad", "8,32,10",
                    "--json", "--results", str(tmp_path / "p.sqlite"))
        assert p.returncode == 0, p.stderr
        got[mode] = round(_backbone(profile_docs(p.stdout)[1]), 1)
    assert got == {"no-kv-synthesis": 91.9, "exits": 23.0}
