"""``eebench serve`` through real sockets on loopback, with the real clients' own code.

* vla-eval: its msgpack messages over a WebSocket (the spec check, a served episode stored with
  the harness's look and step limit, bad frames answered and the next request served), and its
  own in-process runner (Docker off) running LIBERO against ``eebench serve`` in a subprocess.
* lerobot: its gRPC stubs and pickled payloads (a policy setup and observations answered with
  chunks equal to in-process ``predict_action_chunk`` at the same budget and noise; bad and
  oversized messages refused, the next request served).
* lerobot's own ``RobotClient`` (on a hardware-free lerobot ``Robot``) getting actions; pickled
  payloads (``os.system``, ``exec``, ``open``, a sparse tensor) refused before they are built, their
  markers never created; bad values named; a racing ``Ready``; internal errors kept generic.
* vla-eval frames checked before decoding (array bytes, PNG header sides, nesting), values named,
  internal errors kept generic, decode memory bounded across clients.
* ``serve`` refusing bad options, policies, exits and budget maps before it builds a model.
* ``results export --format lerobot-eval`` then ``results import``: the same successes.
"""

from __future__ import annotations

import contextlib
import json
import pickle
import re
import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import forked
import numpy as np
import pytest
from helpers import CLI, cli_env

POLICY = "smolvla-libero-tiny"
BUDGET = "4,6,3"
SENTENCE = "pick up the black bowl between the plate and the ramekin and place it on the plate"

vla_eval = pytest.importorskip("vla_eval", reason="the serve extra (vla-eval) is not installed")
grpc = pytest.importorskip("grpc", reason="the serve extra (grpcio) is not installed")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("serve") / "served.sqlite"


@pytest.fixture(scope="module")
def served(store):
    from eebench.serve.policy import ServedPolicy, ServeRequest

    return ServedPolicy(ServeRequest(policy=POLICY, vad=BUDGET, results=str(store), seed=1000))


