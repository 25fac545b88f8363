"""The ablation and composition analyses: cores against independent computations, the truncation
figure's content, and the commands through the real CLI (missing episodes: one line, exit 2)."""

from __future__ import annotations

import json
import random
import re

import numpy as np
import pandas as pd
import pytest
from analysis_data import FULL, TASKS, make_store
from helpers import invoke

from eebench.analysis import compose as co
from eebench.analysis import kv
from eebench.analysis import truncation as tr


def random_episodes(cells, seeds=range(1000, 1008), seed=0) -> pd.DataFrame:
    rng = random.Random(seed)
    rows = [dict(task=t, V=b[0], A=b[1], D=b[2], mode=m, seed=s, success=rng.random() < 0.6)
            for b, m in cells for _, t in TASKS for s in seeds]
    return pd.DataFrame(rows)


TRUNC_CELLS = [(FULL, "exits"), *(((d, 16, 10), m) for d in (4, 8) for m in ("exits", "truncate")),
               *(((16, d, 10), m) for d in (8,) for m in ("exits", "truncate"))]


def test_truncation_table_equals_mean_over_tasks():
    ep = random_episodes(TRUNC_CELLS)
    table = tr.truncation_table(ep, FULL)
    assert [(r.axis, r.depth) for r in table.itertuples()] == [("V", 4), ("V", 8), ("A", 8)]
    for r in table.itertuples():
        for mode in ("exits", "truncate"):
            per_task = [np.mean([x.success for x in ep.itertuples() if x.task == t and x.mode == mode
                                 and (x.V, x.A, x.D) == (r.V, r.A, r.D)]) for _, t in TASKS]
            assert getattr(r, f"{mode}_rate") == pytest.approx(np.mean(per_task))
            assert getattr(r, f"{mode}_ci_low") < getattr(r, f"{mode}_rate") < getattr(r, f"{mode}_ci_high")
        assert r.gap == pytest.approx(r.exits_rate - r.truncate_rate)
    assert tr.gaps(ep, FULL) == []


def test_truncation_gaps_name_the_missing_mode():
    ep = random_episodes([c for c in TRUNC_CELLS if c != ((4, 16, 10), "truncate")])
    (gap,) = tr.gaps(ep, FULL)
    assert gap.mode == "truncate" and gap.budgets == ((4, 16, 10),) and set(gap.tasks) == {t for _, t in TASKS}


def test_truncation_figure_plots_the_table():
    from matplotlib.text import Annotation

    from eebench.plots.style import MIN_FONT_PT, MODE_STYLE, close, text_artists

    ep = random_episodes(TRUNC_CELLS)
    table, ref = tr.truncation_table(ep, FULL), tr.full_reference(ep, FULL)
    fig = tr.draw_truncation(table, ref, FULL, "p on metaworld: early exits vs layer truncation")
    try:
        fig.canvas.draw()
        for ax, axis in zip(fig.axes, ("V", "A")):
            part = table[table["axis"] == axis].sort_values("depth")
            lines = {ln.get_label(): ln for ln in ax.get_lines()}
            curves = {c.get_label(): c.lines[0] for c in ax.containers}  # errorbar: (data line, caps, bars)
            for mode in ("exits", "truncate"):
                line = curves[MODE_STYLE[mode][2]]
                np.testing.assert_allclose(line.get_xdata(), part["depth"] + tr.DODGE[mode])
                np.testing.assert_allclose(line.get_ydata(), part[f"{mode}_rate"] * 100)
            full_line = lines[f"full depth ({FULL[0]},{FULL[1]},{FULL[2]})"]
            assert full_line.get_linestyle() == "--"
            assert np.allclose(full_line.get_ydata(), ref["rate"] * 100)
            gaps = sorted(t.get_text() for t in ax.texts if isinstance(t, Annotation))
            assert gaps == sorted(f"{g * 100:+.0f} pp" for g in part["gap"])
            assert ax.get_ylabel() == "mean success over tasks (%)" and "layers" in ax.get_xlabel()
        assert min(t.get_fontsize() for t in text_artists(fig)) >= MIN_FONT_PT
    finally:
        close(fig)


