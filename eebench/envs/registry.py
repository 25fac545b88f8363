"""What a closed-loop rollout needs from one benchmark, and the benchmarks eebench knows.

Each benchmark module (:mod:`eebench.envs.metaworld`, :mod:`eebench.envs.libero`) exposes one
:class:`Benchmark` as ``BENCHMARK_SPEC``; :mod:`eebench.envs.rollout` runs lerobot-eval's loop
against that and nothing else, so the loop has no per-benchmark branches.

    >>> from eebench.envs.registry import BENCHMARKS, benchmark_spec
    >>> BENCHMARKS
    ('metaworld', 'libero')
    >>> spec = benchmark_spec("metaworld")
    >>> [(t.name, t.group) for t in spec.resolve_tasks("reach")], str(spec.look("fast"))
    ([('reach-v3', 'easy')], 'fast@64')
    >>> benchmark_spec("liberro")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: unknown benchmark 'liberro' (did you mean 'libero'?); choose from: libero, metaworld

Importing a benchmark module imports no simulator (they load at the first env), so looking a
spec up is cheap.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from eebench.errors import unknown

# name -> module holding its BENCHMARK_SPEC; lerobot's env type names, as rows' ``benchmark`` column.
_MODULES = {"metaworld": "eebench.envs.metaworld", "libero": "eebench.envs.libero"}
BENCHMARKS = tuple(_MODULES)


def _lerobot_step_limit(env: Any) -> int:
    # Both lerobot env classes keep their episode limit here, and lerobot-eval's rollout reads it
    # from here (``env.call("_max_episode_steps")``).
    return int(env._max_episode_steps)


@dataclass(frozen=True)
class Benchmark:
    """One benchmark as the rollout sees it.

    * ``resolve_tasks(spec)`` -> task refs with ``.name`` (the results' task) and ``.group``.
    * ``look(mode="faithful", image_size=None)`` -> a :class:`~eebench.envs.look.Look` with
      this benchmark's default sizes; ``default_look()`` is ``look()``.
    * ``env_for(ref, look, episode, slot=0)`` -> a single (unvectorised) lerobot env that the
      next ``reset`` puts in episode ``episode``'s start state, as lerobot-eval would; distinct
      ``slot`` values give distinct envs (the sub-envs of one batch).
    * ``processors(policy_config)`` -> lerobot's env (pre, post) processors, once per process and
      policy config class (lerobot chooses them by config class only).
    * ``step_limit(env)`` -> the env's episode limit.
    * ``groups()`` -> the task groups in display order (Meta-World difficulties, LIBERO suites).
    * ``episode_limit(group, task)`` -> the same limit without building an env (lerobot's own
      numbers: Meta-World 500, LIBERO per suite); what a stored episode's ``step_limit`` is when
      no ``--max-steps`` cut it.
    * ``frame(observation)`` -> the HxWx3 uint8 picture of a batch-of-one observation (videos,
      blank-frame checks); ``check_frame(frame, task)`` raises a one-line error for a blank one.

    What a policy must match, written out so inputs are checked before lerobot (and torch) is
    imported; tests/test_benchmarks.py compares them with lerobot's ``env_to_policy_features`` of
    ``lerobot_config()``:

    * ``cameras`` -> the camera keys observations carry when they reach the policy preprocessor;
      ``state_dim``/``action_dim`` -> the sizes of ``observation.state`` and of the action.
    * ``control_hz`` -> the control rate in Hz (lerobot's env config ``fps``: Meta-World 80,
      LIBERO 20), the default ``f`` of a delay ``d = ceil(L * f)`` (:mod:`eebench.execution`).
    * ``absolute_channels`` -> the action channels that set a target rather than a delta (the
      gripper on both benchmarks); :meth:`hold_action` is what the robot executes at a step that
      has no action (naive async execution when the previous chunk ran out): zero on the delta
      channels, the last executed value on the absolute ones (zero there would open the gripper).
    * ``lerobot_config()`` -> lerobot's env config standing for the benchmark (one task: the
      observation layout does not depend on it).
    * ``import_task(task_group, task_id)`` -> ``(group, task)`` of a lerobot-eval
      ``eval_info.json`` entry; ``claims_group(task_group)``: whether such an entry is this
      benchmark's (``results import`` without ``--benchmark``); ``export_task(group, task)`` ->
      ``(task_group, task_id)``, the inverse (``results export --format lerobot-eval``).
    """

    name: str
    title: str  # for messages: "Meta-World", "LIBERO"
    resolve_tasks: Callable[[str], list]
    look: Callable[..., Any]
    env_for: Callable[[Any, Any, int], Any]
    make_processors: Callable[[Any], tuple]
    frame: Callable[[dict], Any]
    check_frame: Callable[[Any, str], None]
    episode_limit: Callable[[str, str], int]
    groups: Callable[[], tuple[str, ...]]
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    lerobot_config: Callable[[], Any]
    import_task: Callable[[str, int], tuple[str, str]]
    claims_group: Callable[[str], bool]
    export_task: Callable[[str, str], tuple[str, int]]
    control_hz: int = 0
    absolute_channels: tuple[int, ...] = ()
    step_limit: Callable[[Any], int] = _lerobot_step_limit
    _processors: dict = field(default_factory=dict, repr=False, compare=False)

    def default_look(self) -> Any:
        return self.look()

    def hold_action(self, last: Any) -> Any:
        """The hold action after the executed actions ``last`` ((batch, action_dim) numpy): zeros, but
        for the absolute channels, which keep their last value.

            >>> import numpy as np
            >>> benchmark_spec("metaworld").hold_action(np.array([[0.3, -0.2, 0.1, 0.8]], dtype=np.float32))
            array([[0. , 0. , 0. , 0.8]], dtype=float32)
        """
        import numpy as np

        hold = np.zeros_like(last)
        for channel in self.absolute_channels:
            hold[..., channel] = last[..., channel]
        return hold

    def processors(self, policy_config: Any = None) -> tuple:
        key = type(policy_config).__name__
        if key not in self._processors:
            self._processors[key] = self.make_processors(policy_config)
        return self._processors[key]


def benchmark_spec(name: str) -> Benchmark:
    """The :class:`Benchmark` called ``name``; an unknown name raises a one-line EEBenchError."""
    key = str(name).strip().lower()
    if key not in _MODULES:
        raise unknown("benchmark", str(name), BENCHMARKS)
    return importlib.import_module(_MODULES[key]).BENCHMARK_SPEC
