"""Every module's runnable examples stay true: the docstrings of every eebench module, found on disk.

Examples marked ``# doctest: +SKIP`` say why in the text beside them (they run a simulator, train,
or need a dataset); everything else runs here.
"""

from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "eebench"


def _modules_with_examples() -> list[str]:
    # Read from the source text, not by importing, so collecting this file stays cheap.
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if ">>>" not in path.read_text():
            continue
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


MODULES = _modules_with_examples()


def test_the_collection_finds_every_package():
    assert {"eebench.store", "eebench.envs.registry", "eebench.policies.adapter", "eebench.sweep.spec",
            "eebench.logs"} <= set(MODULES)
    assert len(MODULES) > 60


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