def eebench(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return forked.run(args, env=cli_env(), timeout=timeout)


def episodes(store: Path) -> list[dict]:
    with sqlite3.connect(store) as conn:
        conn.row_factory = sqlite3.Row
        return [
            dict(r)
            for r in conn.execute("SELECT e.*, r.extra FROM episodes e JOIN runs r ON r.id = e.run_id ORDER BY e.id")
        ]


# --- vla-eval ------------------------------------------------------------------------------------


def _message(kind: str, payload: dict, seq: int = 1) -> bytes:
    from vla_eval.protocol.messages import Message, MessageType, pack_message

    return pack_message(Message(type=MessageType(kind), payload=payload, seq=seq))


def _reply(ws) -> tuple[str, dict]:
    from vla_eval.protocol.messages import unpack_message

    msg = unpack_message(ws.recv(timeout=120))
    return msg.type.value, msg.payload


def _observation(rng) -> dict:
    return {
        "images": {cam: rng.integers(0, 255, (256, 256, 3), dtype=np.uint8) for cam in ("agentview", "wrist")},
        "task_description": SENTENCE,
        "states": rng.normal(size=8).astype(np.float32),
    }


def test_vla_eval_protocol_specs_episodes_and_bad_frames(served, store):
    """HELLO declares LIBERO's specs (vla-eval's own check finds nothing); bad frames get ERROR and
    the connection goes on; an oversized frame closes its connection and the next one is served;
    an ended episode lands as a run of its own; one that shows another step limit does not."""
    from vla_eval.benchmarks.libero.benchmark import (
        LIBERO_ENV_RESOLUTION,
        LIBEROBenchmark,
    )
    from vla_eval.specs import DimSpec, check_specs
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from eebench.serve.vlaeval import LAYOUTS, VlaEvalServer

    assert LAYOUTS["libero"].image_size == LIBERO_ENV_RESOLUTION
    rng = np.random.default_rng(0)
    server = VlaEvalServer(served, port=0, max_message_mb=1.0)
    with server.start() as handle, connect(handle.url, max_size=None) as ws:
        assert handle.host == "127.0.0.1"
        ws.send(_message("hello", {"harness_version": "test"}))
        kind, hello = _reply(ws)
        assert kind == "hello" and hello["observation_params"] == {"send_wrist_image": True, "send_state": True}
        bench = LIBEROBenchmark(**hello["observation_params"])
        server_specs = [
            {k: DimSpec.from_dict(v) for k, v in hello[s].items()} for s in ("action_spec", "observation_spec")
        ]
        assert (
            check_specs(server_specs[0], bench.get_action_spec(), server_specs[1], bench.get_observation_spec()) == []
        )

        ws.send(b"\xc1 not msgpack")
        assert _reply(ws)[0] == "error"
        import msgpack

        ws.send(msgpack.packb({"type": "shutdown", "payload": {}, "seq": 2, "timestamp": 0.0}))
        kind, err = _reply(ws)
        assert kind == "error" and "unknown message type 'shutdown'" in err["error"]
        ws.send(_message("observation", _observation(rng), seq=3))
        kind, err = _reply(ws)
        assert kind == "error" and "episode_start" in err["error"]

        task = {"name": SENTENCE, "suite": "libero_spatial", "task_id": 0, "episode_idx": 3}
        ws.send(_message("episode_start", {"task": task}, seq=4))
        for seq in (5, 6):  # one inference, then an action from the chunk buffer
            ws.send(_message("observation", _observation(rng), seq=seq))
            kind, action = _reply(ws)
            assert kind == "action" and np.asarray(action["actions"]).shape == (7,)
        ws.send(_message("episode_end", {"metrics": {"success": True}, "steps": 2}, seq=7))
        # a failure after 2 steps means the harness's limit was not vla-eval's 220: refused
        ws.send(_message("episode_start", {"task": {**task, "episode_idx": 4}}, seq=8))
        ws.send(_message("observation", _observation(rng), seq=9))
        assert _reply(ws)[0] == "action"
        ws.send(_message("episode_end", {"metrics": {"success": False}, "steps": 2}, seq=10))

        with connect(handle.url, max_size=None) as big:
            big.send(b"\x00" * (2 * 2**20))
            with pytest.raises(ConnectionClosed) as closed:
                big.recv(timeout=30)
            assert closed.value.rcvd.code == 1009  # message too big
        ws.send(_message("hello", {}, seq=11))
        assert _reply(ws)[0] == "hello"
        with connect(handle.url) as again:
            again.send(_message("hello", {}))
            assert _reply(again)[0] == "hello"
        deadline = time.time() + 60
        while len(server.stored) + len(server.refused) < 2 and time.time() < deadline:
            time.sleep(0.1)
    assert len(server.stored) == 1 and "--max-steps 2" in server.refused[0]
    [row] = [r for r in episodes(store) if r["task"].startswith("pick_up_the_black_bowl_between")]
    extra = json.loads(row.pop("extra"))
    assert {
        k: row[k]
        for k in (
            "benchmark",
            "group",
            "episode",
            "seed",
            "success",
            "steps",
            "step_limit",
            "render",
            "V",
            "A",
            "D",
            "controller",
        )
    } == {
        "benchmark": "libero",
        "group": "libero_spatial",
        "episode": 3,
        "seed": 1003,
        "success": 1,
        "steps": 2,
        "step_limit": 220,
        "render": "vla-eval@256",
        "V": 4,
        "A": 6,
        "D": 3,
        "controller": "static",
    }
    assert extra["harness"] == "vla-eval" and extra["harness_version"] == vla_eval.__version__
    assert len(extra["requests"]) == 1 and extra["requests"][0]["gflops"] > 0 and row["latency_ms"] > 0

    out = eebench("results", "summary", "libero", "--render", "vla-eval", "--results", str(store), "--json")
    assert out.returncode == 0, out.stderr
    [summary] = json.loads(out.stdout)
    assert (summary["n"], summary["successes"], summary["render"], summary["step_limit"]) == (1, 1, "vla-eval@256", 220)


@pytest.mark.slow
def test_vla_eval_runner_runs_libero_against_eebench_serve(tmp_path):
    """vla-eval's own in-process runner (Docker off) runs one short LIBERO episode against
    ``eebench serve`` in a subprocess; the episode lands in the store, SIGTERM stops the server
    with what was kept, and importing vla-eval's own results file adds nothing new."""
    from vla_eval import api

    from eebench.envs import libero

    store = tmp_path / "harness.sqlite"
    server = subprocess.Popen(
        [
            *CLI,
            "serve",
            "--protocol",
            "vla-eval",
            "--policy",
            POLICY,
            "--vad",
            BUDGET,
            "--port",
            "0",
            "--max-steps",
            "5",
            "--results",
            str(store),
        ],
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env(),
    )
    try:
        libero.setup()  # LIBERO's offline config, before vla-eval's benchmark imports libero
        url = None
        for line in server.stderr:
            found = re.search(r"on (ws://\S+);", line)
            if found:
                url = found.group(1)
                break
        assert url and url.startswith("ws://127.0.0.1:"), "the server never said where it listens"
        config = {
            "benchmarks": [
                {
                    "benchmark": "vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark",
                    "episodes_per_task": 1,
                    "max_tasks": 1,
                    "max_steps": 5,
                    "paced": False,
                    "params": {"suite": "libero_spatial", "seed": 7, "num_steps_wait": 10},
                }
            ]
        }
        [result] = api.run(config, server_url=url, docker=False, output_dir=tmp_path / "vla-eval")
        assert result["num_episodes_total"] == 1 and result["num_errors"] == 0
        deadline = time.time() + 60
        while not (store.exists() and episodes(store)) and time.time() < deadline:
            time.sleep(0.2)
    finally:
        server.send_signal(signal.SIGTERM)
        _, err = server.communicate(timeout=60)
    assert server.returncode == 143
    assert "interrupted by SIGTERM: 1 served episodes stored as runs of their own" in err.splitlines()[-1]
    [row] = episodes(store)
    assert (row["benchmark"], row["render"], row["step_limit"], row["episode"], row["seed"]) == (
        "libero",
        "vla-eval@256",
        5,
        0,
        1000,
    )
    assert row["success"] == int(result["tasks"][0]["episodes"][0]["metrics"]["success"])
    [aggregate] = (tmp_path / "vla-eval").glob("*_aggregate.json")
    out = eebench(
        "results",
        "import",
        str(aggregate),
        "--format",
        "vla-eval",
        "--policy",
        POLICY,
        "--vad",
        BUDGET,
        "--exits",
        "untrained",
        "--results",
        str(store),
        "--json",
    )  # the served policy's fresh exits
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["new_episodes"] == 0 and json.loads(out.stdout)["episodes_in_file"] == 1


# --- lerobot async inference -----------------------------------------------------------------------


def _stub(address: str):
    from lerobot.transport import services_pb2_grpc
    from lerobot.transport.utils import grpc_channel_options

    channel = grpc.insecure_channel(address, grpc_channel_options())
    return channel, services_pb2_grpc.AsyncInferenceStub(channel)


def _send(stub, obj) -> None:
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import send_bytes_in_chunks

    stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obj), services_pb2.Observation))


