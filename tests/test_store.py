"""The results store through its real write path: idempotency, resume after SIGKILL, concurrency."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.store import SCHEMA_VERSION, DistilMetric, EpisodeRecord, ProfileRecord, ResultsStore, resolve_path

ROOT = Path(__file__).resolve().parent.parent
WRITER = Path(__file__).resolve().parent / "store_writer.py"


def episode(task="reach-v3", ep=0, budget=Budget(16, 16, 10), success=True, render="default"):
    return EpisodeRecord("p", "none", "metaworld", "easy", task, budget, ep, 1000 + ep, success, 50, 3.0, 12.0, render)


def test_idempotent_reinsert_and_resume_set(tmp_path):
    store = ResultsStore.open(tmp_path / "s.sqlite")
    run = store.start_run("eval", policy="p", device="cpu")
    assert [store.add_episode(run, episode(ep=i)) for i in range(3)] == [True] * 3
    # a re-run of the same episodes (even with another outcome) changes nothing
    run2 = store.start_run("eval", policy="p", device="cpu")
    assert store.add_episodes(run2, [episode(ep=i, success=False) for i in range(4)]) == 1
    assert store.count("episodes") == 4
    df = store.episodes(benchmark="metaworld")
    assert df.sort_values("episode")["success"].tolist() == [True, True, True, False]
    assert store.finished_episodes("p", "none", "metaworld", "reach-v3", Budget(16, 16, 10)) == {
        (i, 1000 + i) for i in range(4)
    }
    # other budget or render are other episodes
    assert store.finished_episodes("p", "none", "metaworld", "reach-v3", Budget(8, 16, 10)) == set()
    assert store.add_episode(run, episode(ep=0, render="fast64"))
    assert store.finished_episodes("p", "none", "metaworld", "reach-v3", Budget(16, 16, 10), render="fast64") == {
        (0, 1000)
    }


def test_runs_carry_provenance(tmp_path):
    store = ResultsStore.open(tmp_path / "s.sqlite")
    run = store.start_run("profile", policy="p", policy_revision="abc", exits_id="ex1", exits_hash="h1",
                          device="cuda:0 NVIDIA H100", extra={"n": 3}, argv=["eebench", "profile"])
    store.finish_run(run, "interrupted")
    row = store.runs().iloc[0]
    assert row["kind"] == "profile" and row["status"] == "interrupted"
    assert row["policy_revision"] == "abc" and row["exits_id"] == "ex1" and row["exits_hash"] == "h1"
    assert row["device"] == "cuda:0 NVIDIA H100" and row["command"] == "eebench profile"
    assert row["eebench_version"] == "0.1.0"
    assert row["torch_version"] not in (None, "") and row["lerobot_version"] == "0.6.1"
    assert row["git_revision"] == "unknown" or len(row["git_revision"].split("+")[0]) == 40
    assert row["started_at"].endswith("+00:00") and row["ended_at"].endswith("+00:00")
    with pytest.raises(ValueError):
        store.start_run("train")


def test_finishing_marks_each_outcome(tmp_path):
    """ok on return, failed on an error, interrupted on Ctrl-C/SIGTERM (with `kept`: one Interrupted line)."""
    from eebench.errors import Interrupted, Terminated

    store = ResultsStore.open(tmp_path / "s.sqlite")
    runs = [store.start_run("eval") for _ in range(5)]
    with store.finishing(runs[0]):
        pass
    with pytest.raises(ValueError), store.finishing(runs[1]):
        raise ValueError("boom")
    with pytest.raises(Interrupted) as caught, store.finishing(runs[2], kept=lambda: "2 episodes kept", resume="again"):
        raise Terminated()
    assert str(caught.value) == "interrupted by SIGTERM: 2 episodes kept (again)" and caught.value.exit_code == 143
    with pytest.raises(KeyboardInterrupt), store.finishing(runs[3]):  # no `kept`: the interrupt goes on as it is
        raise KeyboardInterrupt
    with pytest.raises(Interrupted), store.finishing(runs[4], kept=lambda: "x", resume="y") as handle:
        handle.id = None  # a run not started yet: nothing to finish
        raise KeyboardInterrupt
    assert store.runs()["status"].tolist() == ["ok", "failed", "interrupted", "interrupted", "running"]


def test_profile_key_replaces_and_distil_rows(tmp_path):
    store = ResultsStore.open(tmp_path / "s.sqlite")
    run = store.start_run("profile", policy="p", device="cpu")
    rec = ProfileRecord(
        "p",
        "none",
        Budget(16, 16, 10),
        "cpu",
        "float32",
        gflops_profiler=318.0,
        latency_median_ms=40.0,
        breakdown={"prefix": 200.0},
        inputs={"res": 512},
    )
    store.add_profile(run, rec)
    store.add_profile(run, ProfileRecord(**{**rec.__dict__, "latency_median_ms": 35.0}))
    store.add_profile(run, ProfileRecord(**{**rec.__dict__, "inputs": {"res": 224}}))
    prof = store.profiles(policy="p")
    assert len(prof) == 2 and sorted(prof["latency_median_ms"]) == [35.0, 40.0]
    store.add_distil_metric(run, DistilMetric("p", "ex1", "vlm", 8, "loss", 0.5, step=10))
    assert store.distil_metrics()[["axis", "depth", "value"]].values.tolist() == [["vlm", 8, 0.5]]
    with pytest.raises(ValueError):
        store.add_distil_metric(run, DistilMetric("p", "ex1", "both", 8, "loss", 0.5))


def test_open_errors_and_path_resolution(tmp_path, monkeypatch):
    with pytest.raises(EEBenchError, match="no results store"):
        ResultsStore.open(tmp_path / "missing.sqlite", create=False)
    monkeypatch.setenv("EEBENCH_RESULTS", str(tmp_path / "env.sqlite"))
    assert resolve_path(None) == tmp_path / "env.sqlite"
    assert resolve_path(tmp_path / "x.sqlite") == tmp_path / "x.sqlite"
    monkeypatch.delenv("EEBENCH_RESULTS")
    assert resolve_path(None) == Path("results/eebench.sqlite")
    junk = tmp_path / "junk.sqlite"
    junk.write_text("not a database" * 100)
    with pytest.raises(EEBenchError, match="not an eebench results store"):
        ResultsStore.open(junk)
    store = ResultsStore.open(tmp_path / "s.sqlite")
    assert store._conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert [tuple(r) for r in store._conn.execute("SELECT version FROM schema_version")] == [(SCHEMA_VERSION,)]


def _writer_env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_resume_after_killed_writer(tmp_path):
    path = tmp_path / "killed.sqlite"
    proc = subprocess.Popen([sys.executable, str(WRITER), str(path), "w", "4", "25", "0.01"],
                            cwd=ROOT, env=_writer_env(), stdout=subprocess.PIPE, text=True)
    reported = 0
    deadline = time.monotonic() + 30
    while reported < 30 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        reported = int(line.split()[1])
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert reported >= 30, "the writer died before being killed"
    store = ResultsStore.open(path)
    assert store.integrity_ok()
    n = store.count("episodes")
    assert reported <= n <= reported + 1  # every committed episode survived; at most one was unreported
    assert n < 100
    runs = store.runs()
    assert runs["status"].tolist() == ["running"]  # killed: never finished
    assert runs["state"].tolist() == ["stale"]  # and `results runs` says its process is gone
    store.close()
    # the re-run fills exactly the rest
    done = subprocess.run([sys.executable, str(WRITER), str(path), "w", "4", "25"], cwd=ROOT, env=_writer_env(),
                          capture_output=True, text=True, check=True)
    new = int(done.stdout.split()[-1]) if done.stdout.strip() else 0
    store = ResultsStore.open(path)
    assert new == 100 - n
    assert store.count("episodes") == 100 and store.integrity_ok()
    df = store.episodes()
    assert not df.duplicated(["task", "episode", "seed"]).any()


def _concurrent_worker(path: str, worker: str) -> None:
    from store_writer import write

    write(path, worker, 3, 40)
    write(path, "shared", 2, 30)  # both processes also race on the same rows


def test_two_concurrent_writer_processes(tmp_path):
    path = str(tmp_path / "concurrent.sqlite")
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_concurrent_worker, args=(path, f"w{i}")) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    store = ResultsStore.open(path)
    df = store.episodes()
    assert len(df) == 2 * 3 * 40 + 2 * 30
    for w in ("w0", "w1"):
        assert (df["task"].str.startswith(f"task-{w}-")).sum() == 120
    assert (df["task"].str.startswith("task-shared-")).sum() == 60
    assert store.count("runs") == 4 and set(store.runs()["status"]) == {"ok"}
    assert store.integrity_ok()


def test_write_waits_for_a_lock_held_by_another_connection(tmp_path):
    path = tmp_path / "lock.sqlite"
    store = ResultsStore.open(path)
    run = store.start_run("eval", policy="p")
    other = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")  # another process holding the write lock
    import threading

    threading.Timer(0.5, lambda: other.execute("COMMIT")).start()
    t0 = time.monotonic()
    assert store.add_episode(run, episode())
    assert time.monotonic() - t0 >= 0.4


def test_the_stores_frozen_defaults_are_the_benchmarks_own():
    """The store fills a record's missing look and step limit from its own frozen table (it imports
    no benchmark code); they must be what each benchmark gives (a drift would need a migration)."""
    from eebench.envs.libero import suite_step_limits
    from eebench.envs.registry import BENCHMARKS, benchmark_spec
    from eebench.store import records

    assert set(records.STOCK_LOOKS) == set(records.STEP_LIMITS) == set(BENCHMARKS)
    for name in BENCHMARKS:
        spec = benchmark_spec(name)
        assert records.STOCK_LOOKS[name] == str(spec.default_look())
    assert records.STEP_LIMITS["libero"] == suite_step_limits()
    assert records.STEP_LIMITS["metaworld"] == benchmark_spec("metaworld").episode_limit("easy", "reach-v3")
    import subprocess
    import sys

    probe = "import sys, eebench.store; print(sorted(m for m in sys.modules if m.startswith('eebench.envs')))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # the store does not import the benchmarks


def test_threads_creating_one_new_store_all_open_it(tmp_path):
    """A server stores two sessions' first episodes at once, in two threads, into a store that does
    not exist yet: both must open one complete store (a shared temporary name made one thread
    delete the file the other was building: 'disk I/O error', then 'No such file or directory')."""
    import threading

    path = tmp_path / "new.sqlite"
    barrier = threading.Barrier(8)
    errors: list[BaseException] = []

    def open_and_write(i: int) -> None:
        barrier.wait()
        try:
            with ResultsStore.open(path) as store:
                store.start_run("eval", policy=f"p{i}")
        except BaseException as err:  # noqa: BLE001 - the assertion below reports it
            errors.append(err)

    threads = [threading.Thread(target=open_and_write, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert errors == []
    with ResultsStore.open(path, create=False) as store:
        assert store.count("runs") == 8 and store.integrity_ok()
    assert not [p.name for p in tmp_path.iterdir() if ".new" in p.name]  # no temporary file left
