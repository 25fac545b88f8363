"""The policy registries refuse duplicates (the policy modules' doctests run in tests/test_doctests.py)."""

import importlib

import pytest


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
