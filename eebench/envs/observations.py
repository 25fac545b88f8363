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


def _env_config(benchmark: str):
    from lerobot.envs import configs

    # One task stands for the benchmark: the observation layout does not depend on the task.
    if benchmark == "metaworld":
        return configs.MetaworldEnv(task="reach-v3")
    if benchmark == "libero":
        return configs.LiberoEnv(task="libero_spatial")
    raise EEBenchError(f"no observation layout known for benchmark {benchmark!r}")


def benchmark_cameras(benchmark: str) -> set[str]:
    """The camera keys a benchmark's observations carry when they reach the policy preprocessor."""
    from lerobot.configs.types import FeatureType
    from lerobot.envs.utils import env_to_policy_features

    return {k for k, f in env_to_policy_features(_env_config(benchmark)).items() if f.type is FeatureType.VISUAL}


def policy_cameras(source: str) -> set[str] | None:
    """The camera keys a policy takes, from its preset or config.json; None if that cannot be read
    here (the loader then reports why)."""
    from eebench.policies.presets import PRESETS

    if source in PRESETS:
        return set(PRESETS[source].cameras)
    path = Path(source).expanduser() / "config.json"
    try:
        features = json.loads(path.read_text()).get("input_features") or {}
    except (OSError, ValueError, AttributeError):
        return None
    return {k for k, f in features.items() if isinstance(f, dict) and f.get("type") == "VISUAL"}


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
    wanted = policy_cameras(source)
    if wanted is None:
        return
    given = benchmark_cameras(benchmark)
    unknown_keys = sorted(set(rename_map) - given)
    if unknown_keys:
        raise EEBenchError(f"--rename-map names {', '.join(unknown_keys)}, which {benchmark} does not observe "
                           f"(it observes {', '.join(sorted(given))})")
    renamed = {rename_map.get(k, k) for k in given}
    if not wanted or wanted <= renamed or renamed <= wanted:
        return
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
