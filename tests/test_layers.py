"""The import-linter contract in pyproject.toml: the layers hold, and would catch a forbidden import."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from helpers import ROOT, cli_env

LINT = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = cli_env()
    env["PYTHONPATH"] = str(root)  # this tree's eebench, not the installed one
    return subprocess.run([str(LINT), "--no-cache"], cwd=root, capture_output=True, text=True, env=env, timeout=300)


def test_the_contract_would_catch_store_to_envs_and_controllers_to_evaluate(tmp_path):
    """A copy of the package with the two imports the layers forbid: store -> envs, and one
    between the runners evaluate and controllers (here controllers -> evaluate, the circle's half
    that is not in the tree)."""
    copy = tmp_path / "tree"
    shutil.copytree(ROOT / "eebench", copy / "eebench", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
    for module, line in (("store/schema.py", "import eebench.envs.registry\n"),
                         ("controllers/base.py", "import eebench.evaluate\n")):
        path = copy / "eebench" / module
        path.write_text(path.read_text() + line)
    out = _lint(copy)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "eebench.store is not allowed to import eebench.envs" in out.stdout
    assert "eebench.store.schema -> eebench.envs.registry" in out.stdout
    assert "eebench.controllers is not allowed to import eebench.evaluate" in out.stdout
    assert "eebench.controllers.base -> eebench.evaluate" in out.stdout


def test_the_layers_hold():
    """The tree as it is keeps both contracts: no upward import, no import between the runners."""
    out = _lint(ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr
    assert "Contracts: 2 kept, 0 broken." in out.stdout
