"""Meta-World (MT50) as lerobot 0.6.1 defines it: task registry, ``--tasks`` specs, and envs.

The registry is read from lerobot's own ``envs/metaworld_config.json`` (task sentences, the
difficulty groups lerobot-eval uses), without importing MuJoCo, so the CLI can validate task
names instantly:

    >>> from eebench.envs.metaworld import GROUPS, resolve_tasks, task_description
    >>> {g: len(t) for g, t in GROUPS.items()}
    {'easy': 28, 'medium': 11, 'hard': 6, 'very_hard': 5}
    >>> [(t.name, t.group) for t in resolve_tasks("push,door-open-v3")]
    [('push-v3', 'hard'), ('door-open-v3', 'easy')]
    >>> len(resolve_tasks("all"))
    50
    >>> task_description("reach-v3")
    'Reach a goal position'

Envs are lerobot's own ``lerobot.envs.metaworld.MetaworldEnv`` (camera ``corner2`` moved, image
flipped on both axes, ``agent_pos`` = first 4 dims of the 39-d state, 4-d action, 500 steps,
task sentence), subclassed only to choose the *look*:

* ``faithful`` (default): lerobot's rendering, 480x480 — what lerobot's checkpoints trained on.
* ``fast``: MuJoCo's shadow map, MSAA and reflections off, any image size (default 64 px);
  ~7 ms per rendered step at 64 px instead of ~170 ms. The two looks differ: evaluate a policy
  on the look it was trained on.

    >>> from eebench.envs.metaworld import make_env, Look
    >>> env = make_env("reach-v3", Look("fast", 64))       # doctest: +SKIP
    >>> obs, info = env.reset(seed=1000)                     # doctest: +SKIP
    >>> obs["pixels"].shape, obs["agent_pos"].shape          # doctest: +SKIP
    ((64, 64, 3), (4,))

Rendering needs an offscreen GL backend on a headless machine: with ``MUJOCO_GL`` unset and no
display, egl is chosen before MuJoCo is imported (robosuite's convention, :mod:`eebench.envs.gl`);
a ``MUJOCO_GL`` that was set is kept, and if it cannot render, the first render raises a one-line
``EEBenchError`` that says so.

Gotcha (measured, root cause found here): gymnasium's MuJoCo renderer makes its GL context
current only at creation, so with several envs in one process (or a new env after
``env.close()``) every env but the newest renders all-black frames with no error. The env below
makes its own context current before each render, which fixes both cases; :func:`cached_env`
reuses one env per (task, look) per process, and frames are still checked with :func:`is_blank`.
"""

from __future__ import annotations

import atexit
import importlib.util
import json
import os
import weakref
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from eebench.envs import look as looks
from eebench.envs.look import is_blank  # noqa: F401  (re-exported: frames are checked with it)
from eebench.errors import EEBenchError, did_you_mean

BENCHMARK = "metaworld"
EPISODE_STEPS = 500  # lerobot's MetaworldEnv: ``self._max_episode_steps = 500`` (MT1's max_path_length)
FAITHFUL_SIZE = 480  # lerobot's MetaworldEnv renders at Meta-World's default 480x480
GL_HINT = "set MUJOCO_GL=egl (headless GPU or Mesa) or MUJOCO_GL=osmesa"
# What reaches the policy (lerobot's MetaworldEnv config's features; tests/test_benchmarks.py checks them)
CAMERAS = ("observation.image",)
STATE_DIM = 4  # agent_pos: the first 4 dims of the 39-d state
ACTION_DIM = 4


# --- registry (lerobot's metaworld_config.json, read without importing MuJoCo) --------------------


@cache
def _config() -> dict:
    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        raise EEBenchError("lerobot is not installed: pip install 'lerobot[smolvla]==0.6.1' metaworld==3.0.0")
    path = Path(next(iter(spec.submodule_search_locations))) / "envs" / "metaworld_config.json"
    return json.loads(path.read_text())


def _groups() -> dict[str, list[str]]:
    return {g: list(t) for g, t in _config()["DIFFICULTY_TO_TASKS"].items()}


GROUPS: dict[str, list[str]] = _groups()
TASKS: list[str] = sorted(_config()["TASK_DESCRIPTIONS"])  # all 50 MT50 task names (``-v3``)
TASK_GROUP: dict[str, str] = {t: g for g, ts in GROUPS.items() for t in ts}
GROUP_NAMES = (*GROUPS, "all")


