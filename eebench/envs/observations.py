"""Do a policy's camera inputs match what a benchmark observes? Checked before any model or env is built.

The benchmark side is lerobot's own: ``env_to_policy_features`` of the benchmark's lerobot env
config. The policy side is the preset's cameras, or a checkpoint's ``config.json``
``input_features`` (no weights are read). The rule is lerobot's
(``validate_visual_features_consistency``): the policy's cameras are a subset of the benchmark's,
or the reverse (a policy may declare cameras that are then left empty). ``--rename-map`` follows
lerobot-eval's ``rename_map``: observation key -> policy key, applied by the policy
preprocessor's ``RenameObservationsProcessorStep``.

    >>> sorted(benchmark_cameras("metaworld"))
    ['observation.image']
    >>> parse_rename_map('{"observation.image": "observation.images.image"}')
    {'observation.image': 'observation.images.image'}
    >>> check_inputs("smolvla-libero-tiny", "metaworld")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: policy smolvla-libero-tiny takes cameras ... but metaworld observes observation.imag...
"""

from __future__ import annotations

import json
from pathlib import Path

from eebench.errors import EEBenchError


def benchmark_cameras(benchmark: str) -> set[str]:
    """The camera keys a benchmark's observations carry when they reach the policy preprocessor
    (its module's ``cameras``, written out so this runs before lerobot is imported)."""
    from eebench.envs.registry import benchmark_spec

    return set(benchmark_spec(benchmark).cameras)


def lerobot_features(benchmark: str) -> dict:
    """lerobot's ``env_to_policy_features`` of the benchmark's lerobot env config: the reference."""
    from lerobot.envs.utils import env_to_policy_features

    from eebench.envs.registry import benchmark_spec

    return env_to_policy_features(benchmark_spec(benchmark).lerobot_config())


def lerobot_cameras(benchmark: str) -> set[str]:
    """The camera keys of :func:`lerobot_features`."""
    from lerobot.configs.types import FeatureType

    return {k for k, f in lerobot_features(benchmark).items() if f.type is FeatureType.VISUAL}


def _policy_features(source: str) -> tuple[set[str], int | None] | None:
    """(camera keys, action dim) of a policy, from its preset or config.json; None if that cannot
    be read here (the loader then reports why)."""
    from eebench.policies.presets import PRESETS

    if source in PRESETS:
        return set(PRESETS[source].cameras), PRESETS[source].action_dim
    path = Path(source).expanduser() / "config.json"
    try:
        from eebench.errors import load_json

        cfg = load_json(path.read_text(), str(path))
        features = cfg.get("input_features") or {}
        action = (cfg.get("output_features") or {}).get("action") or {}
        cameras = {k for k, f in features.items() if isinstance(f, dict) and f.get("type") == "VISUAL"}
        dim = int(action["shape"][0]) if action.get("shape") else None
    except (OSError, ValueError, AttributeError, KeyError, TypeError, IndexError):
        return None
    return cameras, dim


def parse_rename_map(text: str | None) -> dict[str, str]:
    """``--rename-map`` JSON (observation key -> policy key) as a dict; a one-line error if malformed."""
    if not text:
        return {}
    from eebench.errors import JSONTooDeep, load_json

    try:
        mapping = load_json(text, "--rename-map")
    except JSONTooDeep:
        raise
    except ValueError as err:
        raise EEBenchError(f"--rename-map {text!r} is not JSON ({err.msg}): give e.g. "
                           """'{"observation.image": "observation.images.image"}'""") from None
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise EEBenchError(f"--rename-map {text!r} must map observation keys to policy keys, "
                           """e.g. '{"observation.image": "observation.images.image"}'""")
    return mapping


def check_inputs(source: str, benchmark: str, rename_map: dict[str, str] | None = None) -> None:
    """A one-line error naming both sides' camera keys when the policy cannot read the benchmark's."""
    rename_map = rename_map or {}
    features = _policy_features(source)
    if features is None:
        return
    wanted, action_dim = features
    given = benchmark_cameras(benchmark)
    unknown_keys = sorted(set(rename_map) - given)
    if unknown_keys:
        raise EEBenchError(f"--rename-map names {', '.join(unknown_keys)}, which {benchmark} does not observe "
                           f"(it observes {', '.join(sorted(given))}): map those keys instead")
    renamed = {rename_map.get(k, k) for k in given}
    if not (not wanted or wanted <= renamed or renamed <= wanted):
        _camera_mismatch(source, benchmark, wanted, given, renamed, rename_map)
    from eebench.envs.registry import benchmark_spec

    takes = benchmark_spec(benchmark).action_dim
    if action_dim is not None and action_dim != takes:
        raise EEBenchError(f"policy {source} outputs {action_dim}-d actions but {benchmark} takes {takes}-d ones "
                           f"(no key mapping changes that: evaluate a policy made for {benchmark})")


def _camera_mismatch(source, benchmark, wanted, given, renamed, rename_map) -> None:
    suggestion = {a: b for a, b in zip(sorted(given - wanted), sorted(wanted - given))}
    hint = f" '{json.dumps(suggestion)}'" if suggestion else ""
    what = "after --rename-map, " if rename_map else ""
    raise EEBenchError(
        f"{what}policy {source} takes cameras {', '.join(sorted(wanted))} but {benchmark} observes "
        f"{', '.join(sorted(renamed))} (map them with --rename-map{hint})"
    )


def apply_rename_map(preprocessor, rename_map: dict[str, str]) -> None:
    """Set the rename map of the policy preprocessor's ``RenameObservationsProcessorStep`` (as
    lerobot-eval's ``rename_observations_processor`` override does)."""
    if not rename_map:
        return
    from lerobot.processor.rename_processor import RenameObservationsProcessorStep

    steps = [s for s in getattr(preprocessor, "steps", []) if isinstance(s, RenameObservationsProcessorStep)]
    if not steps:
        raise EEBenchError("this policy's preprocessor has no rename step, so --rename-map cannot apply; "
                           "rename the observation keys in its checkpoint's processor config instead")
    for step in steps:
        step.rename_map = dict(rename_map)
