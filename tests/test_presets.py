"""Preset fingerprints are the policy_id stored results are keyed by: a refactor must not move them."""

from eebench.policies.presets import PRESETS

# The fingerprints stored results are keyed by: a preset whose fingerprint moves orphans its stored results.
FINGERPRINTS = {
    "pi0-libero": "85ceda66c87f", "pi0-tiny": "4aadc43a55e4", "pi05-libero": "c23cfa41460d",
    "pi05-metaworld": "43a4ebbc123a", "pi05-tiny": "c21c4f5e92ca", "smolvla-libero": "ba322f8e32e2",
    "smolvla-libero-tiny": "286773070acf", "smolvla-metaworld": "6bc696c7776b", "smolvla-testbed": "9f43231d2c84",
    "smolvla-tiny": "e061774a7305",
}


def test_every_presets_fingerprint_is_unchanged():
    assert {name: preset.fingerprint() for name, preset in PRESETS.items()} == FINGERPRINTS


def test_only_smolvla_presets_carry_smolvla_geometry():
    from eebench.policies.smolvla.presets import SmolVLAPreset

    for preset in PRESETS.values():
        assert isinstance(preset, SmolVLAPreset) == (preset.family == "smolvla")
        assert hasattr(preset, "text") == (preset.family == "smolvla")
