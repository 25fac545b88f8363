"""The CLI end to end on real stores: results, pareto, heatmap, best; one-line errors; no torch."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import invoke
from storedata import write_eval_info
from typer.testing import CliRunner

from eebench.cli import app

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


def cli(*args, env=None):
    return runner.invoke(app, list(map(str, args)), env=env, catch_exceptions=False)


def eebench(*args, cwd=ROOT, env=None):
    """The real entry point, in this process (one-line errors are printed by main())."""
    return invoke(*args, env=env, cwd=cwd)


def test_results_runs_summary_export(small_store, tmp_path):
    out = cli("results", "runs", "--results", small_store, "--json")
    runs = json.loads(out.stdout)
    assert [r["kind"] for r in runs] == ["eval", "profile"] and runs[0]["n_episodes"] == 8 * 8 * 6
    summary = json.loads(
        cli("results", "summary", "metaworld", "--by", "group", "--results", small_store, "--json").stdout
    )
    assert {r["group"] for r in summary} == {"easy", "medium", "hard", "very_hard"}
    full_easy = [r for r in summary if r["group"] == "easy" and r["budget"] == "Full (16,16,10)"][0]
    assert full_easy["ci_low"] <= full_easy["rate"] <= full_easy["ci_high"] and full_easy["gflops"] > 0
    table = cli("results", "summary", "metaworld", "--by", "task", "--results", small_store)
    assert "Wilson" in table.stdout and "button-press" in table.stdout
    for fmt in ("csv", "parquet", "json"):
        target = tmp_path / f"episodes.{fmt}"
        res = cli("results", "export", target, "--results", small_store)
        assert f"wrote {8 * 8 * 6} episodes rows" in res.stdout
    import pandas as pd

    assert len(pd.read_parquet(tmp_path / "episodes.parquet")) == 384
    assert len(pd.read_csv(tmp_path / "episodes.csv")) == 384
    assert len(json.loads((tmp_path / "episodes.json").read_text())) == 384
    cli(
        "results",
        "export",
        tmp_path / "summary.csv",
        "--table",
        "summary",
        "--benchmark",
        "metaworld",
        "--results",
        small_store,
    )
    assert {"task", "rate", "ci_low", "latency_ms"} <= set(pd.read_csv(tmp_path / "summary.csv").columns)


def test_import_then_summary_via_env(tmp_path):
    info = write_eval_info(
        tmp_path / "eval_info.json", [("easy", 23, [True, True, False, True]), ("hard", 0, [False] * 4)]
    )
    store = tmp_path / "env.sqlite"
    env = {"EEBENCH_RESULTS": str(store)}
    res = cli("results", "import", info, "--policy", "smolvla-metaworld", "--vad", "16,16,10", "--json", env=env)
    assert json.loads(res.stdout)["new_episodes"] == 8
    rows = json.loads(cli("results", "summary", "metaworld", "--by", "task", "--json", env=env).stdout)
    assert {r["task"]: r["successes"] for r in rows} == {"reach-v3": 3, "assembly-v3": 0}
    runs = json.loads(cli("results", "runs", "--kind", "import", "--json", env=env).stdout)
    assert runs[0]["kind"] == "import" and "eval_info.json" in runs[0]["extra"]


def test_plots_and_best(small_store, tmp_path):
    out_dir = tmp_path / "plots"
    res = cli("pareto", "metaworld", "--metric", "latency", "--results", small_store, "--out", out_dir)
    printed = [Path(line.removeprefix("wrote ")) for line in res.stdout.splitlines()]  # every file announced
    assert [p.suffix for p in printed] == [".png", ".pdf"] and all(p.is_file() for p in printed)
    res = cli("heatmap", "metaworld", "--results", small_store, "--out", out_dir)
    assert all(Path(line.removeprefix("wrote ")).is_file() for line in res.stdout.splitlines())
    budget_map = tmp_path / "map.json"
    res = cli("best", "metaworld", "--results", small_store, "--out", budget_map)
    assert "per-task best" in res.stdout and budget_map.is_file()
    doc = json.loads(budget_map.read_text())
    assert len(doc["budgets"]) == 8 and doc["oracle_mean_success"] >= doc["full_mean_success"]
    capped = json.loads(cli("best", "metaworld", "--max-latency-ms", "40", "--results", small_store, "--json").stdout)
    assert capped["caps"] == {"max_latency_ms": 40.0}
    assert all(tuple(b) in {(8, 8, 3)} for b in capped["budgets"].values())  # the only budget under 40 ms


@pytest.mark.parametrize("args,message", [
    (["results", "runs"], "no results store at"),
    (["pareto", "metaworld"], "no results store at"),
    (["results", "import", "missing.json", "--policy", "p", "--vad", "16,16,10"], "no such file: missing.json"),
])
def test_one_line_errors_without_store(tmp_path, args, message):
    res = eebench(*args, cwd=tmp_path, env={"EEBENCH_RESULTS": str(tmp_path / "none.sqlite")})
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and message in res.stderr and "Traceback" not in res.stderr


def test_one_line_errors_on_a_store(small_store, tmp_path):
    empty = tmp_path / "empty.sqlite"
    from eebench.store import ResultsStore

    ResultsStore.open(empty).close()
    for args, message in [
        (["heatmap", "metaworld", "--results", empty], "no episodes in results store"),
        (["best", "metaworl", "--results", small_store], "unknown benchmark 'metaworl' (did you mean 'metaworld'?)"),
        (["pareto", "libero", "--results", small_store], "unknown benchmark 'libero'"),
        (["best", "metaworld", "--policy", "smolvla", "--results", small_store], "unknown policy 'smolvla'"),
    ]:
        res = eebench(*args)
        assert res.returncode == 2, res.stderr
        assert res.stderr.count("\n") == 1 and message in res.stderr, res.stderr


def test_reading_commands_never_import_torch(small_store, tmp_path):
    code = (
        "import sys; from eebench.cli import app; from typer.testing import CliRunner; r = CliRunner();"
        f"r.invoke(app, ['best', 'metaworld', '--results', {str(small_store)!r}], catch_exceptions=False);"
        f"r.invoke(app, ['pareto', 'metaworld', '--results', {str(small_store)!r}, '--out', {str(tmp_path)!r}], "
        "catch_exceptions=False);"
        "from eebench.store import ResultsStore; s = ResultsStore.open(%r); s.finish_run(s.start_run('eval'), 'ok');"
        "print('torch' in sys.modules, 'lerobot' in sys.modules)"
    ) % str(tmp_path / "w.sqlite")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert res.stdout.split()[-2:] == ["False", "False"]


def add_truncation_rows(path: Path) -> None:
    """Truncation episodes (a success at episode 0 only) and profiles (10x the cost) beside the store's exit rows."""
    from eebench.budget import Budget
    from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

    store = ResultsStore.open(path)
    exits = store.episodes(benchmark="metaworld")
    run = store.start_run("eval", policy="smolvla-metaworld")
    store.add_episodes(
        run,
        [
            EpisodeRecord(
                r["policy"],
                r["exits_id"],
                r["benchmark"],
                r["group"],
                r["task"],
                Budget(r["V"], r["A"], r["D"]),
                r["episode"],
                r["seed"],
                r["episode"] == 0,
                r["steps"],
                0.0,
                r["latency_ms"],
                r["render"],
                mode="truncate",
            )
            for r in exits.to_dict("records")
        ],
    )
    prof = store.start_run("profile", policy="smolvla-metaworld")
    for r in store.profiles().to_dict("records"):
        store.add_profile(prof, ProfileRecord(r["policy"], r["exits_id"], Budget(r["V"], r["A"], r["D"]), r["device"],
                                              r["dtype"], gflops_profiler=10 * r["gflops_profiler"],
                                              latency_median_ms=10 * r["latency_median_ms"],
                                              inputs=json.loads(r["inputs"]), mode="truncate"))
    store.close()