def task_description(task: str) -> str:
    """The language instruction lerobot feeds the policy for ``task`` (``TASK_DESCRIPTIONS``)."""
    return _config()["TASK_DESCRIPTIONS"][canonical_task(task)]


def canonical_task(name: str) -> str:
    """``push`` / ``metaworld-push-v3`` / ``push-v3`` -> ``push-v3``; unknown names raise with a suggestion."""
    raw = name.strip()
    n = raw.lower().removeprefix("metaworld-")
    for cand in (n, f"{n}-v3"):
        if cand in TASK_GROUP:
            return cand
    choices = list(TASKS) + list(GROUP_NAMES)
    hint = did_you_mean(n, choices) or did_you_mean(f"{n}-v3", choices)
    raise EEBenchError(
        f"unknown Meta-World task or group {raw!r}{hint}; groups: {', '.join(GROUP_NAMES)}; "
        f"tasks: {', '.join(TASKS[:4])}, ... (50, see `metaworld.TASKS`)"
    )


@dataclass(frozen=True)
class TaskRef:
    """One Meta-World task with its lerobot difficulty group and instruction."""

    name: str
    group: str

    @property
    def description(self) -> str:
        return task_description(self.name)


def resolve_tasks(spec: str | list[str]) -> list[TaskRef]:
    """Resolve a ``--tasks`` spec: comma list of task names and/or groups (easy, medium, hard, very_hard, all).

    Order is kept (groups expand in lerobot's order), duplicates dropped.

        >>> [t.name for t in resolve_tasks("very_hard")]
        ['shelf-place-v3', 'disassemble-v3', 'stick-pull-v3', 'stick-push-v3', 'pick-place-wall-v3']
        >>> resolve_tasks("pussh")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        eebench.errors.EEBenchError: unknown Meta-World task or group 'pussh' (did you mean 'push-v3'?); ...
    """
    parts = spec if isinstance(spec, list) else str(spec).split(",")
    names: list[str] = []
    for part in (p.strip() for p in parts):
        if not part:
            continue
        key = part.lower()
        if key == "all":
            names += [t for g in GROUPS.values() for t in g]
        elif key in GROUPS:
            names += GROUPS[key]
        else:
            names.append(canonical_task(part))
    if not names:
        raise EEBenchError(f"--tasks {spec!r} names no task; give task names or groups ({', '.join(GROUP_NAMES)})")
    seen: dict[str, None] = dict.fromkeys(names)
    return [TaskRef(n, TASK_GROUP[n]) for n in seen]


# --- the look ------------------------------------------------------------------------------------


class Look(looks.Look):
    """Meta-World's look (:class:`eebench.envs.look.Look`): faithful is lerobot's 480 px.

        >>> Look.parse("fast"), Look.parse("faithful")
        (Look(mode='fast', image_size=64), Look(mode='faithful', image_size=480))
        >>> str(Look("fast", 224))
        'fast@224'
    """

    faithful_size = FAITHFUL_SIZE


# --- envs ----------------------------------------------------------------------------------------


def _import_lerobot_metaworld():
    """Import lerobot's Meta-World module; GL problems at import (bad MUJOCO_GL) become one line."""
    from eebench.envs.gl import default_offscreen_gl

    # MuJoCo picks its GL backend when first imported (here, through lerobot and metaworld): an
    # unset MUJOCO_GL on a headless machine must become egl now, or nothing can render
    default_offscreen_gl()
    try:
        from lerobot.envs import metaworld as lmw
    except ImportError as err:
        if "MUJOCO_GL" in str(err) or "OpenGL" in str(err) or "EGL" in str(err):
            raise _gl_error(err) from None
        raise EEBenchError(
            f"cannot import Meta-World ({err}); install metaworld==3.0.0 and mujoco>=3.3,<3.17"
        ) from None
    except Exception as err:  # e.g. RuntimeError for an invalid MUJOCO_GL value
        raise _gl_error(err) from None
    return lmw


def _gl_error(err: BaseException) -> EEBenchError:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    current = os.environ.get("MUJOCO_GL")
    return EEBenchError(
        f"cannot render Meta-World offscreen (MUJOCO_GL={current or 'unset'}: {first}); {GL_HINT}"
    )