def test_paired_delta_against_a_direct_count():
    cells = [((8, 16, 10), "exits"), ((8, 16, 10), "no-kv-synthesis")]
    ep = random_episodes(cells, seed=4)
    ep = ep[~((ep["mode"] == "no-kv-synthesis") & (ep["seed"] == 1007))]  # an unpaired seed is left out
    got = kv.paired_delta(ep, (8, 16, 10))
    diffs = []
    for _, t in TASKS:
        for s in range(1000, 1007):
            w = ep[(ep.task == t) & (ep.seed == s) & (ep["mode"] == "exits")]["success"].item()
            wo = ep[(ep.task == t) & (ep.seed == s) & (ep["mode"] == "no-kv-synthesis")]["success"].item()
            diffs.append(int(w) - int(wo))
    assert got["pairs"] == len(diffs) == 21
    assert got["delta_sr"] == pytest.approx(np.mean(diffs))
    assert got["delta_ci_low"] <= got["delta_sr"] <= got["delta_ci_high"]


@pytest.mark.parametrize("table,expected", [
    ((1, 1, 7, 12), (-0.5069, -0.0256)),  # Fagerland, Lydersen & Laake: Bentur et al. (2009)
    ((59, 6, 16, 80), (-0.1186, -0.0046)),  # ... Cavo et al. (2012)
    ((1, 0, 0, 1), (-0.5734, 0.5734)),
])
def test_newcombe_interval_reference_values(table, expected):
    low, high = kv.paired_difference_interval(*table)
    assert (round(low, 4), round(high, 4)) == expected


def test_compose_rules():
    rates = pd.DataFrame({"V": [16, 8, 4, 16, 16, 16], "A": [16, 16, 16, 8, 16, 16], "D": [10, 10, 10, 10, 5, 2],
                          "n": [30] * 6, "successes": [18, 15, 17, 19, 9, 18]})
    # full 18/30 = 60%, its Wilson interval starts at 42.3%: V4 (56.7%) is the cheapest V within it;
    # D5 (30%) is not, D2 (60%) is
    assert co.compose_budget(rates, FULL).points == {"V": (4, 16, 10), "A": (16, 8, 10), "D": (16, 16, 2)}
    assert co.compose_budget(rates, FULL).joint == (4, 8, 2)
    assert co.compose_budget(rates, FULL, "at-least-full").joint == (16, 8, 2)
    assert co.compose_budget(rates, FULL, "best").joint == (16, 8, 2)


# ---- through the real CLI ------------------------------------------------------------------


