"""A sweep on a two-node Ray cluster set up as a user sets one up on one machine (`ray start --head`,
then `ray start --address` with its own ports), its second node killed mid-sweep: no episode is lost
or written twice, and the run finishes on the node that is left."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from helpers import CLI, ROOT, cli_env

pytestmark = [pytest.mark.slow, pytest.mark.cluster]  # opt-in: -m cluster
pytest.importorskip("ray")

EPISODES = 3  # per budget and mode: 2 budgets x 2 modes x 3 = 12 units of one episode
SPEC = f"""policy = "smolvla-tiny"
tasks = "reach"
budgets = ["4,8,3"]
modes = ["exits", "truncate"]
episodes = {EPISODES}
look = "fast"
image_size = 64
max_steps = 10
"""
UNITS = 2 * 2 * EPISODES


def _free_ports(n: int) -> list[int]:
    sockets = [socket.socket() for _ in range(n)]
    for s in sockets:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in sockets]
    for s in sockets:
        s.close()
    return ports


def _pids_with(marker: str) -> list[int]:
    """This cluster's processes: every one started under ``ray start`` inherits the marker variable."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if marker.encode() in (entry / "environ").read_bytes().split(b"\0"):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def _node_args(ports: list[int]) -> list[str]:
    names = ("--node-manager-port", "--object-manager-port", "--dashboard-agent-listen-port",
             "--dashboard-agent-grpc-port", "--metrics-export-port", "--runtime-env-agent-port")
    return [str(a) for name, port in zip(names, ports) for a in (name, port)]


@pytest.fixture
def cluster():
    """(address, env, the second node's raylet port); every process of the cluster is ended afterwards."""
    ray = str(Path(sys.executable).with_name("ray"))
    temp = tempfile.mkdtemp(prefix="eer", dir="/tmp")  # short: Ray's socket paths must fit in 107 bytes
    marker = f"EEBENCH_TEST_CLUSTER={temp}"
    # token auth off on both nodes and the driver alike: Ray 2.60 turns it on for a head that finds a
    # ~/.ray/auth_token (any local ray.init writes one) while a node joining it need not
    env = {**cli_env(), "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), marker.split("=")[0]: temp}
    head, second = _free_ports(8), _free_ports(6)
    address = f"127.0.0.1:{head[0]}"
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats"]
    try:
        for args in ([ray, "start", "--head", "--port", head[0], "--temp-dir", temp, "--include-dashboard", "false",
                      "--ray-client-server-port", head[1], *_node_args(head[2:]), *common],
                     [ray, "start", "--address", address, *_node_args(second), *common]):
            out = subprocess.run([str(a) for a in args], env=env, capture_output=True, text=True, timeout=300)
            assert out.returncode == 0, out.stderr[-2000:]
        yield address, env, second[0]
    finally:
        for pid in _pids_with(marker):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(temp, ignore_errors=True)


def _stored(store: Path) -> int:
    try:
        with sqlite3.connect(f"file:{store}?mode=ro", uri=True) as db:
            return db.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    except sqlite3.Error:  # not created yet
        return 0


def _raylet(port: int) -> int:
    """The pid of the raylet listening as node manager on ``port``."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                args = (entry / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if args and args[0].endswith(b"raylet") and f"--node_manager_port={port}".encode() in args:
                return int(entry.name)
    raise AssertionError(f"no raylet with node manager port {port}")


def test_killing_the_second_node_mid_sweep_loses_and_duplicates_nothing(cluster, tmp_path):
    address, env, second_node_port = cluster
    spec, store = tmp_path / "small.toml", tmp_path / "store.sqlite"
    spec.write_text(SPEC)
    sweep = subprocess.Popen([*CLI, "sweep", str(spec), "--backend", "ray", "--address", address, "--workers", "2",
                              "--block", "1", "--results", str(store), "--json"], env=env, cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        while _stored(store) == 0 and sweep.poll() is None:
            time.sleep(0.2)
        killed_at = _stored(store)
        os.kill(_raylet(second_node_port), signal.SIGKILL)  # the node and its actor go; its unit is lost
        out, err = sweep.communicate(timeout=900)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 0, err[-3000:]
    assert 0 < killed_at < UNITS  # the node went mid-sweep
    assert json.loads(out)["written"] == UNITS
    with sqlite3.connect(store) as db:
        keys = db.execute("SELECT task, V, A, D, mode, episode FROM episodes").fetchall()
        runs = db.execute("SELECT status FROM runs").fetchall()
    assert len(keys) == len(set(keys)) == UNITS  # every episode once
    assert runs == [("ok",)]
