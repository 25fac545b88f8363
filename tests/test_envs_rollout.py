"""Episodes with lerobot-eval's protocol, checked against lerobot's own eval machinery."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

from eebench.envs.metaworld import Look
from eebench.envs.rollout import EpisodeResult, run_task
from eebench.errors import EEBenchError


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    # On a shared 2-core machine, 2 torch threads spin against other processes: ~10x slower per chunk.
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny():
    from eebench.policies.load import load_policy

    return load_policy("smolvla-tiny")


def test_two_short_episodes(tiny, tmp_path):
    seen = []
    res = run_task(
        tiny, "reach", 2, look=Look("fast", 64), max_steps=30, videos_dir=tmp_path, video_episodes=1,
        record_actions=True, progress=seen.append,
    )
    assert [r.seed for r in res] == [1000, 1001] and [r.episode for r in res] == [0, 1]
    assert seen == res
    for r in res:
        assert isinstance(r, EpisodeResult)
        assert (r.task, r.group, r.render) == ("reach-v3", "easy", "fast@64")
        assert r.steps == 30 and r.success is False  # random weights never succeed
        assert r.actions.shape == (30, 4) and np.isfinite(r.actions).all()
        assert r.reward > 0  # Meta-World's shaped reward
        # tiny preset: n_action_steps=5, so 30 steps run the model 6 times
        assert r.chunk_calls == 6 and r.latency_ms > 0
    assert res[0].video and os.path.getsize(res[0].video) > 1000 and res[1].video is None
    assert not np.array_equal(res[0].actions, res[1].actions)
    row = res[0].row("smolvla-tiny", exits_id=None)
    assert list(row) == ["policy", "exits_id", "benchmark", "group", "task", "V", "A", "D", "episode", "seed",
                         "success", "steps", "reward", "latency_ms", "render"]
    # per-episode noise: the same episode again gives the same actions
    again = run_task(tiny, "reach", 1, look=Look("fast", 64), max_steps=30, record_actions=True)
    np.testing.assert_array_equal(again[0].actions, res[0].actions)


def test_budgets_run_inside_the_handles_use_budget(tiny):
    """Each budget's episodes run inside the handle's own ``use_budget(budget, mode=...)``: the
    mode reaches the policy once, as it is; a budget for a handle without use_budget is an error."""
    from contextlib import contextmanager

    from eebench.budget import Budget

    entered = []

    class Budgeted:  # tiny's parts, with a use_budget that says what it was asked
        policy, preprocessor, postprocessor = tiny.policy, tiny.preprocessor, tiny.postprocessor

        @contextmanager
        def use_budget(self, budget, mode):
            entered.append((budget, mode))
            yield

    budgets = [Budget(4, 4, 3), Budget(8, 8, 10)]
    res = run_task(Budgeted(), "reach", 1, look=Look("fast", 64), max_steps=5, budgets=budgets, mode="truncate")
    assert entered == [(Budget(4, 4, 3), "truncate"), (Budget(8, 8, 10), "truncate")]
    assert [r.budget for r in res] == budgets
    assert res[0].row("x")["V"] == 4
    with pytest.raises(EEBenchError, match="use_budget"):
        run_task(tiny, "reach", 1, look=Look("fast", 64), max_steps=5, budgets=[Budget(4, 4, 3)])


def test_matches_lerobot_eval(tiny):
    """Our rollout == lerobot's own eval_policy/rollout, episode by episode and action by action.

    lerobot's side uses its own env factory and its own (unsubclassed) MetaworldEnv, seeded as
    lerobot-eval seeds it (env seed s) for episode seeds 1000 and 1001; its policy draws its
    flow-matching noise from the same per-episode generator eebench uses (EpisodeNoise), where
    lerobot-eval would draw it from one global stream after set_seed (see
    benchmarks/noise_parity.py for that comparison, in distribution).
    """
    import torch
    from lerobot.envs.configs import MetaworldEnv as MetaworldEnvConfig
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy

    from eebench.envs.rollout import EpisodeNoise, lerobot_sampling_noise

    task, limit, seeds = "plate-slide-v3", 15, [1000, 1001]
    cfg = MetaworldEnvConfig(task=task)
    vec = make_env(cfg, n_envs=1)[task][0]
    vec.envs[0]._max_episode_steps = limit  # lerobot's rollout reads its step limit from here
    env_pre, env_post = make_env_pre_post_processors(cfg, tiny.policy.config)
    theirs = []
    for s in seeds:  # lerobot-eval run with --seed=s --eval.n_episodes=1
        with torch.no_grad(), lerobot_sampling_noise(tiny.policy, EpisodeNoise.for_policy(tiny.policy, [s])):
            info = eval_policy(vec, tiny.policy, env_pre, env_post, tiny.preprocessor, tiny.postprocessor,
                               n_episodes=1, start_seed=s, return_episode_data=True)
        theirs.append((info["per_episode"][0], info["episodes"]["action"][:-1]))  # last action is padding

    ours = run_task(tiny, task, 2, look=Look("faithful"), max_steps=limit, record_actions=True)
    for r, (ep, actions) in zip(ours, theirs, strict=True):
        assert r.seed == ep["seed"]
        assert r.success == ep["success"]
        assert r.reward == pytest.approx(ep["sum_reward"], rel=1e-6)
        assert r.steps == len(actions) == limit
        torch.testing.assert_close(torch.from_numpy(r.actions), actions.float(), rtol=0, atol=1e-6)


def test_batch_of_four_equals_batch_of_one(tiny):
    """--batch-size 4 steps four episodes through one vector env (one policy call per step) and
    gives each the row it gets alone: same success and steps; the summed reward up to float32
    round-off of a batched matmul (~1e-7 per action)."""
    kw = dict(look=Look("fast", 64), max_steps=20, record_actions=True)
    alone = run_task(tiny, "reach", 4, **kw)
    together = run_task(tiny, "reach", 4, batch_size=4, **kw)
    assert [r.seed for r in together] == [1000, 1001, 1002, 1003]
    for a, b in zip(alone, together, strict=True):
        assert (a.seed, a.success, a.steps, a.chunk_calls) == (b.seed, b.success, b.steps, b.chunk_calls)
        assert a.reward == pytest.approx(b.reward, rel=1e-6)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-5)
    assert len({r.reward for r in together}) == 4  # four different episodes, not one four times


def _ends_at(env, step: int):
    """Make ``env`` (a lerobot MetaworldEnv) terminate at its ``step``-th step of every episode."""
    original, count = env.step, [0]

    def step_then_end(action):
        count[0] += 1
        out = list(original(action))
        out[2] = out[2] or count[0] == step  # terminated
        return tuple(out)

    def reset(**kw):
        count[0] = 0
        return type(env).reset(env, **kw)

    env.step, env.reset = step_then_end, reset
    return lambda: env.__dict__.pop("step") and env.__dict__.pop("reset")


@pytest.mark.parametrize("controlled", [False, True], ids=["static", "controller"])
def test_ended_episodes_leave_the_model_batch(tiny, controlled):
    """Episode 1 of a batch of two ends at step 7: from the next chunk on the model runs episode 0's
    row alone (its row, noise and controller state untouched; the ended one's env is frozen), and
    each episode's row equals the one it gets alone."""
    from eebench.envs.metaworld import cached_env

    if controlled:
        from eebench.controllers import parse_controller
        from eebench.controllers.runtime import ControlledHandle
        from eebench.policies.exited import ExitedPolicy

        exited = ExitedPolicy.load("smolvla-tiny")
        handle = ControlledHandle(exited, parse_controller("adaptive-steps:threshold=0.1").bind(exited))
        handle.task = "reach-v3"
        owner, name = handle, "next_chunk"  # where the batch of each chunk arrives
    else:
        handle = tiny
        owner, name = tiny.policy, "predict_action_chunk"
    sizes = []
    original = getattr(owner, name)
    k = handle.policy.config.n_action_steps
    kw = dict(look=Look("fast", 64), max_steps=4 * k, record_actions=True)
    ended = 2 * k - 3  # inside the second chunk
    try:
        setattr(owner, name, lambda batch, *a, **kws: sizes.append(len(batch["observation.state"])) or
                original(batch, *a, **kws))
        restore = _ends_at(cached_env("reach-v3", Look("fast", 64), slot=1), ended)
        together = run_task(handle, "reach", 2, batch_size=2, **kw)
        restore()
        assert sizes == [2, 2, 1, 1]  # chunks at steps 0, k, 2k, 3k: episode 1 ended in the second
        assert together[1].steps == ended and together[0].steps == 4 * k
        alone = run_task(handle, "reach", 2, **kw)  # episode 1 alone runs to the step limit
    finally:
        delattr(owner, name)
    a, b = alone[0], together[0]
    assert (a.success, a.steps, a.chunk_calls) == (b.success, b.steps, b.chunk_calls)
    np.testing.assert_allclose(a.actions, b.actions, atol=1e-5)
    np.testing.assert_allclose(alone[1].actions[:ended], together[1].actions, atol=1e-5)
    if controlled:
        assert [r.report["chunks"] for r in together] == [4, 2]


def test_only_the_frames_the_policy_reads_are_rendered(tiny, monkeypatch):
    """Meta-World renders an observation only where the policy runs the model on it (once per
    n_action_steps, plus the reset); recording frames renders every step; rows are the same."""
    from eebench.envs.metaworld import _env_class

    renders = []
    base = _env_class().__mro__[1]  # lerobot's MetaworldEnv: its _format_raw_obs renders
    original = base._format_raw_obs
    monkeypatch.setattr(base, "_format_raw_obs", lambda self, raw: renders.append(1) or original(self, raw))
    kw = dict(look=Look("fast", 64), max_steps=20, record_actions=True)
    [lazy] = run_task(tiny, "reach", 1, **kw)
    lazy_renders = len(renders)
    renders.clear()
    [full] = run_task(tiny, "reach", 1, keep_frames=True, **kw)
    n_action_steps = tiny.policy.config.n_action_steps
    assert full.steps == lazy.steps == 20 and len(renders) == 21  # the reset and every step
    # the reset's frame (read at step 0), then the one each later model run reads (steps k, 2k, ...;
    # the last, at step 20, is cut off by the step limit after its frame was rendered)
    assert n_action_steps > 1 and lazy_renders == 1 + 20 // n_action_steps
    assert (lazy.success, lazy.reward, lazy.chunk_calls) == (full.success, full.reward, full.chunk_calls)
    np.testing.assert_array_equal(lazy.actions, full.actions)


def test_workers_equal_in_process(tiny):
    """The one pool (eebench.backends.LocalBackend): two spawned workers, each rebuilding the policy
    from its recipe, give the rows this process gives, every episode reported as it ends."""
    from eebench.backends import LocalBackend, PolicyRecipe, Unit, UnitJob

    kw = {"look": Look("fast", 64), "max_steps": 10, "record_actions": True}
    here = [r for task in ("reach", "door-open") for r in run_task(tiny, task, 1, **kw)]
    job = UnitJob(PolicyRecipe("smolvla-tiny"), "metaworld", "fast@64", 1000, 10, threads=1, record_actions=True)
    units = [Unit("reach-v3", None, "exits", (0,)), Unit("door-open-v3", None, "exits", (0,))]
    events = []
    LocalBackend(workers=2).run(job, units, lambda unit, result: events.append((unit, result)))
    there = [r for u in units for v, r in events if v == u]
    assert [(r.task, r.seed) for r in there] == [("reach-v3", 1000), ("door-open-v3", 1000)]
    assert sorted(r.task for _, r in events) == ["door-open-v3", "reach-v3"]
    for a, b in zip(here, there, strict=True):
        assert (a.task, a.steps, a.success) == (b.task, b.steps, b.success)
        assert a.reward == pytest.approx(b.reward)
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-5)
    with pytest.raises(EEBenchError, match="picklable"):
        LocalBackend(workers=2, handle=tiny).run(job, units, lambda unit, result: None)