def test_a_mode_never_leaks_into_another_modes_report(small_store, tmp_path):
    before = json.loads(cli("results", "summary", "metaworld", "--results", small_store, "--json").stdout)
    add_truncation_rows(small_store)
    exits = json.loads(cli("results", "summary", "metaworld", "--results", small_store, "--json").stdout)
    trunc = json.loads(
        cli("results", "summary", "metaworld", "--mode", "truncate", "--results", small_store, "--json").stdout
    )
    assert exits == before  # the default report is the exits mode's, untouched by the new rows
    assert {r["mode"] for r in exits} == {"exits"} and {r["mode"] for r in trunc} == {"truncate"}
    assert [r["n"] for r in trunc] == [r["n"] for r in exits] and all(r["successes"] == 8 for r in trunc)  # 8 tasks
    assert [r["gflops"] for r in trunc] == pytest.approx([10 * r["gflops"] for r in exits])  # its own profiles
    everything = json.loads(cli("results", "summary", "--mode", "truncate", "--results", small_store, "--json").stdout)
    assert {r["mode"] for r in everything} == {"truncate"}
    best = json.loads(cli("best", "metaworld", "--mode", "truncate", "--results", small_store, "--json").stdout)
    assert best["mode"] == "truncate" and best["oracle_mean_success"] == pytest.approx(
        1 / 6
    )  # 1 of 6 episodes per task
    assert (
        json.loads(cli("best", "metaworld", "--results", small_store, "--json").stdout)["oracle_mean_success"] > 1 / 6
    )
    out = tmp_path / "truncate.csv"
    cli("results", "export", out, "--mode", "truncate", "--results", small_store)
    import pandas as pd

    assert set(pd.read_csv(out)["mode"]) == {"truncate"}
    res = cli(
        "pareto", "metaworld", "--metric", "latency", "--mode", "truncate", "--results", small_store, "--out", tmp_path
    )
    written = [line.removeprefix("wrote ") for line in res.stdout.splitlines() if line.startswith("wrote ")]
    assert written and all("truncate" in Path(p).name for p in written)


