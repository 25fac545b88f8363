"""The testbed pipeline on a sliver (``--config ci``): every stage runs and leaves its artefact."""

from __future__ import annotations

import json
import subprocess

import pytest
from helpers import CLI, ROOT, cli_env, invoke

# The ci config: one task, 2 episodes per cell; eval budgets (8,8,10) and (8,8,2); exits at 2, 4, 6 on both axes.
AXIS = {(2, 8, 10), (4, 8, 10), (6, 8, 10), (8, 2, 10), (8, 4, 10), (8, 6, 10)}
EXITS = {(8, 8, 10), (8, 8, 2)} | AXIS
KV = {(2, 8, 10), (4, 8, 10), (6, 8, 10)}  # the exits budgets with V < A


def _cells(frame, mode: str) -> dict[tuple, int]:
    rows = frame[frame["mode"] == mode]
    return {tuple(int(x) for x in k): len(g) for k, g in rows.groupby(["V", "A", "D"])}


@pytest.mark.slow
@pytest.mark.timeout(1800)  # two builds, the second finding everything done; 2 shared cores can be slow
def test_ci_build_runs_every_stage_and_the_three_questions(tmp_path):
    env = {**cli_env(), "MUJOCO_GL": "egl"}
    store, plots = tmp_path / "store.sqlite", tmp_path / "plots"
    args = ["testbed", "build", "--config", "ci", "--root", str(tmp_path / "tb"), "--results", str(store),
            "--out", str(plots)]
    result = invoke(*args, cwd=ROOT)  # in this process; lerobot-train still runs as its own process
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    manifest = json.loads((tmp_path / "tb" / "ci" / "build.json").read_text())
    assert list(manifest["stages"]) == ["demos", "train", "distil", "profile", "eval", "truncation", "kv", "compose",
                                        "controllers", "plots"]
    checkpoint = manifest["checkpoint"]
    assert (tmp_path / "tb" / "ci" / "train").exists() and checkpoint.endswith("pretrained_model")
    exits = json.loads((tmp_path / "tb" / "ci" / "distil" / "checkpoints" / "last" / "exits.json").read_text())
    assert exits["vlm_exits"] == [2, 4, 6]

    from eebench.store import ResultsStore

    db = ResultsStore.open(store, create=False)
    episodes = db.episodes(benchmark="metaworld", policy=checkpoint, mode=None)
    joint = tuple(manifest["stages"]["compose"]["output"]["joint"])
    assert _cells(episodes, "exits") == {b: 2 for b in EXITS | {joint}}  # 1 task x 2 episodes (seeds 1000, 1001)
    assert set(episodes["seed"]) == {1000, 1001} and set(episodes["step_limit"]) == {5}
    assert _cells(episodes, "truncate") == {b: 2 for b in AXIS}
    assert _cells(episodes, "no-kv-synthesis") == {b: 2 for b in KV}
    for mode, budgets in (("exits", EXITS), ("no-kv-synthesis", KV)):
        have = db.profiles(policy=checkpoint, mode=mode)
        assert budgets <= set(zip(have["V"], have["A"], have["D"])), mode

    reports = tmp_path / "tb" / "ci" / "report"
    kv = json.loads((reports / "ablation_kv.json").read_text())
    assert [r["V"] for r in kv["rows"]] == [2, 4, 6] and all(r["pairs"] == 2 for r in kv["rows"])
    truncation = json.loads((reports / "truncation.json").read_text())
    assert {(r["V"], r["A"], r["D"]) for r in truncation["rows"]} == AXIS
    assert json.loads((reports / "compose.json").read_text())["joint"]["budget"] == list(joint)
    # the controller's episodes, and a profile of every budget it ran, so its cost per chunk is known
    ran = db.episodes(benchmark="metaworld", policy=checkpoint, controller=None)
    ran = ran[ran["controller"].str.startswith("adaptive-steps:")]
    # calibrated on the demos' held-out frames at three target costs (two may share a threshold)
    calibrated = manifest["stages"]["controllers"]["output"]["calibrated"]
    specs = set(ran["controller"])
    assert {c["target_cost"] for c in calibrated} == {0.3, 0.5, 0.7}
    assert specs == {c["evaluated_as"] for c in calibrated}
    assert all(",target=" in s and ",dataset=demos@" in s for s in specs)
    assert len(ran) == 2 * len(specs) and all(ran["chunks"] > 0)
    budgets_run = {tuple(map(int, b.split(","))) for b in manifest["stages"]["controllers"]["output"]["budgets_run"]}
    assert {(8, 8, 1), (8, 8, 2)} <= budgets_run <= {(8, 8, 1), (8, 8, 2), (8, 8, 10)}  # the ladder 1-2-10
    have = db.profiles(policy=checkpoint, mode="exits")
    assert budgets_run <= set(zip(have["V"], have["A"], have["D"]))
    controllers = json.loads((reports / "controllers.json").read_text())
    rows = [r for r in controllers["rows"] if r["kind"] == "controller"]
    assert {r["name"] for r in rows} == specs
    assert all(r["episodes"] == 2 and 0 < r["gflops_per_chunk"] <= r["gflops_naive_per_chunk"] for r in rows)
    best = json.loads((reports / "best_held_out.json").read_text())
    assert best["in_sample"]["n"] == best["held_out"]["n"] == 2
    for name in ("truncation", "ablation_kv", "compose", "best_held_out", "controllers"):
        assert (reports / f"{name}.md").read_text().startswith("| ")
    names = [path.split("/")[-1] for path in manifest["plots"]]
    assert any(n.startswith("truncation_") for n in names) and any(n.startswith("heatmap_") for n in names)
    assert any(n.startswith("controllers_") for n in names)
    for name in names:
        assert (plots / name).stat().st_size > 10_000

    report = tmp_path / "testbed_ci.md"
    made = subprocess.run([*CLI[:1], "benchmarks/testbed_report.py", "--config", "ci", "--root", str(tmp_path / "tb"),
                           "--results", str(store), "--out", str(report)], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)
    assert made.returncode == 0, made.stderr[-3000:]
    text = report.read_text()
    for title in ("Early exits vs layer truncation", "KV-cache synthesis", "Base and joint budget", "held-out",
                  "Compute controllers"):
        assert title in text

    # a second build finds every stage done and adds nothing
    counts = {t: db.count(t) for t in ("episodes", "profile_records")}
    again = invoke(*args, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    db = ResultsStore.open(store, create=False)
    assert {t: db.count(t) for t in counts} == counts


def test_a_later_stage_keeps_the_full_budget_profile_of_the_first(tmp_path):
    """profile_budgets profiles the full budget first as its reference; a later stage's profile run
    must not replace the full budget's record that the `profile` stage measured beside the others."""
    from eebench.policies.exited import ExitedPolicy
    from eebench.store import ResultsStore
    from eebench.testbed.build import CONFIGS, _profile_missing

    store, config = str(tmp_path / "store.sqlite"), CONFIGS["ci"]
    policy_id = ExitedPolicy.load("smolvla-tiny", meta=True).policy_id()

    def runs() -> dict:
        with ResultsStore.open(store) as s:
            rows = s.profiles(policy_id=policy_id)
        return {(int(v), int(a), int(d)): int(r) for v, a, d, r in zip(rows["V"], rows["A"], rows["D"], rows["run_id"])}

    assert _profile_missing(store, "smolvla-tiny", policy_id, None, ["8,8,10", "8,8,2"], "exits", config) == 2
    first = runs()
    assert _profile_missing(store, "smolvla-tiny", policy_id, None, ["8,8,1"], "exits", config) == 3
    later = runs()
    assert later[(8, 8, 10)] == later[(8, 8, 2)] == first[(8, 8, 10)]
    assert later[(8, 8, 1)] != first[(8, 8, 10)]