def test_lerobot_grpc_chunks_equal_in_process_and_bad_messages(served, tmp_path):
    """lerobot's stubs: bad setups and observations answered with a status, then observations
    answered with chunks equal to in-process predict_action_chunk at the budget and noise; the
    session is stored with its requests when the server stops."""
    import torch
    from lerobot.async_inference.helpers import (
        RemotePolicyConfig,
        TimedObservation,
        raw_observation_to_observation,
    )
    from lerobot.transport import services_pb2
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from eebench.serve.lerobot_grpc import LerobotServer

    hw = {f"joint{i}.pos": float for i in range(8)} | {"image": (64, 64, 3), "image2": (64, 64, 3)}
    features = hw_to_dataset_features(hw, "observation", use_video=False)
    setup = RemotePolicyConfig("smolvla", POLICY, features, actions_per_chunk=4, device="cpu")
    rng = np.random.default_rng(1)

    def raw():
        return (
            {f"joint{i}.pos": float(rng.normal()) for i in range(8)}
            | {"task": SENTENCE}
            | {cam: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for cam in ("image", "image2")}
        )

    server = LerobotServer(served, port=0, inference_latency=0.0, max_message_mb=1.0)
    with server:
        channel, stub = _stub(server.address)
        with pytest.raises(grpc.RpcError) as err:
            _send(stub, TimedObservation(time.time(), 0, raw(), must_go=True))
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        stub.Ready(services_pb2.Empty())
        for bad, words in (
            (b"\x80\x04 not a pickle", "not a pickle"),
            (pickle.dumps({"policy": "x"}), "RemotePolicyConfig"),
            (pickle.dumps(RemotePolicyConfig("smolvla", "other", features, 4)), "this server serves"),
        ):
            with pytest.raises(grpc.RpcError) as err:
                stub.SendPolicyInstructions(services_pb2.PolicySetup(data=bad))
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and words in err.value.details()
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(setup)))
        with pytest.raises(grpc.RpcError) as err:  # over --max-message-mb (streamed in lerobot's 2 MiB pieces)
            _send(
                stub,
                TimedObservation(time.time(), 0, raw() | {"image": np.zeros((1024, 1024, 3), np.uint8)}, must_go=True),
            )
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        with pytest.raises(grpc.RpcError) as err:  # a camera the policy needs is missing
            _send(
                stub, TimedObservation(time.time(), 0, {k: v for k, v in raw().items() if k != "image2"}, must_go=True)
            )
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "features" in err.value.details()
        with pytest.raises(grpc.RpcError) as err:
            _send(stub, ["not", "an observation"])
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT

        sent, got = [], []
        for timestep in (0, 4):
            obs = raw()
            _send(stub, TimedObservation(time.time(), timestep, obs, must_go=True))
            reply = stub.GetActions(services_pb2.Empty())
            actions = pickle.loads(reply.data)
            assert [a.get_timestep() for a in actions] == list(range(timestep, timestep + 4))
            sent.append(obs)
            got.append(torch.stack([a.get_action() for a in actions]))
        channel.close()

    ep = served.ep
    generator = torch.Generator().manual_seed(1000)  # the first session: --seed + 0, one draw per chunk
    shape = (1, ep.policy.config.chunk_size, ep.policy.config.max_action_dim)
    for obs, actions in zip(sent, got):
        batch = ep.preprocessor(raw_observation_to_observation(obs, features, ep.policy.config.image_features))
        chunk = ep.predict_action_chunk(batch, BUDGET, noise=torch.randn(shape, generator=generator))[:, :4]
        expected = torch.stack([ep.postprocessor(chunk[:, i]) for i in range(4)], dim=1).squeeze(0)
        assert torch.equal(actions, expected)
    [run] = server.stored
    with sqlite3.connect(served.request.results) as conn:
        status, extra = conn.execute("SELECT status, extra FROM runs WHERE id = ?", (run,)).fetchone()
    extra = json.loads(extra)
    assert status == "ok" and extra["protocol"] == "lerobot" and extra["n_requests"] == 2
    assert extra["timing"]["4,6,3"]["requests"] == 2 and extra["budget"] == [4, 6, 3]


