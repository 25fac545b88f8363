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
    eebench.errors.EEBenchError: policy smolvla-libero-tiny takes cameras observation.images.image, observation.images.image2 but metaworld observes observation.image (map them with --rename-map '{"observation.image": "observation.images.image"}')
"""

from __future__ import annotations

import json
from pathlib import Path

from eebench.errors import EEBenchError


# The camera keys each benchmark's observations carry when they reach the policy preprocessor,
# written out so the check runs before lerobot (and torch) are imported; tests compare them with
# lerobot's ``env_to_policy_features`` (:func:`lerobot_cameras`).
BENCHMARK_CAMERAS = {
    "metaworld": ("observation.image",),
    "libero": ("observation.images.image", "observation.images.image2"),
}
BENCHMARK_ACTION_DIM = {"metaworld": 4, "libero": 7}  # lerobot's env configs' action features


def benchmark_cameras(benchmark: str) -> set[str]:
    """The camera keys a benchmark's observations carry when they reach the policy preprocessor."""
    from eebench.envs.registry import benchmark_spec

    return set(BENCHMARK_CAMERAS[benchmark_spec(benchmark).name])


def lerobot_cameras(benchmark: str) -> set[str]:
    """The same keys from lerobot's env config (``env_to_policy_features``): the reference."""
    from lerobot.configs.types import FeatureType
    from lerobot.envs import configs
    from lerobot.envs.utils import env_to_policy_features

    # One task stands for the benchmark: the observation layout does not depend on the task.
    cfg = {"metaworld": lambda: configs.MetaworldEnv(task="reach-v3"),
           "libero": lambda: configs.LiberoEnv(task="libero_spatial")}[benchmark]()
    return {k for k, f in env_to_policy_features(cfg).items() if f.type is FeatureType.VISUAL}


def _policy_features(source: str) -> tuple[set[str], int | None] | None:
    """(camera keys, action dim) of a policy, from its preset or config.json; None if that cannot
    be read here (the loader then reports why)."""
    from eebench.policies.presets import PRESETS

    if source in PRESETS:
        return set(PRESETS[source].cameras), PRESETS[source].action_dim
    path = Path(source).expanduser() / "config.json"
    try:
        cfg = json.loads(path.read_text())
        features = cfg.get("input_features") or {}
        action = (cfg.get("output_features") or {}).get("action") or {}
        cameras = {k for k, f in features.items() if isinstance(f, dict) and f.get("type") == "VISUAL"}
        dim = int(action["shape"][0]) if action.get("shape") else None
    except (OSError, ValueError, AttributeError, KeyError, TypeError, IndexError):
        return None
    return cameras, dim


def policy_cameras(source: str) -> set[str] | None:
    """The camera keys a policy takes; None if its config cannot be read here."""
    features = _policy_features(source)
    return None if features is None else features[0]


def parse_rename_map(text: str | None) -> dict[str, str]:
    """``--rename-map`` JSON (observation key -> policy key) as a dict; a one-line error if malformed."""
    if not text:
        return {}
    try:
        mapping = json.loads(text)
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
                           f"(it observes {', '.join(sorted(given))})")
    renamed = {rename_map.get(k, k) for k in given}
    if not (not wanted or wanted <= renamed or renamed <= wanted):
        _camera_mismatch(source, benchmark, wanted, given, renamed, rename_map)
    takes = BENCHMARK_ACTION_DIM.get(benchmark)
    if action_dim is not None and takes is not None and action_dim != takes:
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
