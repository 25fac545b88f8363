"""ruff, configured in pyproject.toml, finds nothing in the code, the tests, the benchmarks or the scripts."""

import subprocess
import sys
from pathlib import Path

from helpers import ROOT

RUFF = Path(sys.executable).with_name("ruff")


def test_ruff_check_is_clean():
    out = subprocess.run([str(RUFF), "check", "--no-cache", "eebench", "tests", "benchmarks", "scripts"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr


def test_ruff_would_flag_a_long_line(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("x = " + repr("y" * 130) + "\n")
    out = subprocess.run([str(RUFF), "check", "--no-cache", "--config", str(ROOT / "pyproject.toml"), str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "E501" in out.stdout