def cli(store, *args):
    return invoke(*args, "--results", store)


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eebench: error: ") and "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_ablation_truncation_cli(tmp_path):
    missing = make_store(tmp_path / "m.sqlite", [c for c in TRUNC_CELLS if c[1] != "truncate"])
    proc = cli(missing, "ablation", "truncation", "metaworld", "--out", str(tmp_path / "p"))
    assert_one_line_error(proc, "truncate episodes", "eebench eval --policy smolvla-metaworld --benchmark metaworld",
                          "--vad 8,16,10 --vad 4,16,10", "--mode truncate", "--episodes 6 --seed 1000",
                          "--render fast --image-size 64")
    assert not (tmp_path / "p").exists()
    full = make_store(tmp_path / "f.sqlite", TRUNC_CELLS)
    proc = cli(full, "ablation", "truncation", "metaworld", "--out", str(tmp_path / "p"), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [(r["axis"], r["depth"]) for r in doc["rows"]] == [("V", 4), ("V", 8), ("A", 8)]
    assert sorted(p.rsplit(".", 1)[1] for p in doc["files"]) == ["pdf", "png"]
    outs = {}
    for columns in ("200", "80"):  # the table's own width fits 80 columns: nothing folded at 80 either
        text = invoke("ablation", "truncation", "metaworld", "--out", str(tmp_path / "p"), "--results", full,
                      env={"COLUMNS": columns})
        assert text.returncode == 0 and "gap_pp" in text.stdout
        table = [line for line in text.stdout.splitlines() if not line.startswith("wrote ")]
        assert max(map(len, table)) <= 80, text.stdout
        outs[columns] = text.stdout
    assert outs["80"] == outs["200"] and "axis V" in outs["80"] and "(4,16,10)" in outs["80"].split()


KV_CELLS = [(FULL, "exits"), *(((v, 16, 10), m) for v in (4, 8) for m in ("exits", "no-kv-synthesis"))]
KV_PROFILES = [(FULL, "exits"), *(((v, 16, 10), m) for v in (4, 8) for m in ("exits", "no-kv-synthesis"))]


def test_ablation_kv_cli(tmp_path):
    no_profiles = make_store(tmp_path / "m.sqlite", KV_CELLS)
    assert_one_line_error(cli(no_profiles, "ablation", "kv", "metaworld", "--json"),
                          "no-kv-synthesis profiles at (4,16,10), (8,16,10)",
                          "eebench profile --policy smolvla-metaworld --vad 4,16,10 --vad 8,16,10 --mode "
                          "no-kv-synthesis")
    store = make_store(tmp_path / "f.sqlite", KV_CELLS, KV_PROFILES)
    proc = cli(store, "ablation", "kv", "metaworld", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["rows"]
    assert [r["V"] for r in rows] == [4, 8]
    for r in rows:  # the store's made-up breakdown: backbone 2 GFLOPs per layer that runs
        assert r["vlm_gflops_without"] == 32.0 and r["vlm_gflops_with"] == 2.0 * r["V"]
        assert r["vlm_speedup_x"] == pytest.approx(16 / r["V"])
        assert r["vla_saving_pct"] == pytest.approx(
            (r["vla_gflops_without"] - r["vla_gflops_with"]) / r["vla_gflops_without"] * 100
        )
        assert r["pairs"] == 6 * len(TASKS)
    assert cli(store, "ablation", "kv", "metaworld").returncode == 0


def test_tiny_costs_are_not_shown_as_zero(tmp_path):
    """A tiny policy's GFLOPs (thousandths) keep 3 significant figures in every text table."""
    from eebench.cli.render import gflops_text

    scale = 1e-5  # the full budget: 162e-5 GFLOPs, "0.00" at two decimals
    store = make_store(tmp_path / "s.sqlite", KV_CELLS, KV_PROFILES, gflops_scale=scale)
    full = gflops_text((100 + 2 * 16 + 3 * 10) * scale)
    assert full == "0.00162"
    kv_text = cli(store, "ablation", "kv", "metaworld")
    assert kv_text.returncode == 0, kv_text.stderr
    # V=4: the VLM's 32e-5 -> 8e-5 GFLOPs; the whole call without synthesis (all 16 layers) -> with (4 run, 12
    # synthesised)
    without, with_ = (100 + 32 + 30) * scale, (100 + 8 + 1.2 + 30) * scale
    assert f"{gflops_text(32 * scale)}->{gflops_text(8 * scale)}" in kv_text.stdout
    assert f"{gflops_text(without)}->{gflops_text(with_)}" in kv_text.stdout
    assert not re.search(r"(?<![\d.])0(\.0+)?->0(\.0+)?(?![\d.])", kv_text.stdout)  # e.g. "0->0", "0.0->0.0"
    for command in (["results", "summary", "metaworld"], ["best", "metaworld"], ["compose", "metaworld"],
                    ["controllers", "metaworld", "--no-plot"]):
        proc = cli(store, *command)
        assert proc.returncode == 0, proc.stderr
        assert full in proc.stdout, (command, proc.stdout)


def test_compose_says_which_profile_is_missing(tmp_path):
    """No profile of the joint budget: the reduction is unknown (not '-nan%') and the profile line is given."""
    cells = [(FULL, "exits"), ((8, 16, 10), "exits"), ((16, 8, 10), "exits"), ((16, 16, 3), "exits")]
    store = make_store(tmp_path / "s.sqlite", [*cells, ((8, 8, 3), "exits")], cells, episodes=4, wins=lambda *a: True)
    proc = cli(store, "compose", "metaworld", "--rule", "within-full-ci")  # the rule whose joint lacks a profile
    assert proc.returncode == 0, proc.stderr
    (line,) = [x for x in proc.stdout.splitlines() if x.startswith("joint vs base")]
    assert line == ("joint vs base: success +0.0 pp, latency and GFLOPs reduction unknown: (8,8,3) has no profile "
                    "(measure it: eebench profile --policy smolvla-metaworld --vad 8,8,3 --mode exits --device cpu "
                    f"--results {store})")  # the same store, so the profile lands beside the episodes
    profiled = make_store(tmp_path / "p.sqlite", [*cells, ((8, 8, 3), "exits")], [*cells, ((8, 8, 3), "exits")],
                          episodes=4, wins=lambda *a: True)
    assert (
        "joint vs base: success +0.0 pp, latency -"
        in cli(profiled, "compose", "metaworld", "--rule", "within-full-ci").stdout
    )


def test_compose_cli(tmp_path):
    cells = [(FULL, "exits"), ((8, 16, 10), "exits"), ((16, 8, 10), "exits"), ((16, 16, 3), "exits")]
    # every point as good as full: each axis takes its cheapest point, and (8,8,3) was never evaluated
    store = make_store(tmp_path / "s.sqlite", cells, episodes=8, wins=lambda *a: True)
    assert_one_line_error(
        cli(store, "compose", "metaworld", "--rule", "within-full-ci"),
        "(8,8,3) has no episodes on 3 task(s)",
        "eebench eval --policy smolvla-metaworld --benchmark metaworld",
        "--vad 8,8,3 --mode exits",
        "--episodes 8 --seed 1000",
        "--run",
    )
    joint_store = make_store(tmp_path / "j.sqlite", [*cells, *(((v, a, d), "exits") for v in (8, 16) for a in (8, 16)
                                                                for d in (3, 10))], episodes=8)
    proc = cli(joint_store, "compose", "metaworld", "--held-out", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert {"in_sample", "held_out", "base", "joint", "rule_text"} <= set(doc)
    assert doc["base"]["budget"] == list(FULL) and doc["joint"]["budget"] == doc["joint"]["budget"]
    assert doc["in_sample"]["n"] == doc["held_out"]["n"] == 8 * len(TASKS)
    assert "in-sample" in cli(joint_store, "compose", "metaworld").stdout


def test_compose_run_evaluates_the_missing_joint_budget(tmp_path):
    """--run evaluates the joint budget with the stored episodes' conditions (policy, look, seeds,
    step limit), and the table then comes from the new episodes."""
    from eebench.budget import Budget
    from eebench.policies.presets import get_preset
    from eebench.store import EpisodeRecord, ResultsStore

    path = tmp_path / "tiny.sqlite"
    full, point = (8, 8, 10), {(4, 8, 10), (8, 4, 10), (8, 8, 3)}
    weights = get_preset("smolvla-tiny").fingerprint()  # the identity the --run evaluation records
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy="smolvla-tiny", device="cpu", extra={"max_steps": 5},
                              argv=["eebench", "eval", "--policy", "smolvla-tiny", "--max-steps", "5"])
        store.add_episodes(run, [
            EpisodeRecord("smolvla-tiny", "none", "metaworld", "easy", "reach-v3", Budget(*b), e, 1000 + e,
                          True, 5, 0.0, 1.0, render="fast@32", step_limit=5, policy_id=weights)
            for b in [full, *point] for e in range(2)])
        store.finish_run(run, "ok")
    proc = cli(path, "compose", "metaworld", "--rule", "within-full-ci")
    assert_one_line_error(proc, "(4,4,3)", "--vad 4,4,3", "--max-steps 5", "--render fast --image-size 32", "--run")
    proc = cli(path, "compose", "metaworld", "--rule", "within-full-ci", "--run", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["joint"]["budget"] == [4, 4, 3] and doc["joint"]["n"] == 2


def test_compose_run_on_a_sweep_store_keeps_the_base_step_limit_and_resumes(tmp_path):
    """A sweep records its episodes' limits as ``step_limits`` (no ``max_steps``): compose --run evaluates
    the joint budget at the base's step limit, its printed commands carry that limit and the store, and
    after an interrupt that kept 1 of the base's 2 joint episodes it evaluates the other one."""
    from eebench.budget import Budget
    from eebench.policies.presets import get_preset
    from eebench.store import EpisodeRecord, ResultsStore

    path = tmp_path / "sweep.sqlite"
    full, points, joint = (8, 8, 10), [(4, 8, 10), (8, 4, 10), (8, 8, 3)], (4, 4, 3)
    weights = get_preset("smolvla-tiny").fingerprint()
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy="smolvla-tiny", exits_id="untrained", device="cpu",
                              argv=["eebench", "sweep", "mine.toml"],
                              extra={"sweep": {"max_steps": 5}, "step_limits": {"reach-v3": 5}})
        store.add_episodes(run, [
            EpisodeRecord("smolvla-tiny", "untrained", "metaworld", "easy", "reach-v3", Budget(*b), e, 1000 + e,
                          True, 5, 0.0, 1.0, render="fast@32", mode="exits", step_limit=5, policy_id=weights)
            for b, e in [(b, e) for b in [full, *points] for e in range(2)] + [(joint, 0)]])
        store.finish_run(run, "ok")
    proc = cli(path, "compose", "metaworld", "--rule", "within-full-ci")
    assert_one_line_error(proc, "(4,4,3) has fewer episodes than the base", "--vad 4,4,3", "--max-steps 5",
                          f"--results {path}", "--step-limit 5 --rule within-full-ci", "--run")
    proc = cli(path, "compose", "metaworld", "--rule", "within-full-ci", "--run", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["joint"]["budget"] == list(joint) and doc["joint"]["n"] == doc["base"]["n"] == 2
    import sqlite3
    from contextlib import closing

    with closing(sqlite3.connect(path)) as conn:
        limits = conn.execute("SELECT DISTINCT step_limit FROM episodes").fetchall()
    assert limits == [(5,)]


@pytest.mark.parametrize("kept", [True, False], ids=["path-kept", "path-unknown"])
def test_compose_run_uses_the_scopes_exits_or_refuses(tmp_path, kept):
    """The eval runs keep their exits folder (run extra ``exits``), which compose --run and the
    printed commands reuse; a store whose runs do not say it gets --exits DIR asked for, and
    --run refuses rather than evaluate with the policy's untrained exits."""
    from analysis_data import POLICY, TASKS

    from eebench.analysis.commands import eval_command
    from eebench.analysis.scope import ScopeOptions
    from eebench.budget import Budget
    from eebench.store import EpisodeRecord, ResultsStore

    path, exits = tmp_path / "s.sqlite", str(tmp_path / "exits")
    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy=POLICY, exits_id="exits:abc", device="cpu",
                              argv=["eebench", "testbed", "build"],
                              extra={"max_steps": 10, **({"exits": exits} if kept else {})})
        store.add_episodes(run, [EpisodeRecord(POLICY, "exits:abc", "metaworld", group, task, Budget(*b), e, 1000 + e,
                                               e % 2 == 0, 10, 1.0, 5.0, render="fast@64", mode="exits")
                                 for b in (FULL, (FULL[0], FULL[1], 2)) for group, task in TASKS for e in range(4)])
        store.finish_run(run, "ok")
    with ResultsStore.open(path, create=False) as store:
        found = co.compose_in_store(store, "metaworld", ScopeOptions(), "paired-non-inferior", "gflops", 0.05)
    assert found.context.exits == (exits if kept else None) and found.context.exits_unknown is (not kept)
    line = eval_command(found.context, [(4, 16, 10)], "exits", ["reach-v3"])
    assert (f"--exits {exits}" if kept else "--exits DIR") in line