# --- the CLI ---------------------------------------------------------------------------------------


def test_serve_help_lists_both_protocols():
    out = eebench("serve", "--help")
    assert out.returncode == 0 and "vla-eval" in out.stdout and "lerobot" in out.stdout


@pytest.mark.parametrize(
    "args, words",
    [
        (["--protocol", "lerobot", "--max-steps", "5"], ["--max-steps", "vla-eval"]),
        (["--protocol", "lerobot", "--max-wait-ms", "50"], ["--max-wait-ms", "vla-eval"]),
        (["--protocol", "vla-eval", "--max-wait-ms", "-1"], ["--max-wait-ms", "0"]),
        (["--protocol", "vla-eval", "--vad", "4,6,3", "--controller", "adaptive-steps"], ["one of --vad"]),
        (["--protocol", "vla-eval", "--controller", "router"], ["fitted"]),
        (["--protocol", "lerobot", "--budget-map", "m.json"], ["--task"]),
    ],
)
def test_serve_bad_inputs_are_one_line(args, words):
    out = eebench("serve", *args)
    assert out.returncode == 2 and out.stdout == ""
    [line] = out.stderr.strip().splitlines()
    assert line.startswith("eebench: error:") and all(w in line for w in words), line


def test_lerobot_eval_export_then_import_gives_back_the_successes(small_store, tmp_path):
    out_dir = tmp_path / "lerobot"
    out = eebench("results", "export", "--format", "lerobot-eval", "-o", str(out_dir), "--results", str(small_store))
    assert out.returncode == 0, out.stderr
    files = sorted(out_dir.glob("*/eval_info.json"))
    assert len(files) == 8
    back = tmp_path / "back.sqlite"
    for f in files:
        doc = json.loads(f.read_text())
        assert set(doc) == {"per_task", "per_group", "overall"} and 0 <= doc["overall"]["pc_success"] <= 100
        out = eebench(
            "results",
            "import",
            str(f),
            "--policy",
            "smolvla-metaworld",
            "--vad",
            f.parent.name.replace("-", ","),
            "--results",
            str(back),
        )
        assert out.returncode == 0, out.stderr
    query = 'SELECT "group", task, V, A, D, episode, seed, success FROM episodes ORDER BY 1, 2, 3, 4, 5, 6'
    with sqlite3.connect(small_store) as a, sqlite3.connect(back) as b:
        assert a.execute(query).fetchall() == b.execute(query).fetchall()


def test_vla_eval_batches_sessions_and_serves_a_controller(served, tmp_path):
    """Sessions at once are answered in batches (--max-batch-size 2: one timed call for two);
    a controller chooses each chunk's budgets and its episodes are stored with what it ran."""
    from websockets.sync.client import connect

    from eebench.serve.policy import ServedPolicy, ServeRequest
    from eebench.serve.vlaeval import VlaEvalServer

    def sessions(server, task_id, n=3):
        """n sessions' first observations at once: vla-eval runs the first that arrives alone and
        batches those that queued behind it."""
        rng = np.random.default_rng(task_id)
        with server.start() as handle, contextlib.ExitStack() as stack:
            clients = [stack.enter_context(connect(handle.url, max_size=None)) for _ in range(n)]
            for i, ws in enumerate(clients):
                ws.send(
                    _message(
                        "episode_start",
                        {"task": {"name": "", "suite": "libero_spatial", "task_id": task_id, "episode_idx": 10 + i}},
                    )
                )
            for ws in clients:
                ws.send(_message("observation", _observation(rng), seq=2))
            for ws in clients:
                kind, action = _reply(ws)
                assert kind == "action" and np.asarray(action["actions"]).shape == (7,)
                ws.send(_message("episode_end", {"metrics": {"success": True}, "steps": 1}, seq=3))
            deadline = time.time() + 60
            while len(server.stored) < n and time.time() < deadline:
                time.sleep(0.1)
        return [r for r in episodes(Path(server.served.request.results)) if r["run_id"] in server.stored]

    # a long wait fills the second batch however late the machine delivers the sessions' observations
    static = sessions(VlaEvalServer(served, port=0, max_batch_size=2, max_wait_ms=3000), task_id=1)
    assert sorted(r["episode"] for r in static) == [10, 11, 12]
    calls = [json.loads(r["extra"])["requests"][0]["ms"] for r in static]
    assert len(set(calls)) < len(calls)  # one timed call served two sessions

    controlled = ServedPolicy(
        ServeRequest(
            policy=POLICY, controller="adaptive-steps:threshold=0.0", results=str(tmp_path / "controller.sqlite")
        )
    )
    for row in sessions(VlaEvalServer(controlled, port=0, max_batch_size=2), task_id=2, n=2):
        assert (
            row["controller"].startswith("adaptive-steps:threshold=0.0")
            and (row["V"], row["A"], row["D"]) == (None,) * 3
        )
        assert (
            sum(json.loads(row["budget_counts"]).values()) >= 2 and row["chunks"] == 1
        )  # threshold 0 climbs the ladder
        assert json.loads(row["extra"])["requests"][0]["gflops"] > 0