def test_results_runs_shows_stale_runs(tmp_path):
    """A run whose process was killed reads 'stale' in `results runs`; a finished one its status."""
    import signal

    path = tmp_path / "s.sqlite"
    code = (f"import os, signal; from eebench.store import ResultsStore; s = ResultsStore.open({str(path)!r});"
            "s.finish_run(s.start_run('eval', policy='done'), 'ok'); s.start_run('eval', policy='killed');"
            "os.kill(os.getpid(), signal.SIGKILL)")
    assert (
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": ""}).returncode
        == -signal.SIGKILL
    )
    runs = json.loads(cli("results", "runs", "--results", path, "--json").stdout)
    assert [(r["policy"], r["status"], r["state"]) for r in runs] == [
        ("done", "ok", "ok"),
        ("killed", "running", "stale"),
    ]
    assert "stale" in cli("results", "runs", "--results", path).stdout


@pytest.fixture(scope="module")
def wide_store(tmp_path_factory) -> Path:
    """The widest cells a Meta-World summary holds: its longest task name and group, 10 episodes,
    a budget that loses every pair to the full one (Δ -100 [-100,-61], p 0.002 per task), costs in the
    thousands of GFLOPs."""
    from eebench.budget import Budget
    from eebench.store import EpisodeRecord, ProfileRecord, ResultsStore

    path = tmp_path_factory.mktemp("wide") / "wide.sqlite"
    store = ResultsStore.open(path)
    run = store.start_run("eval", policy="p", exits_id="none", device="cpu")
    budgets = {(18, 18, 10): lambda e: True, (2, 18, 10): lambda e: False, (18, 2, 1): lambda e: e % 3 == 0}
    store.add_episodes(run, [EpisodeRecord("p", "none", "metaworld", group, task, Budget(*b), e, 1000 + e, win(e),
                                           500, 1.0, 1234.5)
                             for group, task in [("easy", "button-press-topdown-wall-v3"),
                                                 ("very_hard", "disassemble-v3")]
                             for b, win in budgets.items() for e in range(10)])
    for b in budgets:
        store.add_profile(run, ProfileRecord("p", "none", Budget(*b), "cpu", "float32", gflops_profiler=1234.5 * b[0],
                                             latency_median_ms=1234.5))
    store.finish_run(run, "ok")
    store.close()
    return path


@pytest.mark.parametrize("args", [["--by", "task", "--vs", "full"], ["--by", "task"],
                                  ["--by", "budget", "--vs", "full"], ["--by", "group", "--vs", "full"],
                                  ["--by", "group"], ["--by", "budget"]])
