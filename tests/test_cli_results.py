"""The CLI end to end on real stores: results, pareto, heatmap, best; one-line errors; no torch."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from eebench.cli import app
from storedata import write_eval_info

ROOT = Path(__file__).resolve().parent.parent
runner = CliRunner()


def cli(*args, env=None):
    return runner.invoke(app, list(map(str, args)), env=env, catch_exceptions=False)


def eebench(*args, cwd=ROOT, env=None):
    """The real entry point in a subprocess (one-line errors are printed by main())."""
    import os

    return subprocess.run([sys.executable, "-m", "eebench", *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})


def test_results_runs_summary_export(small_store, tmp_path):
    out = cli("results", "runs", "--results", small_store, "--json")
    runs = json.loads(out.stdout)
    assert [r["kind"] for r in runs] == ["eval", "profile"] and runs[0]["n_episodes"] == 8 * 8 * 6
    summary = json.loads(cli("results", "summary", "metaworld", "--by", "group", "--results", small_store, "--json").stdout)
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
    cli("results", "export", tmp_path / "summary.csv", "--table", "summary", "--benchmark", "metaworld", "--results", small_store)
    assert {"task", "rate", "ci_low", "latency_ms"} <= set(pd.read_csv(tmp_path / "summary.csv").columns)


def test_import_then_summary_via_env(tmp_path):
    info = write_eval_info(tmp_path / "eval_info.json", [("easy", 23, [True, True, False, True]), ("hard", 0, [False] * 4)])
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
        f"r.invoke(app, ['pareto', 'metaworld', '--results', {str(small_store)!r}, '--out', {str(tmp_path)!r}], catch_exceptions=False);"
        "from eebench.store import ResultsStore; s = ResultsStore.open(%r); s.finish_run(s.start_run('eval'), 'ok');"
        "print('torch' in sys.modules, 'lerobot' in sys.modules)"
    ) % str(tmp_path / "w.sqlite")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert res.stdout.split()[-2:] == ["False", "False"]