def test_episode_bar_counts(tiny):
    from eebench.envs.progress import EpisodeBar

    with EpisodeBar(["reach-v3"], 2, disable=True) as bar:
        run_task(tiny, "reach", 2, look=Look("fast", 64), max_steps=5, progress=bar)
    assert bar.done == {"reach-v3": 2} and bar.progress.tasks[bar.total].completed == 2
    assert bar.progress.tasks[bar.rows["reach-v3"]].fields["steps"] == 10


def test_episode_ends_at_first_success():
    """Drive run_task with Meta-World's scripted expert as the 'policy': it must stop at the first
    success, exactly where the demos recorder (same env, same seed) stops."""
    import torch

    from eebench.envs.metaworld import cached_env
    from eebench.testbed.demos import expert_episode

    look = Look("fast", 64)
    env = cached_env("drawer-close-v3", look)

    class Expert(torch.nn.Module):
        def reset(self):
            pass

        def select_action(self, batch):
            return torch.from_numpy(env.expert_action())[None]

    class Handle:
        policy = Expert()

        @staticmethod
        def preprocessor(batch):
            return batch

        @staticmethod
        def postprocessor(action):
            return action

    res = run_task(Handle(), "drawer-close", 2, look=look)
    ok, demo = expert_episode(env, 1001)
    assert ok and res[1].success and res[1].steps == len(demo.actions) < 500
    assert res[0].success and res[0].chunk_calls == res[0].steps  # no action queue: every call is an inference
    with pytest.raises(EEBenchError, match="episode limit"):
        run_task(Handle(), "drawer-close", 1, look=look, max_steps=501)