# --- lerobot: hostile and malformed clients ---------------------------------------------------------


@pytest.fixture(scope="module")
def lerobot_server(served):
    from eebench.serve.lerobot_grpc import LerobotServer

    with LerobotServer(served, port=0, inference_latency=0.0, max_message_mb=1.0) as server:
        yield server


def _lerobot_features(joints: int = 8):
    from lerobot.utils.feature_utils import hw_to_dataset_features

    hw = {f"joint{i}.pos": float for i in range(joints)} | {"image": (64, 64, 3), "image2": (64, 64, 3)}
    return hw_to_dataset_features(hw, "observation", use_video=False)


def _raw_observation(rng, **changes):
    raw = (
        {f"joint{i}.pos": float(rng.normal()) for i in range(8)}
        | {"task": SENTENCE}
        | {cam: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for cam in ("image", "image2")}
    )
    return raw | changes


def _session(stub, joints: int = 8):
    """Ready and the policy instructions of a client of the served policy."""
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.transport import services_pb2

    stub.Ready(services_pb2.Empty())
    setup = RemotePolicyConfig("smolvla", POLICY, _lerobot_features(joints), actions_per_chunk=4, device="cpu")
    stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(setup)))


def _answered(stub, rng) -> int:
    """A good observation is answered with a chunk (the server is up and serving): its length."""
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2

    _send(stub, TimedObservation(time.time(), 0, _raw_observation(rng), must_go=True))
    reply = stub.GetActions(services_pb2.Empty())
    return len(pickle.loads(reply.data))


class _Reduce:
    """Pickles as ``function(*args)``: what a hostile client plants."""

    def __init__(self, function, *args):
        self.function, self.args = function, args

    def __reduce__(self):
        return (self.function, self.args)


def test_lerobot_payloads_are_refused_before_they_run(lerobot_server, tmp_path):
    """Pickles naming os.system, exec or open (alone, inside a TimedObservation or inside a
    RemotePolicyConfig) are refused with INVALID_ARGUMENT; none of their markers appears and the
    server goes on answering."""
    import builtins
    import os

    import torch
    from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
    from lerobot.transport import services_pb2

    rng = np.random.default_rng(5)
    markers = [tmp_path / f"ran-{i}" for i in range(4)]
    payloads = [
        _Reduce(os.system, f"touch {markers[0]}"),
        _Reduce(builtins.exec, f"open({str(markers[1])!r}, 'w')"),
        _Reduce(builtins.open, str(markers[2]), "w"),
        _Reduce(builtins.eval, f"open({str(markers[3])!r}, 'w')"),
    ]
    channel, stub = _stub(lerobot_server.address)
    with channel:
        _session(stub)
        for payload in payloads:
            setup = RemotePolicyConfig("smolvla", POLICY, {"observation.state": payload}, 4, "cpu")
            for bad in (payload, setup):
                with pytest.raises(grpc.RpcError) as err:
                    stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(bad)))
                assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "refused" in err.value.details()
        _session(stub)
        for payload in payloads:
            inside = TimedObservation(time.time(), 0, _raw_observation(rng, image=payload), must_go=True)
            for bad in (payload, inside):
                with pytest.raises(grpc.RpcError) as err:
                    _send(stub, bad)
                assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "refused" in err.value.details()
        sparse = torch.zeros(64, 64, 3, dtype=torch.uint8).to_sparse()  # torch rebuilds it with another helper
        sparse = TimedObservation(time.time(), 0, _raw_observation(rng, image=sparse), must_go=True)
        with pytest.raises(grpc.RpcError) as err:
            _send(stub, sparse)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "refused" in err.value.details()
        assert _answered(stub, rng) == 4
    assert not any(m.exists() for m in markers), "a payload ran on the server"