def test_summary_fits_80_columns_unfolded(wide_store, args):
    """Every line at most 80 characters on a terminal wider than that (the table's own width: nothing
    was folded to fit) and on one of 80; every task name and budget stays whole on its line."""
    outs = {}
    for columns in ("200", "80"):
        proc = eebench("results", "summary", "metaworld", *args, "--results", wide_store, env={"COLUMNS": columns})
        assert proc.returncode == 0, proc.stderr
        lines = proc.stdout.splitlines()
        assert max(len(line) for line in lines) <= 80, "\n".join(line for line in lines if len(line) > 80)
        outs[columns] = proc.stdout
    assert outs["80"] == outs["200"]  # nothing folded at 80 either
    words = outs["80"].split()
    assert "(2,18,10)" in outs["80"] and "(18,2,1)" in words
    if args[1] == "task":  # each task on a line of its own above its budgets
        assert {"button-press-topdown-wall-v3", "disassemble-v3"} <= set(words) and "task / budget" in outs["80"]
    if "--vs" in args:
        assert "-100 [-100," in outs["80"] and ("0.002" if args[1] != "budget" else "<0.001") in words


# --- imports check every field -----------------------------------------------------------------

def _vla_eval_doc() -> dict:
    """A vla-eval results file as vla-eval 0.8 writes it: two LIBERO episodes at step limit 5."""
    def episode(i: int, success: bool) -> dict:
        return {"episode_id": i, "metrics": {"success": success}, "steps": 3 + i, "suite": "libero_spatial",
                "task_id": 0, "episode_idx": i}

    return {"benchmark": "libero_spatial", "harness_version": "0.8.0",
            "config": {"benchmark": "vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark", "max_steps": 5,
                       "params": {}},
            "tasks": [{"task": "t0", "episodes": [episode(0, True), episode(1, False)]}]}


def _edit(path: str, value):
    """A copy of the file's document with the field at ``path`` (dots; ``-`` deletes it) set to ``value``."""
    def edited(doc):
        *parents, last = path.split(".")
        node = doc
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if value == "-":
            del node[last]
        elif isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
        return doc
    return edited


EP = "tasks.0.episodes.0"
BAD_VLA_EVAL = [
    ("tasks-of-numbers", _edit("tasks", [1, 2]), ["tasks[0]", "not an object"]),
    ("episodes-a-number", _edit("tasks.0.episodes", 7), ["tasks[0].episodes", "not a list"]),
    ("episode-a-string", _edit("tasks.0.episodes", ["x"]), ["tasks[0].episodes[0]", "not an episode"]),
    ("no-episode-id", _edit(f"{EP}.episode_id", "-"), ["tasks[0].episodes[0].episode_id is missing"]),
    ("episode-id-text", _edit(f"{EP}.episode_id", "abc"), ["episode_id is 'abc'"]),
    ("episode-id-negative", _edit(f"{EP}.episode_id", -5), ["episode_id is -5"]),
    ("episode-id-twice", _edit("tasks.0.episodes.1.episode_id", 0), ["episodes[1].episode_id 0", "twice"]),
    ("max-steps-text", _edit("config.max_steps", "abc"), ["config.max_steps is 'abc'"]),
    ("max-steps-negative", _edit("config.max_steps", -3), ["config.max_steps is -3"]),
    ("metrics-text", _edit(f"{EP}.metrics", "yes"), ["episodes[0].metrics is 'yes'"]),
    ("success-text", _edit(f"{EP}.metrics.success", "false"), ["metrics.success is 'false'", "true or false"]),
    ("steps-text", _edit(f"{EP}.steps", "7"), ["episodes[0].steps is '7'"]),
    ("steps-past-limit", _edit(f"{EP}.steps", 999), ["steps is 999", "0..5"]),
    ("deep", lambda doc: "[" * 200_000 + "]" * 200_000, ["nested deeper than"]),
]
BAD_LEROBOT_EVAL = [
    ("rewards-fewer-than-successes", _edit("per_task.0.metrics.sum_rewards", [1.0]),
     ["per_task[0].metrics.sum_rewards is 1 values for 3 successes"]),
    ("success-text", _edit("per_task.0.metrics.successes.1", "false"), ["per_task[0].metrics.successes[1]"]),
    ("reward-text", _edit("per_task.0.metrics.sum_rewards.0", "1.0"), ["sum_rewards[0] is '1.0'"]),
    ("reward-infinite", lambda doc: json.dumps(doc).replace('"sum_rewards": [10.0', '"sum_rewards": [Infinity'),
     ["sum_rewards[0] is inf"]),
    ("task-id-text", _edit("per_task.0.task_id", "abc"), ["per_task[0].task_id is 'abc'"]),
    ("task-twice", _edit("per_task.1", {"task_group": "easy", "task_id": 23,
                                        "metrics": {"successes": [True]}}), ["per_task[1]", "again"]),
    ("task-twice-by-name", _edit("per_task.1", {"task_group": "reach-v3", "task_id": 0,
                                                "metrics": {"successes": [True]}}), ["per_task[1]", "reach-v3 again"]),
    ("deep", lambda doc: '{"per_task": ' + "[" * 200_000 + "]" * 200_000 + "}", ["nested deeper than"]),
]


