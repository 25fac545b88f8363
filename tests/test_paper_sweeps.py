"""Every built-in paper sweep resolves for every policy family (exit depths declared by the family's adapter)."""

from __future__ import annotations

import json
import subprocess
import sys

from helpers import cli_env

from eebench.policies.adapter import adapter_class, families

# One process runs the real CLI for each (sweep, policy): the imports and LIBERO's task table are paid once.
RUN = """
import contextlib, io, json, sys
from eebench.cli import main
for name, policy in json.loads(sys.argv[1]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            main(["sweep", name, "--policy", policy, "--dry-run", "--json", "--results", sys.argv[2]])
        except SystemExit as exit:
            code = exit.code
        else:
            code = 0
    print(json.dumps({"sweep": name, "policy": policy, "code": code, "out": out.getvalue()}))
"""

# A LIBERO-layout tiny preset of each family (the paper's LIBERO sweeps), Meta-World's for SmolVLA.
PAIRS = [(sweep, policy) for sweep in ("paper-libero-truncation", "paper-libero-kv")
         for policy in ("smolvla-libero-tiny", "pi05-tiny", "pi0-tiny")]


def test_every_family_declares_the_papers_exit_depths():
    depths = {f: adapter_class(f).paper_exit_depths(18) for f in families()}
    assert set(depths) == {"smolvla", "pi05", "pi0"}
    assert depths["pi05"] == depths["pi0"] == [6, 9, 12, 14, 16] and depths["smolvla"] == [4, 9, 14]
    assert adapter_class("smolvla").paper_exit_depths(32) == [8, 16, 24]


def test_paper_sweeps_dry_run_for_all_three_families(tmp_path):
    proc = subprocess.run([sys.executable, "-c", RUN, json.dumps(PAIRS), str(tmp_path / "r.sqlite")],
                          capture_output=True, text=True, env=cli_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith('{"sweep"')]
    assert [(r["sweep"], r["policy"]) for r in results] == PAIRS
    for r in results:
        assert r["code"] == 0, (r, proc.stderr[-2000:])
        plan = json.loads(r["out"])
        # tiny presets have 6 (Gemma) or 8 (SmolVLA) layers: the paper's fractions of that depth
        exits = [2, 3, 4, 5] if r["policy"] != "smolvla-libero-tiny" else [2, 4, 6]
        assert plan["vlm_exits"] == exits and plan["tasks"] == 40 and plan["units"] > 0
        assert plan["modes"] == (
            ["exits", "truncate"] if r["sweep"] == "paper-libero-truncation" else ["exits", "no-kv-synthesis"]
        )