@pytest.mark.parametrize(
    "change, words",
    [
        ({"joint3.pos": float("nan")}, "'joint3.pos' is nan"),
        ({"joint0.pos": float("inf")}, "'joint0.pos' is inf"),
        ({"joint1.pos": "0.5"}, "'joint1.pos' is str"),
        ({"image": np.random.default_rng(0).random((64, 64, 3))}, "'image' is float64"),
        ({"image2": np.zeros((64, 64), np.uint8)}, "'image2' has shape [64, 64]"),
        ({"task": {"x": 1}}, "'task' is dict"),
    ],
)
def test_lerobot_bad_values_are_answered_naming_the_field(lerobot_server, change, words):
    from lerobot.async_inference.helpers import TimedObservation

    rng = np.random.default_rng(6)
    channel, stub = _stub(lerobot_server.address)
    with channel:
        _session(stub)
        with pytest.raises(grpc.RpcError) as err:
            _send(stub, TimedObservation(time.time(), 0, _raw_observation(rng, **change), must_go=True))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and words in err.value.details()
        assert _answered(stub, rng) == 4


def test_lerobot_a_3_value_state_is_refused_in_the_instructions(lerobot_server):
    channel, stub = _stub(lerobot_server.address)
    with channel, pytest.raises(grpc.RpcError) as err:
        _session(stub, joints=3)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "observation.state has 3 values; the served policy takes 8" in err.value.details()


def test_lerobot_a_ready_racing_an_observation_is_no_bad_observation(lerobot_server):
    """Another client's Ready while an observation streams in: FAILED_PRECONDITION saying so."""
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import TransferState

    rng = np.random.default_rng(7)
    data = pickle.dumps(TimedObservation(time.time(), 0, _raw_observation(rng), must_go=True))
    first, other = _stub(lerobot_server.address), _stub(lerobot_server.address)
    with first[0], other[0]:
        _session(first[1])

        def pieces():
            yield services_pb2.Observation(transfer_state=TransferState.TRANSFER_BEGIN, data=data[:1000])
            other[1].Ready(services_pb2.Empty())  # the second client takes the server mid-stream
            yield services_pb2.Observation(transfer_state=TransferState.TRANSFER_END, data=data[1000:])

        with pytest.raises(grpc.RpcError) as err:
            first[1].SendObservations(pieces())
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "another client's Ready" in err.value.details()
        _session(other[1])
        assert _answered(other[1], rng) == 4


def test_lerobot_robot_client_gets_actions(lerobot_server, tmp_path, monkeypatch):
    """lerobot's own RobotClient (a hardware-free lerobot Robot) starts, sends its robot's
    observations and receives action chunks from the server."""
    import logging
    import threading

    import lerobot_sim_robot  # beside this file, as helpers is

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    monkeypatch.chdir(tmp_path)  # robot_client's import writes ./logs and takes the root logger
    try:
        from lerobot.async_inference.configs import RobotClientConfig
        from lerobot.async_inference.robot_client import RobotClient
    finally:
        root.handlers[:], root.level = handlers, level
    config = RobotClientConfig(
        policy_type="smolvla",
        pretrained_name_or_path=POLICY,
        robot=lerobot_sim_robot.SimRobotConfig(calibration_dir=tmp_path / "calibration"),
        actions_per_chunk=4,
        server_address=lerobot_server.address,
        task=SENTENCE,
    )
    client = RobotClient(config)
    assert client.start()
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    receiver.start()
    client.start_barrier.wait()
    try:
        deadline = time.time() + 60
        while not client.actions_available() and time.time() < deadline:
            client.control_loop_observation(SENTENCE)
            time.sleep(0.2)
        assert client.actions_available(), "lerobot's client got no actions"
        action = client.control_loop_action()
        assert sorted(action) == [f"a{i}" for i in range(7)] and all(np.isfinite(list(action.values())))
    finally:
        client.stop()
        receiver.join(timeout=30)


# --- vla-eval: hostile and malformed frames ----------------------------------------------------------


@pytest.fixture(scope="module")
def vla_server(served):
    from eebench.serve.vlaeval import VlaEvalServer

    server = VlaEvalServer(served, port=0)
    with server.start() as handle:
        yield handle


def _in_episode(ws, episode: int = 20) -> None:
    task = {"name": SENTENCE, "suite": "libero_spatial", "task_id": 0, "episode_idx": episode}
    ws.send(_message("episode_start", {"task": task}))


def _png(height: int, width: int) -> dict:
    """vla-eval's PNG encoding of a black HxWx3 image (its image codec's dict)."""
    from vla_eval.protocol.image_codec import encode_image

    return encode_image(np.zeros((height, width, 3), np.uint8), "png")


