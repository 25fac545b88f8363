"""The command line as a user meets it: fast help, one-line errors, verify's verdict."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import typer
from helpers import invoke
from typer.testing import CliRunner

from eebench.budget import Budget
from eebench.cli.options import ScopeOptions, scope_options  # module level: typer resolves the annotations here

EEBENCH = [sys.executable, "-m", "eebench"]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}


def run(*args, env=None):
    return subprocess.run([*EEBENCH, *args], capture_output=True, text=True, env=env or ENV, timeout=600)


def test_help_lists_subcommands_without_importing_torch():
    code = "import sys; from eebench.cli import app; import eebench.cli; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, check=True)
    assert out.stdout.strip() == "False"
    result = run("--help")
    assert result.returncode == 0
    for name in ("verify", "info", "presets"):
        assert name in result.stdout


def test_scope_options_reach_the_command_as_one_object():
    """@scope_options adds each named option once (name, help, default) and hands them over as ScopeOptions."""
    seen = []
    app = typer.Typer()

    @app.command()
    @scope_options("policy", "flops", "full", "mode", "step_limit")
    def report(bench: str, options: ScopeOptions = ScopeOptions(), json_out: bool = False) -> None:
        seen.append((bench, options, json_out))

    result = CliRunner().invoke(app, ["mw", "--policy", "p", "--flops", "full", "--full", "4,4,2", "--mode", "truncate",
                                      "--step-limit", "30"])
    assert result.exit_code == 0, result.output
    assert seen == [("mw", ScopeOptions(policy="p", flops="full", full="4,4,2", mode="truncate", step_limit=30), False)]
    assert seen[0][1].full_budget == Budget(4, 4, 2)
    CliRunner().invoke(app, ["mw"])
    assert seen[1][1] == ScopeOptions()  # the defaults, as plain values (enums unwrapped)
    assert "--exits" not in CliRunner().invoke(app, ["--help"]).output  # only the named options
    with pytest.raises(ValueError, match="not store-scope options"):
        scope_options("polcy")


def test_gflops_keep_three_significant_figures():
    """A tiny policy's sub-GFLOP costs read as numbers, not 0 (the docstring's examples, run in test_doctests.py, are
    the cases)."""
    import eebench.cli.render

    assert eebench.cli.render._fmt(0.00162, "gflops_per_chunk") == "0.00162"


def one_line_error(result) -> str:
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("eebench: error: "), result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_unknown_policy_says_did_you_mean():
    line = one_line_error(run("info", "--policy", "smolvla-tinny"))
    assert "did you mean 'smolvla-tiny'" in line


def test_offline_hub_id_is_one_line_naming_presets(tmp_path):
    env = {**ENV, "HF_HOME": str(tmp_path / "hf")}  # nothing cached
    line = one_line_error(run("info", "--policy", "lerobot/smolvla_metaworld", env=env))
    assert "offline" in line and "smolvla-tiny" in line


def test_missing_exits_checkpoint_is_one_line(tmp_path):
    line = one_line_error(run("info", "--policy", "smolvla-tiny", "--exits", str(tmp_path / "nope")))
    assert "no exits checkpoint" in line


def test_info_prints_parameter_counts():
    result = invoke("info", "--policy", "smolvla-libero", "--json")
    assert result.returncode == 0, result.stderr
    record = json.loads(result.stdout)
    assert record["vlm_exits"] == [8, 16, 24] and record["expert_exits"] == [8, 16, 24]
    assert round(record["params"]["vlm_exits"]["8"] / 1e6, 1) == 9.8
    assert round(record["params"]["expert_exits"]["8"] / 1e6, 1) == 3.1


def test_verify_tiny_passes_as_json():
    result = invoke("verify", "--policy", "smolvla-tiny", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["passed"] and report["full_budget_max_abs_diff"] == 0.0
    assert len(report["budgets"]) == 16 and all(b["ok"] for b in report["budgets"])
    assert set(report["kv_max_abs_diff"]) == {str(i) for i in range(1, 9)}
    assert report["shared_ok"] and report["shared_vs_fresh_max_abs_diff"] == {"(2,2,2)": 0.0, "(8,8,2)": 0.0}


@pytest.mark.slow
def test_verify_real_size_smolvla_metaworld():
    """The real geometry (450 M parameters, random weights): the same three checks."""
    result = invoke("verify", "--policy", "smolvla-metaworld", "--json")  # in this process: no second lerobot import
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["passed"] and report["backbone_depth"] == 16 and report["full_budget"] == [16, 16, 10]
    assert report["shared_vs_fresh_max_abs_diff"] == {"(4,4,2)": 0.0, "(16,16,2)": 0.0}  # the cache at real size
