"""The runnable examples in the envs/testbed docstrings stay true."""

import doctest
import importlib

import pytest


@pytest.mark.parametrize("name", ["eebench.envs", "eebench.envs.metaworld", "eebench.envs.gl", "eebench.envs.rollout", "eebench.envs.registry", "eebench.envs.libero", "eebench.testbed.demos",
                                  "eebench.envs.observations", "eebench.checks", "eebench.errors"])
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


def test_cli_import_stays_light():
    import subprocess
    import sys

    code = "import sys; from eebench.cli import app; print(sorted(m for m in ('torch', 'mujoco', 'lerobot', 'metaworld') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