def _import_refused(tmp_path, doc, fmt: str, words: list[str]) -> None:
    """``results import`` of ``doc`` is one line naming the file and the words, exit 2, no store written."""
    path = tmp_path / "results.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    store = tmp_path / "new.sqlite"
    res = eebench("results", "import", path, "--format", fmt, "--policy", "someones-model", "--vad", "16,16,10",
                  "--results", store)
    lines = res.stderr.splitlines()
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert str(path) in lines[0] and all(w in lines[0] for w in words), lines[0]
    assert not store.exists()


@pytest.mark.parametrize("edit,words", [c[1:] for c in BAD_VLA_EVAL], ids=[c[0] for c in BAD_VLA_EVAL])
def test_vla_eval_import_refuses_each_bad_field(tmp_path, edit, words):
    _import_refused(tmp_path, edit(_vla_eval_doc()), "vla-eval", words)


@pytest.mark.parametrize("edit,words", [c[1:] for c in BAD_LEROBOT_EVAL], ids=[c[0] for c in BAD_LEROBOT_EVAL])
def test_lerobot_eval_import_refuses_each_bad_field(tmp_path, edit, words):
    info = write_eval_info(tmp_path / "good.json", [("easy", 23, [True, False, True]), ("hard", 0, [False])])
    _import_refused(tmp_path, edit(json.loads(info.read_text())), "lerobot-eval", words)


def test_vla_eval_import_stores_its_fields_typed(tmp_path):
    path = tmp_path / "libero_spatial_aggregate.json"
    path.write_text(json.dumps(_vla_eval_doc()))
    store = tmp_path / "s.sqlite"
    res = eebench("results", "import", path, "--format", "vla-eval", "--policy", "someones-model", "--vad",
                  "16,16,10", "--results", store, "--json")
    assert res.returncode == 0 and json.loads(res.stdout)["new_episodes"] == 2, res.stderr
    import sqlite3
    from contextlib import closing

    with closing(sqlite3.connect(store)) as conn:
        rows = conn.execute("SELECT episode, typeof(steps), steps, success, step_limit FROM episodes "
                            "ORDER BY episode").fetchall()
    assert rows == [(0, "integer", 3, 1, 5), (1, "integer", 4, 0, 5)]


def test_store_refuses_a_wrongly_typed_episode(tmp_path):
    from eebench.budget import Budget
    from eebench.store import EpisodeRecord, ResultsStore

    with ResultsStore.open(tmp_path / "s.sqlite") as store:
        run = store.start_run("import")
        good = EpisodeRecord("p", "none", "metaworld", "easy", "reach-v3", Budget(16, 16, 10), 0, 1000, True, steps=3)
        for field, value in [("steps", "3"), ("success", "false"), ("reward", "1.5"), ("episode", 1.0)]:
            with pytest.raises(TypeError, match=field):
                store.add_episodes(run, [good, EpisodeRecord(**{**good.__dict__, field: value})])
        assert store.count("episodes") == 0


def test_an_interrupted_export_writes_nothing(small_store, tmp_path, monkeypatch):
    """Ctrl-C while a table is read, or once lerobot-eval files are half written: one line, exit 130,
    and neither the file nor the -o folder is left."""
    import eebench.lerobot_export as le
    from eebench.store import ResultsStore

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    line = ["eebench: interrupted by SIGINT: nothing written (run the same command again)"]
    with monkeypatch.context() as m:
        m.setattr(ResultsStore, "episodes", interrupt)
        res = eebench("results", "export", tmp_path / "out.csv", "--results", small_store)
    assert res.returncode == 130 and res.stderr.strip().splitlines() == line, res.stderr
    real = le.export_scope

    def write_then_interrupt(scope, out_dir):
        assert real(scope, out_dir)
        raise KeyboardInterrupt

    monkeypatch.setattr(le, "export_scope", write_then_interrupt)
    res = eebench("results", "export", "--format", "lerobot-eval", "-o", tmp_path / "le", "--results", small_store)
    assert res.returncode == 130 and res.stderr.strip().splitlines() == line, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("small.sqlite")) == []
