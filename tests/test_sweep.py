"""Declared sweeps: specs and units, the local backend against a local 2-CPU Ray instance, a Ray
actor killed mid-sweep, shards joined by `results merge`, and the CLI's --list and --dry-run."""

from __future__ import annotations

import forked
import pytest
from helpers import cli_env

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.sweep.spec import SweepSpec, builtin, from_dict, load_toml
from eebench.sweep.units import plan_units, shard

# 2 episodes x 2 budgets (full and (4,8,3)) x 2 modes of reach-v3, 10 steps each, fast look:
# 8 units of one episode.
SMALL = SweepSpec(name="small", policy="smolvla-tiny", tasks="reach", budgets=("4,8,3",), modes=("exits", "truncate"),
                  episodes=2, look="fast", image_size=64, max_steps=10)
N = 8
KEY = ["task", "V", "A", "D", "mode", "episode", "seed", "render", "step_limit", "policy", "policy_id", "exits_id"]
OUTCOME = ["success", "steps", "reward"]


def _rows(path):
    from eebench.store import ResultsStore

    with ResultsStore.open(path) as store:
        return store.episodes(mode=None).sort_values(KEY)[KEY + OUTCOME].reset_index(drop=True)


def _request(tmp, name, **kw):
    from eebench.sweep.run import SweepRequest

    return SweepRequest(SMALL, block=1, results=str(tmp / f"{name}.sqlite"), **kw)


# --- specs and units (no model) -----------------------------------------------------------------


