"""Meta-World registry, --tasks resolution and env construction on the real simulator."""

import os
import sqlite3
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import forked
import numpy as np
import pytest

from eebench.envs import metaworld as mw
from eebench.errors import EEBenchError


def test_registry_is_lerobots():
    from lerobot.envs import metaworld as lmw

    assert mw.GROUPS == lmw.DIFFICULTY_TO_TASKS
    assert {g: len(t) for g, t in mw.GROUPS.items()} == {"easy": 28, "medium": 11, "hard": 6, "very_hard": 5}
    assert sorted(mw.TASKS) == sorted(lmw.TASK_DESCRIPTIONS) and len(mw.TASKS) == 50
    assert mw.task_description("push") == lmw.TASK_DESCRIPTIONS["push-v3"]


def test_resolve_tasks():
    refs = mw.resolve_tasks("reach, hard,push-v3,metaworld-door-open-v3")
    names = [r.name for r in refs]
    assert names[0] == "reach-v3" and names[1:7] == mw.GROUPS["hard"] and names[-1] == "door-open-v3"
    assert len(names) == len(set(names))  # push-v3 (in hard) not repeated
    assert [r.group for r in refs][:2] == ["easy", "hard"]
    assert len(mw.resolve_tasks("all")) == 50
    assert [r.name for r in mw.resolve_tasks("very_hard,easy")][:5] == mw.GROUPS["very_hard"]


@pytest.mark.parametrize(
    "spec, hint",
    [("pussh", "did you mean 'push-v3'"), ("medum", "did you mean 'medium'"), ("drawr-open", "'drawer-open-v3'")],
)
def test_unknown_task_suggests(spec, hint):
    with pytest.raises(EEBenchError) as err:
        mw.resolve_tasks(f"reach,{spec}")
    msg = str(err.value)
    assert hint in msg and "\n" not in msg and repr(spec) in msg


def test_empty_spec_and_bad_look():
    with pytest.raises(EEBenchError, match="names no task"):
        mw.resolve_tasks(" , ")
    with pytest.raises(EEBenchError, match="did you mean 'fast'"):
        mw.Look("fsat")
    with pytest.raises(EEBenchError, match="image-size"):
        mw.Look("fast", 4)
    assert mw.Look.from_label(str(mw.Look("fast", 96))) == mw.Look("fast", 96)


@pytest.mark.parametrize(
    "look, size", [(mw.Look("faithful"), 480), (mw.Look("fast", 64), 64), (mw.Look("fast", 128), 128)]
)
def test_env_both_looks(look, size):
    env = mw.cached_env("reach-v3", look)
    obs, info = env.reset(seed=1000)
    assert set(obs) == {"pixels", "agent_pos"}
    assert obs["pixels"].shape == (size, size, 3) and obs["pixels"].dtype == np.uint8
    assert obs["agent_pos"].shape == (4,) and env.raw_obs.shape == (39,)
    np.testing.assert_array_equal(obs["agent_pos"], env.raw_obs[:4])  # lerobot's agent_pos
    assert not mw.is_blank(obs["pixels"])
    assert env.task_description == "Reach a goal position" and env._max_episode_steps == 500
    assert env.action_space.shape == (4,)
    obs2, *_ = env.step(np.zeros(4, np.float32))
    assert not mw.is_blank(obs2["pixels"])


def test_faithful_equals_lerobots_own_env():
    """The faithful look is lerobot's rendering pixel for pixel."""
    from lerobot.envs.metaworld import MetaworldEnv

    ours = mw.cached_env("drawer-close-v3", mw.Look("faithful"))
    mine = ours.reset(seed=1003)[0]
    theirs_env = MetaworldEnv("drawer-close-v3", obs_type="pixels_agent_pos")
    theirs = theirs_env.reset(seed=1003)[0]  # newest context is current: lerobot's env renders right
    np.testing.assert_array_equal(mine["agent_pos"], theirs["agent_pos"])
    np.testing.assert_array_equal(mine["pixels"], theirs["pixels"])
    again = ours.reset(seed=1003)[0]  # ours makes its own context current again
    np.testing.assert_array_equal(again["pixels"], mine["pixels"])


def test_several_envs_and_close_keep_rendering():
    """The 'black frames after env.close()' gotcha: every env makes its own GL context current."""
    a = mw.make_env("window-open-v3", mw.Look("fast", 64))
    b = mw.make_env("window-close-v3", mw.Look("fast", 64))
    fa = a.reset(seed=1000)[0]["pixels"]
    b.reset(seed=1000)
    assert not mw.is_blank(a.reset(seed=1000)[0]["pixels"])
    a.close()
    c = mw.make_env("window-open-v3", mw.Look("fast", 64))
    np.testing.assert_array_equal(c.reset(seed=1000)[0]["pixels"], fa)
    assert not mw.is_blank(b.reset(seed=1000)[0]["pixels"])


HEADLESS = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")


def test_a_gl_backend_set_by_the_user_is_kept_and_a_bad_one_is_one_line():
    code = (
        "from eebench.envs.metaworld import make_env\n"
        "from eebench.errors import EEBenchError\n"
        "try:\n    make_env('reach-v3', 'fast')\nexcept EEBenchError as e:\n    print('ERR', e)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in HEADLESS} | {"MUJOCO_GL": "nope"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("ERR")]
    assert line, out.stdout + out.stderr
    assert "MUJOCO_GL=nope" in line[0] and "set MUJOCO_GL=egl" in line[0]


def test_headless_eval_needs_no_mujoco_gl(tmp_path):
    """MUJOCO_GL unset and no display: egl is picked before MuJoCo is imported (robosuite's convention)."""
    from helpers import cli_env

    env = {k: v for k, v in cli_env().items() if k not in HEADLESS}
    store = tmp_path / "x.sqlite"
    # forked: the server has not imported mujoco, so the child picks its GL backend as a fresh process does
    out = forked.run(["eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "5",
                      "--render", "fast", "--results", str(store)], env=env, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    with sqlite3.connect(store) as conn:
        assert conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0] > 0
