"""``eebench serve`` through real sockets on loopback, with the real clients' own code.

* vla-eval: its msgpack messages over a WebSocket (the spec check, a served episode stored with
  the harness's look and step limit, bad frames answered and the next request served), and its
  own in-process runner (Docker off) running LIBERO against ``eebench serve`` in a subprocess.
* lerobot: its gRPC stubs and pickled payloads (a policy setup and observations answered with
  chunks equal to in-process ``predict_action_chunk`` at the same budget and noise; bad and
  oversized messages refused, the next request served).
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