def _raw_frame(payload: dict, kind: str = "observation") -> bytes:
    import msgpack

    return msgpack.packb({"type": kind, "payload": payload, "seq": 2, "timestamp": 0.0}, use_bin_type=True)


def _deep(levels: int):
    value = {}
    for _ in range(levels):
        value = {"x": [value]}
    return value


@pytest.mark.parametrize(
    "case, words",
    [
        ("2000 px png", "a 2000x2000 image is over this server's 1024 pixels a side"),
        ("ndarray bytes", "payload.states: 12 bytes do not fit an array of shape [8]"),
        ("nan state", "states holds NaN or inf"),
        ("inf state", "states holds NaN or inf"),
        ("3-value state", "states has shape [3]: the policy takes 8 values"),
        ("float image", "images.agentview is float32: send HxWx3 uint8"),
        ("nested payload", "nests deeper than 32 levels"),
        ("deep json text", "text frame"),
        ("object dtype", "dtype object is not bool, integer or float"),
    ],
)
def test_vla_eval_bad_frames_are_answered_naming_the_field(vla_server, case, words):
    """Each is answered with one ERROR (the field named, no image decoded); the same connection
    is then served an action."""
    from websockets.sync.client import connect

    rng = np.random.default_rng(8)
    obs = _observation(rng)
    frame = None
    if case == "2000 px png":
        frame = _raw_frame({**obs, "images": {"agentview": _png(2000, 2000), "wrist": _png(256, 256)}, "states": []})
    elif case == "ndarray bytes":
        frame = _raw_frame({"states": {"__ndarray__": True, "data": b"\0" * 12, "dtype": "<f4", "shape": [8]}})
    elif case == "nan state":
        obs["states"][2] = np.nan
    elif case == "inf state":
        obs["states"][0] = -np.inf
    elif case == "3-value state":
        obs["states"] = obs["states"][:3]
    elif case == "float image":
        obs["images"]["agentview"] = rng.random((256, 256, 3), dtype=np.float32)
    elif case == "nested payload":
        frame = _raw_frame({"deep": _deep(200)})
    elif case == "deep json text":
        frame = "[" * 200_000 + "]" * 200_000
    elif case == "object dtype":
        frame = _raw_frame({"states": {"__ndarray__": True, "data": b"\0" * 8, "dtype": "|O", "shape": [1]}})
    with connect(vla_server.url, max_size=None) as ws:
        _in_episode(ws)
        ws.send(frame if frame is not None else _message("observation", obs))
        kind, err = _reply(ws)
        assert kind == "error" and words in err["error"], err
        ws.send(_message("observation", _observation(rng), seq=3))
        kind, action = _reply(ws)
        assert kind == "action" and np.asarray(action["actions"]).shape == (7,)


def test_vla_eval_internal_errors_reach_the_client_as_a_generic_error(vla_server, served, monkeypatch, caplog):
    from websockets.sync.client import connect

    def broken(*args, **kwargs):
        raise RuntimeError("permute(sparse_coo): number of dimensions in the tensor input does not match")

    monkeypatch.setattr(served, "chunk", broken)
    with connect(vla_server.url, max_size=None) as ws:
        _in_episode(ws, episode=21)
        ws.send(_message("observation", _observation(np.random.default_rng(9))))
        kind, err = _reply(ws)
    assert kind == "error" and "internal error while answering an observation" in err["error"]
    assert "permute" not in err["error"] and "RuntimeError" not in err["error"]
    assert any("permute(sparse_coo)" in r.exc_text for r in caplog.records if r.exc_text)


def test_vla_eval_decode_memory_is_bounded_across_clients(served, monkeypatch):
    """With room for one frame's images at a time, two clients are both answered (one waits);
    a frame that would decode to more than all the room is refused with an ERROR."""
    from websockets.sync.client import connect

    from eebench.serve import vlaeval

    one_frame = 2 * 256 * 256 * 3 + 8 * 4
    monkeypatch.setattr(vlaeval, "DECODE_BUDGET_MB", 1.5 * one_frame / 2**20)
    rng = np.random.default_rng(10)
    server = vlaeval.VlaEvalServer(served, port=0)
    with server.start() as handle, connect(handle.url, max_size=None) as a, connect(handle.url, max_size=None) as b:
        for i, ws in enumerate((a, b)):
            _in_episode(ws, episode=30 + i)
        a.send(_message("observation", _observation(rng)))
        b.send(_message("observation", _observation(rng)))
        assert _reply(a)[0] == "action" and _reply(b)[0] == "action"
        big = {**_observation(rng), "extra": [rng.integers(0, 255, (256, 256, 3), dtype=np.uint8)] * 2}
        a.send(_message("observation", big, seq=3))
        kind, err = _reply(a)
        assert kind == "error" and "decode to" in err["error"]