def test_toml_spec_and_its_errors(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('policy = "smolvla-tiny"\ntasks = "reach,push"\naxes = ["v", "d"]\nsteps = [1, 3]\n'
                    'modes = ["exits", "truncate"]\nepisodes = 4\nlook = "fast"\nexit_depths = [2, 4]\n')
    spec = load_toml(path)
    assert (spec.name, spec.axes, spec.steps, spec.modes, spec.exit_depths) == (
        "mine", ("v", "d"), (1, 3), ("exits", "truncate"), (2, 4))
    assert from_dict({"axes": "grid"}, "g").grid
    with pytest.raises(EEBenchError, match="did you mean 'episodes'"):
        from_dict({"episode": 3}, "x")
    with pytest.raises(EEBenchError, match="unknown sweep mode 'trunc'.*did you mean 'truncate'"):
        from_dict({"modes": ["trunc"]}, "x")
    with pytest.raises(EEBenchError, match="not valid TOML"):
        (tmp_path / "bad.toml").write_text("episodes = = 3")
        load_toml(tmp_path / "bad.toml")
    assert builtin("paper-libero-kv").modes == ("exits", "no-kv-synthesis")


def test_units_blocks_and_shards():
    units = plan_units(["a", "b"], [Budget(8, 8, 10), Budget(4, 8, 10)], ["exits", "truncate"], episodes=5, block=2)
    assert len(units) == 2 * 2 * 2 * 3 and units[0].episodes == (0, 1) and units[2].episodes == (4,)
    parts = [shard(units, f"{k}/3") for k in (1, 2, 3)]
    assert sorted(u for p in parts for u in p) == sorted(units)  # disjoint and complete
    assert units[0].without([0, 1]) is None and units[0].without([1]).episodes == (0,)
    with pytest.raises(EEBenchError, match="K/N"):
        shard(units, "3")


def test_sweep_list_and_unknown_name_through_the_cli():
    out = forked.run(["sweep", "--list"], env=cli_env())
    assert out.returncode == 0, out.stderr
    for name in ("paper-metaworld-heatmap", "paper-libero-truncation", "paper-libero-kv"):
        assert name in out.stdout
    assert max(len(line) for line in out.stdout.splitlines()) <= 80
    bad = forked.run(["sweep", "paper-metaworld-heatmp", "--policy", "smolvla-tiny"], env=cli_env())
    assert bad.returncode == 2 and "did you mean 'paper-metaworld-heatmap'" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


# --- running: local, Ray, killed actor, shards ------------------------------------------------------


@pytest.fixture(scope="module")
def local_store(tmp_path_factory):
    """SMALL run in this process (the reference rows), then re-run: nothing left to write."""
    from eebench.sweep.run import run_sweep

    tmp = tmp_path_factory.mktemp("sweep")
    req = _request(tmp, "local")
    first = run_sweep(req, show_progress=False)
    assert first["written"] == N and first["to_run"] == N
    rows = _rows(tmp / "local.sqlite")
    assert sorted(set(rows["mode"])) == ["exits", "truncate"] and set(rows["step_limit"]) == {10}
    truncated = rows[(rows["V"] == 4) & (rows["mode"] == "truncate")]["reward"].tolist()
    exited = rows[(rows["V"] == 4) & (rows["mode"] == "exits")]["reward"].tolist()
    assert truncated != exited  # the mode reached the policy
    again = run_sweep(req, show_progress=False)
    assert (again["written"], again["stored"], again["to_run"]) == (0, N, 0)
    from eebench.store import ResultsStore

    with ResultsStore.open(tmp / "local.sqlite", create=False) as store:
        [run] = store.runs().to_dict("records")
    assert run["policy_revision"] and run["policy_revision"] in set(rows["policy_id"])  # as eval records it
    return tmp / "local.sqlite"


@pytest.fixture(scope="module")
def ray_instance():
    pytest.importorskip("ray")
    import ray

    from eebench.backends import RayBackend

    # A local 2-CPU instance with this process's env; both tests share its two actors (each
    # loads the policy once: most of these tests' time).
    backend = RayBackend(workers=2, num_cpus=2, keep_actors=True)
    backend._connect(local_env=True)
    yield ray, backend
    backend.close()
    ray.shutdown()


def test_local_and_ray_backends_write_identical_rows(local_store, ray_instance, tmp_path):
    from eebench.sweep.run import run_sweep

    summary = run_sweep(_request(tmp_path, "ray", backend="ray", workers=2), show_progress=False,
                        backend=ray_instance[1])
    assert summary["written"] == N
    assert _rows(tmp_path / "ray.sqlite").equals(_rows(local_store))


def test_a_killed_ray_actor_loses_and_duplicates_nothing(local_store, ray_instance, tmp_path):
    from eebench.sweep.run import run_sweep

    ray, backend = ray_instance
    killed = []

    def kill_one_busy_actor(unit, result):
        if not killed and backend.busy_actors():
            killed.append(backend.busy_actors()[0])
            ray.kill(killed[0])

    summary = run_sweep(_request(tmp_path, "killed", backend="ray", workers=2), show_progress=False,
                        backend=backend, on_written=kill_one_busy_actor)
    assert killed, "no actor was busy after the first episode"
    assert summary["written"] == N  # every episode written exactly once, the lost unit run again
    assert _rows(tmp_path / "killed.sqlite").equals(_rows(local_store))


def test_actors_the_cluster_has_no_room_for_end_the_run_in_one_line(ray_instance, tmp_path):
    """An actor asking for a GPU on a CPU-only cluster is never placed: the run stops (resume advice), never hangs."""
    from eebench.backends import RayBackend
    from eebench.sweep.run import run_sweep

    with pytest.raises(EEBenchError, match="no Ray actor is left .*no node with room.*re-run the same command"):
        run_sweep(_request(tmp_path, "gpu"), show_progress=False, backend=RayBackend(workers=1, gpus_per_worker=1))
    from eebench.store import ResultsStore

    with ResultsStore.open(tmp_path / "gpu.sqlite", create=False) as store:
        assert store.runs()["status"].tolist() == ["failed"] and store.episodes(mode=None).empty


def test_shards_merge_into_the_whole_sweep(local_store, tmp_path):
    from eebench.merge import merge_stores
    from eebench.sweep.run import run_sweep

    for k in (1, 2):
        assert run_sweep(_request(tmp_path, f"shard{k}", shard=f"{k}/2"), show_progress=False)["written"] == N // 2
    shards = [tmp_path / "shard1.sqlite", tmp_path / "shard2.sqlite"]
    counts = merge_stores(shards, tmp_path / "all.sqlite")
    assert (counts["runs"], counts["episodes"]) == (2, N)
    assert _rows(tmp_path / "all.sqlite").equals(_rows(local_store))


# --- results merge of overlapping stores (no model) -------------------------------------------------


def _store_with(path, episodes, policy="p", distil=False):
    from eebench.budget import Budget
    from eebench.store import DistilMetric, EpisodeRecord, ResultsStore

    with ResultsStore.open(path) as store:
        run = store.start_run("eval", policy=policy, exits_id="none", argv=["eebench", "eval", str(path)])
        store.add_episodes(run, [
            EpisodeRecord(policy=policy, exits_id="none", benchmark="metaworld", group="easy", task="reach-v3",
                          budget=Budget(8, 8, 10), episode=i, seed=1000 + i, success=i % 2 == 0, steps=10 + i,
                          reward=float(i))
            for i in episodes
        ])
        if distil:
            store.add_distil_metric(run, DistilMetric(policy=policy, exits_id="none", axis="vlm", depth=2,
                                                      metric="loss", value=0.5, step=1))
        store.finish_run(run)
    return path


def test_merge_of_overlapping_stores_is_their_union(tmp_path):
    from eebench.store import ResultsStore

    a = _store_with(tmp_path / "a.sqlite", range(0, 6))
    b = _store_with(tmp_path / "b.sqlite", range(3, 9), distil=True)
    out = tmp_path / "out.sqlite"
    first = forked.run(["results", "merge", str(a), str(b), "--out", str(out), "--json"], env=cli_env())
    assert first.returncode == 0, first.stderr
    import json

    counts = json.loads(first.stdout)
    assert (counts["runs"], counts["episodes"], counts["distil_records"]) == (2, 9, 1)
    from eebench.merge import merge_stores

    again = merge_stores([a, b], out)  # idempotent
    assert (again["runs"], again["runs_known"], again["episodes"], again["distil_records"]) == (0, 2, 0, 0)
    with ResultsStore.open(out) as store:
        eps, runs = store.episodes(), store.runs()
        assert sorted(eps["episode"]) == list(range(9)) and store.count("distil_records") == 1
        provenance = [json.loads(x)["merged_from"]["store"] for x in runs["extra"]]
        assert provenance == [str(a.resolve()), str(b.resolve())]
        # episodes 3-5 are in both: kept once, from the first store's run
        by_run = dict(zip(eps["episode"], eps["run_id"], strict=True))
        assert {by_run[i] for i in range(6)} == {runs["id"][0]} and {by_run[i] for i in (6, 7, 8)} == {runs["id"][1]}
    bad = forked.run(["results", "merge", str(tmp_path / "nope.sqlite"), "--out", str(out)], env=cli_env())
    assert bad.returncode == 2 and "does not exist" in bad.stderr


def test_dry_run_of_the_paper_heatmap_prints_units_and_an_estimate(local_store):
    out = forked.run(["sweep", "paper-metaworld-heatmap", "--policy", "smolvla-tiny", "--dry-run",
                      "--results", str(local_store)], env=cli_env())
    assert out.returncode == 0, out.stderr
    # smolvla-tiny has 8 layers: the paper's SmolVLA exits (quarters) are 2, 4, 6
    assert "50 tasks, exits V [2, 4, 6] A [2, 4, 6]" in " ".join(out.stdout.split())
    assert "(2,8,10)" in out.stdout and "(8,8,1)" in out.stdout
    assert "16500 episodes" in out.stdout and "estimate: " in out.stdout and "ms per env step" in out.stdout
