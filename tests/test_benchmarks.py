"""Each benchmark module's declared facts are lerobot's: cameras, state and action sizes, limits, import mapping."""

from __future__ import annotations

import pytest

from eebench.envs.registry import BENCHMARKS, benchmark_spec


def _through_lerobot(benchmark: str) -> dict[str, tuple[int, ...]]:
    """Key -> shape of one zero observation of the benchmark's lerobot env config, taken through
    lerobot-eval's path (``preprocess_observation``, then the env preprocessor, which builds
    LIBERO's 8-d state), plus the action. Camera keys come from ``env_to_policy_features`` instead:
    Meta-World's env returns its one camera unnamed, which its config's features name ``top``."""
    import numpy as np
    from lerobot.configs.types import FeatureType
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation

    cfg = benchmark_spec(benchmark).lerobot_config()
    raw: dict = {}
    for key, feature in cfg.features.items():
        if feature.type is FeatureType.ACTION:
            continue
        *path, leaf = key.split("/")  # lerobot's env features name nested observation keys with "/"
        node = raw
        for part in path:
            node = node.setdefault(part, {})
        dtype = np.uint8 if feature.type is FeatureType.VISUAL else np.float32
        node[leaf] = np.zeros((1, *feature.shape), dtype=dtype)
    pre, _ = make_env_pre_post_processors(cfg, None)
    out = pre(preprocess_observation(raw))
    shapes = {k: tuple(v.shape[1:]) for k, v in out.items() if hasattr(v, "shape")}
    shapes["action"] = tuple(cfg.features["action"].shape)
    return shapes


def test_the_benchmark_list_is_the_registrys():
    from eebench.cli.options import BenchmarkName
    from eebench.sweep.spec import SweepSpec

    assert BENCHMARKS == ("metaworld", "libero")
    assert tuple(b.value for b in BenchmarkName) == BENCHMARKS
    for name in BENCHMARKS:
        assert SweepSpec("s", benchmark=name).benchmark == name


@pytest.mark.parametrize("benchmark", BENCHMARKS)
def test_declared_sizes_are_lerobots(benchmark):
    spec = benchmark_spec(benchmark)
    from eebench.envs.observations import benchmark_cameras, lerobot_cameras

    shapes = _through_lerobot(benchmark)
    assert benchmark_cameras(benchmark) == set(spec.cameras) == lerobot_cameras(benchmark)
    assert shapes["observation.state"] == (spec.state_dim,) and shapes["action"] == (spec.action_dim,)


def test_step_limits_and_groups():
    metaworld, libero = benchmark_spec("metaworld"), benchmark_spec("libero")
    assert metaworld.groups() == ("easy", "medium", "hard", "very_hard")
    assert metaworld.episode_limit("easy", "reach-v3") == 500
    assert libero.groups()[:4] == ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    assert libero.episode_limit("libero_spatial", "") == 280 and libero.episode_limit("libero_10", "") == 520


def test_import_mapping_is_the_benchmarks():
    metaworld, libero = benchmark_spec("metaworld"), benchmark_spec("libero")
    assert metaworld.import_task("medium", 5) == ("medium", "hammer-v3")
    assert metaworld.claims_group("stick-push-v3") and not metaworld.claims_group("libero_goal")
    assert libero.claims_group("libero_goal") and not libero.claims_group("easy")
    group, task = libero.import_task("libero_goal", 0)
    assert group == "libero_goal" and task in ("libero_goal:0", "open_the_middle_drawer_of_the_cabinet")
