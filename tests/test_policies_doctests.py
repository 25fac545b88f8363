"""The runnable examples in the torch-free policy modules (registries, presets, geometry) stay true."""

import doctest
import importlib

import pytest


@pytest.mark.parametrize("name", [
    "eebench.policies.adapter", "eebench.policies.presets", "eebench.policies.local_files",
    "eebench.policies.gemma.geometry", "eebench.policies.gemma.layouts",
    "eebench.policies.smolvla.presets", "eebench.policies.pi05.presets", "eebench.policies.pi0.presets",
])
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_registries_refuse_a_duplicate_name():
    from eebench.policies.adapter import ADAPTERS, FamilyAdapter, register_adapter
    from eebench.policies.presets import PRESETS, register_preset

    with pytest.raises(ValueError, match="already registered"):
        register_preset(lambda: PRESETS["smolvla-tiny"].__class__(**{**PRESETS["smolvla-tiny"].__dict__, "seed": 1}))
    clash = type("Clash", (FamilyAdapter,), {"family": "smolvla"})
    if "smolvla" not in ADAPTERS:
        importlib.import_module("eebench.policies.smolvla.adapter")
    with pytest.raises(ValueError, match="already registered"):
        register_adapter(clash)