# --- the CLI checks options and the policy against the protocol before it builds a model ---------


@pytest.fixture(scope="module")
def weightless(tmp_path_factory) -> dict[str, Path]:
    """Checkpoint folders with a real config.json and weights cut short (so any model build fails
    with a message of its own), an exits folder with malformed depths, one made for another family, and
    a budget map chosen on Meta-World."""
    from eebench.policies.exited import ExitedPolicy
    from eebench.policies.load import load_policy, save_checkpoint

    root = tmp_path_factory.mktemp("weightless")
    out = {}
    for name, preset in (("libero", POLICY), ("metaworld", "smolvla-tiny")):
        folder = save_checkpoint(load_policy(preset), root / name)
        for weights in folder.glob("*.safetensors"):
            weights.write_bytes(weights.read_bytes()[:4096])
        out[name] = folder
    for name in ("depths", "family"):
        ExitedPolicy.load(POLICY).save_exits(root / f"exits-{name}")
        meta = json.loads((root / f"exits-{name}" / "exits.json").read_text())
        meta |= {"vlm_exits": "2,4"} if name == "depths" else {"base_family": "pi05", "base_policy": "pi05-tiny"}
        (root / f"exits-{name}" / "exits.json").write_text(json.dumps(meta))
        out[f"exits-{name}"] = root / f"exits-{name}"
    out["deep"] = root / "deep"
    out["deep"].mkdir()
    (out["deep"] / "config.json").write_text('{"a": ' * 200_000 + "1" + "}" * 200_000)
    (out["deep"] / "model.safetensors").write_bytes(b"")
    out["deep-map"] = root / "deep-map.json"
    out["deep-map"].write_text("[" * 200_000 + "]" * 200_000)
    out["metaworld-map"] = root / "map.json"
    doc = {"policy": str(out["libero"]), "benchmark": "metaworld", "budgets": {"reach-v3": [4, 6, 3]}}
    out["metaworld-map"].write_text(json.dumps(doc))
    return out


@pytest.mark.parametrize(
    "policy, args, words",
    [
        ("metaworld", [], ["cameras observation.image", "vla-eval's libero does not send"]),
        ("libero", ["--max-message-mb", "-5"], ["--max-message-mb -5", "(0, 1024]"]),
        ("libero", ["--max-message-mb", "0"], ["--max-message-mb 0", "(0, 1024]"]),
        ("libero", ["--budget-map", "{metaworld-map}"], ["was chosen on metaworld, not libero"]),
        ("libero", ["--exits", "{exits-depths}"], ["vlm_exits is '2,4'", "not a list of depths"]),
        ("libero", ["--exits", "{exits-family}"], ["made for 'pi05-tiny' (pi05)", "not for"]),
        ("deep", [], ["config.json nests JSON deeper than 64 levels"]),
        ("libero", ["--budget-map", "{deep-map}"], ["deep-map.json nests JSON deeper than 64 levels"]),
        ("libero", ["--protocol", "lerobot", "--budget-map", "{metaworld-map}", "--task", "reach-v33"],
         ["no budget for task 'reach-v33' (it has 'reach-v3', a misspelling of it?)"]),
    ],
)
def test_serve_refuses_before_building_the_model(weightless, policy, args, words):
    """Each is one line naming the problem, not the missing weights a model build would meet."""
    args = [str(weightless[a[1:-1]]) if a.startswith("{") else a for a in args]
    protocol = [] if "--protocol" in args else ["--protocol", "vla-eval"]
    out = eebench("serve", *protocol, "--policy", str(weightless[policy]), "--port", "0", *args)
    assert out.returncode == 2 and out.stdout == ""
    [line] = out.stderr.strip().splitlines()
    assert line.startswith("eebench: error:") and all(w in line for w in words), line


def test_lerobot_internal_errors_reach_the_client_as_a_generic_status(lerobot_server, monkeypatch, caplog):
    from lerobot.async_inference.helpers import TimedObservation

    def broken(obs):
        return 1 / 0

    rng = np.random.default_rng(11)
    channel, stub = _stub(lerobot_server.address)
    with channel:
        _session(stub)
        monkeypatch.setattr(lerobot_server.servicer, "_enqueue_observation", broken)
        with pytest.raises(grpc.RpcError) as err:
            _send(stub, TimedObservation(time.time(), 0, _raw_observation(rng), must_go=True))
        assert err.value.code() == grpc.StatusCode.INTERNAL
        assert "internal error while reading an observation" in err.value.details()
        assert "ZeroDivisionError" not in err.value.details() and "division" not in err.value.details()
        monkeypatch.undo()
        assert _answered(stub, rng) == 4
    assert any("ZeroDivisionError" in r.exc_text for r in caplog.records if r.exc_text)