@cache
def _env_class():
    """lerobot's MetaworldEnv, subclassed to apply a :class:`Look` and keep the raw 39-d state."""
    lmw = _import_lerobot_metaworld()
    import mujoco

    class EEBenchMetaworldEnv(lmw.MetaworldEnv):
        """lerobot's env; ``look`` applied to MuJoCo before the first render; ``raw_obs`` kept for experts."""

        def __init__(self, task: str, look: Look = Look(), **kwargs: Any):
            self.look = look
            self.raw_obs = None  # the 39-d Meta-World state behind the last observation (scripted experts need it)
            # Whether the next observation's pixels are rendered. A rollout whose policy reads only
            # every n_action_steps-th observation (the rest come from its action queue) turns it off
            # for the others: rendering was 50-60% of a batched episode step. Off, the observation
            # keeps the last rendered pixels (``stale`` says so) and a fresh agent_pos.
            self.render_next = True
            self.stale = False
            self._pixels = None
            super().__init__(
                task=task,
                obs_type="pixels_agent_pos",
                observation_width=look.image_size,
                observation_height=look.image_size,
                **kwargs,
            )

        def _ensure_env(self) -> None:
            if self._env is not None:
                return
            super()._ensure_env()
            env = self._env
            renderer = env.mujoco_renderer
            # lerobot's MetaworldEnv ignores observation_width/height (Meta-World renders 480x480);
            # the viewer is created lazily at the first render, so its size can still be set here.
            renderer.width = renderer.height = env.width = env.height = self.look.image_size
            if self.look.mode == "fast":
                # Read by mjr_makeContext when the viewer is created: no shadow map, no MSAA.
                env.model.vis.quality.shadowsize = 0
                env.model.vis.quality.offsamples = 0
            try:
                viewer = renderer._get_viewer("rgb_array")  # create the GL context now: fail early and clearly
            except Exception as err:
                raise _gl_error(err) from None
            if self.look.mode == "fast":
                viewer.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

        def _make_current(self) -> None:
            # gymnasium makes a viewer's GL context current only when one renderer holds several
            # viewers; with several envs in a process the newest context stays current and every
            # other env renders black. Each env makes its own context current before it renders.
            viewer = getattr(self._env.mujoco_renderer, "viewer", None) if self._env is not None else None
            if viewer is not None:
                viewer.make_context_current()

        def render(self):
            self._make_current()
            return super().render()

        def _format_raw_obs(self, raw_obs):
            self.raw_obs = raw_obs
            if not self.render_next and self._pixels is not None:
                self.stale = True
                return {"pixels": self._pixels, "agent_pos": raw_obs[:4]}
            self._make_current()
            observation = super()._format_raw_obs(raw_obs)
            self._pixels, self.stale = observation["pixels"], False
            return observation

        def expert_action(self):
            """The scripted Meta-World expert's action for the current state, clipped to the action box."""
            import numpy as np

            action = self.expert_policy.get_action(self.raw_obs)
            return np.clip(action, -1.0, 1.0).astype(np.float32)

        def close(self):
            if self._env is not None:
                self._make_current()  # free this env's own context, not whichever is current
            super().close()
            self._env = None

    return EEBenchMetaworldEnv


def make_env(task: str, look: Look | str = "faithful", image_size: int | None = None):
    """One lerobot Meta-World gym env for ``task`` with the given look (GL context made now).

    Returns lerobot's ``MetaworldEnv`` subclass: ``reset(seed=)`` -> ``{"pixels": HxWx3 uint8,
    "agent_pos": (4,)}``, ``step(action4)``, ``task_description``, ``_max_episode_steps`` (500).
    """
    if isinstance(look, str):
        look = Look.parse(look, image_size)
    env = _env_class()(canonical_task(task), look)
    env._ensure_env()
    if not _LIVE_ENVS:
        # Registered after the first GL context exists, i.e. after mujoco.egl registered its
        # eglTerminate: atexit runs LIFO, so envs close before EGL goes away (no exit-time noise).
        atexit.register(_close_live_envs)
    _LIVE_ENVS.add(env)
    return env


_LIVE_ENVS: weakref.WeakSet = weakref.WeakSet()


def _close_live_envs() -> None:
    for env in list(_LIVE_ENVS):
        try:
            env.close()
        except Exception:
            pass


_ENV_CACHE: dict[tuple[str, Look, int], Any] = {}


def cached_env(task: str, look: Look, slot: int = 0):
    """One env per (task, look, slot) per process, reused across calls (a reset costs ~1 s less
    than a build); ``slot`` j is sub-env j of a batch, so a batch gets distinct envs."""
    key = (canonical_task(task), look, int(slot))
    if key not in _ENV_CACHE:
        _ENV_CACHE[key] = make_env(key[0], look)
    return _ENV_CACHE[key]


def env_config(task: str = "push-v3") -> Any:
    """lerobot's ``MetaworldEnv`` env config for ``task``."""
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig

    return MetaworldEnvConfig(task=canonical_task(task))


def env_processors(task: str = "push-v3", policy_config: Any = None):
    """lerobot's env pre/post-processors for Meta-World (``make_env_pre_post_processors``)."""
    from lerobot.envs.factory import make_env_pre_post_processors

    return make_env_pre_post_processors(env_config(task), policy_config)


def import_task(task_group: str, task_id: int) -> tuple[str, str]:
    """``(group, task)`` of a lerobot-eval ``(task_group, task_id)``, as ``lerobot/envs/metaworld.py`` numbers them.

    ``task_group`` is a difficulty group of ``DIFFICULTY_TO_TASKS`` and ``task_id`` the index in
    its list; a ``task_group`` that is not a group is a single task (id 0), whose difficulty is
    looked up in the same table.

        >>> import_task("easy", 0), import_task("stick-push-v3", 0)
        (('easy', 'button-press-v3'), ('very_hard', 'stick-push-v3'))
    """
    if task_group in GROUPS:
        tasks = GROUPS[task_group]
        if not 0 <= task_id < len(tasks):
            raise EEBenchError(f"Meta-World group {task_group!r} has task ids 0..{len(tasks) - 1}, not {task_id}: "
                               "give one of them")
        return task_group, tasks[task_id]
    if task_group in TASK_GROUP:
        return TASK_GROUP[task_group], task_group
    from eebench.errors import unknown

    raise unknown("Meta-World task group", task_group, [*GROUPS, *TASKS])


def export_task(group: str, task: str) -> tuple[str, int]:
    """``(task_group, task_id)`` lerobot-eval gives a stored ``(group, task)``: the inverse of :func:`import_task`.

        >>> export_task("easy", "button-press-v3"), import_task(*export_task("very_hard", "stick-push-v3"))
        (('easy', 0), ('very_hard', 'stick-push-v3'))
    """
    tasks = GROUPS.get(group, [])
    if task not in tasks:
        raise EEBenchError(f"Meta-World task {task!r} is not in group {group!r}: it has no lerobot task id there "
                           f"(give a task of {group})")
    return group, tasks.index(task)


def claims_group(task_group: str) -> bool:
    """Whether a lerobot-eval ``task_group`` is Meta-World's (a difficulty group or a task)."""
    return task_group in GROUPS or task_group in TASK_GROUP


def check_frame(frame, task: str) -> None:
    looks.check_frame(frame, f"Meta-World {task} rendered a blank frame (dead GL context: an env was closed earlier in "
                            f"this process?); run one process per task, or {GL_HINT}")


# --- the rollout's view of Meta-World --------------------------------------------------------------


def _episode_env(ref: TaskRef, look: Look, episode: int, slot: int = 0):
    # Meta-World's start state comes from the reset seed alone (lerobot-eval: 1000 + episode),
    # so one cached env per batch slot serves every episode of a task.
    return cached_env(ref.name, look, slot)


def _frame(observation: dict):
    return observation["pixels"][0]


def _make_look(mode: str = "faithful", image_size: int | None = None) -> Look:
    return Look.parse(mode, image_size)


def _processors(policy_config: Any = None):
    return env_processors(policy_config=policy_config)


def _spec():
    from eebench.envs.registry import Benchmark

    return Benchmark(
        name=BENCHMARK,
        title="Meta-World",
        resolve_tasks=resolve_tasks,
        look=_make_look,
        env_for=_episode_env,
        make_processors=_processors,
        frame=_frame,
        check_frame=check_frame,
        episode_limit=lambda group, task: EPISODE_STEPS,
        groups=lambda: tuple(GROUPS),
        cameras=CAMERAS,
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        lerobot_config=env_config,
        import_task=import_task,
        claims_group=claims_group,
        export_task=export_task,
        control_hz=80,  # lerobot's env config fps
        absolute_channels=(ACTION_DIM - 1,),  # xyz deltas, then the gripper's position target
    )


BENCHMARK_SPEC = _spec()
