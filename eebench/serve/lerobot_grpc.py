"""``eebench serve --protocol lerobot``: lerobot's async-inference policy server, answering at a budget.

A robot's ``RobotClient`` (``lerobot.async_inference.robot_client``) talks to it exactly as to
lerobot's own ``PolicyServer``: the gRPC service ``AsyncInference`` of ``lerobot/transport``
(``Ready``, ``SendPolicyInstructions`` with a pickled ``RemotePolicyConfig``,
``SendObservations`` streaming a pickled ``TimedObservation`` in 2 MiB pieces, ``GetActions``
answering a pickled list of ``TimedAction``). :class:`BudgetPolicyServer` is eebench's own
subclass of that server: lerobot's observation handling, queueing and action timing run as
they are; what differs is that the policy is the exit-enabled one loaded before the server
starts (lerobot's server accepts only its ``SUPPORTED_POLICIES`` and loads them itself), and
that each chunk is computed by :class:`~eebench.serve.policy.ServedPolicy` at the served
budget, budget map entry (``--task``) or controller, on noise drawn per session.

    $ eebench serve --protocol lerobot --policy smolvla-libero --vad 8,8,10 --port 8080
    $ python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 \\
          --policy_type=smolvla --pretrained_name_or_path=smolvla-libero ...

``RemotePolicyConfig`` contract: ``policy_type`` must be the served policy's type and
``pretrained_name_or_path`` the served policy as ``--policy`` named it (the server never loads
what a client names); ``lerobot_features``, ``actions_per_chunk`` and ``rename_map`` are taken
from the client as lerobot takes them. A session runs from a client's ``Ready`` to the next
client's (or the server's stop); its noise comes from a generator seeded ``--seed + session``,
one draw per chunk. Every request is logged (budget, milliseconds, GFLOPs) and each session is
stored as a run with its timings (:mod:`eebench.serve.record`).

Safety: lerobot's protocol is pickle, and lerobot's own server unpickles whatever a client sends;
this one unpickles with :mod:`eebench.serve.safe_pickle`, which admits only the classes the
protocol carries (lerobot's ``TimedObservation``, ``TimedAction`` and ``RemotePolicyConfig``,
numpy arrays, torch tensors, plain containers) and refuses any other global before it is built,
so a payload that names ``os.system`` gets INVALID_ARGUMENT and never runs. It binds 127.0.0.1
unless ``--host`` says otherwise (then a warning is printed). Messages over 4 MiB (lerobot's own
limit) and observations over ``--max-message-mb`` are refused with RESOURCE_EXHAUSTED before they
are unpickled; a payload that is not the pickled object the call expects, or an observation the
policy cannot take (a state of another length, NaN or inf, a camera that is not HxWx3 uint8),
gets INVALID_ARGUMENT naming the field; an observation before the policy instructions, or one
overtaken by another client's ``Ready``, gets FAILED_PRECONDITION; an error inside the server is
answered generically, its traceback logged. The server keeps serving after each.

Wraps lerobot 0.6.1 (pinned): ``PolicyServer`` is subclassed, not copied. Importing its module
makes lerobot create ``./logs/`` and take over the root logger, so eebench imports it from
``$EEBENCH_HOME/lerobot-logs`` and puts the logging configuration back.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from dataclasses import dataclass, field
from typing import Any, Self

from eebench.errors import EEBenchError
from eebench.serve import internal_errors
from eebench.serve.policy import ServedEpisode, ServedPolicy

PROTOCOL = "lerobot"
DEFAULT_PORT = 8080
DEFAULT_MAX_MESSAGE_MB = 64.0  # one observation, reassembled from lerobot's 2 MiB pieces
MAX_IMAGE_SIDE = 4096  # a robot camera's frame (lerobot resizes it to the policy's size)

log = logging.getLogger(__name__)


def _lerobot_server_module():
    """``lerobot.async_inference.policy_server``, imported where its import-time log file may land."""
    import sys

    name = "lerobot.async_inference.policy_server"
    if name in sys.modules:
        return sys.modules[name]
    try:
        import grpc  # noqa: F401  (lerobot[async]'s dependency)
    except ImportError:
        raise EEBenchError("grpcio is not installed: install the serve extra (pip install -e '.[serve]')") from None
    from eebench.policies.local_files import eebench_home

    where = eebench_home() / "lerobot-logs"
    where.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    cwd = os.getcwd()
    # lerobot's PolicyServer class body calls get_logger(): it creates ./logs/<name>_<time>.log and
    # replaces the root logger's handlers with its own; keep the file out of the user's folder and
    # the CLI's logging as it was.
    os.chdir(where)
    try:
        import importlib

        return importlib.import_module(name)
    finally:
        os.chdir(cwd)
        for handler in root.handlers:
            if handler not in handlers:
                handler.close()
        root.handlers[:], root.level = handlers, level


def server_class():
    """:class:`BudgetPolicyServer`, built on first use (grpc and lerobot's server are an optional extra)."""
    import grpc
    from lerobot.async_inference.helpers import RemotePolicyConfig
    from lerobot.transport import services_pb2

    from eebench.envs.observations import apply_rename_map

    PolicyServer = _lerobot_server_module().PolicyServer

    class BudgetPolicyServer(PolicyServer):
        """lerobot's ``PolicyServer`` over a preloaded :class:`ServedPolicy`."""

        def __init__(
            self,
            config,
            served: ServedPolicy,
            *,
            task: str = "",
            max_bytes: int = int(DEFAULT_MAX_MESSAGE_MB * 2**20),
            on_session=None,
        ) -> None:
            super().__init__(config)
            self.served, self.task, self.max_bytes, self.on_session = served, task, max_bytes, on_session
            self.sessions = 0
            self.episode: ServedEpisode | None = None
            self.infer_lock = threading.Lock()
            self.session_lock = threading.Lock()  # Ready, the instructions and enqueuing, one client at a time
            served.budget_for(task)  # a budget map without this task fails before any client comes

        # --- sessions ---
        @_answered("a client's Ready")
        def Ready(self, request, context):
            with self.session_lock:
                self.end_session("ok")
                reply = super().Ready(request, context)
                self.policy = None  # each client sends its policy instructions again
                self.episode = self.served.start_episode(self.task, "", "", self.sessions)
                self.sessions += 1
            return reply

        def end_session(self, status: str) -> None:
            episode, self.episode = self.episode, None
            if episode is not None and self.on_session is not None:
                self.on_session(episode, status)

        # --- the RemotePolicyConfig contract ---
        @_answered("reading the policy instructions")
        def SendPolicyInstructions(self, request, context):
            specs = _unpickle(request.data, context, "policy instructions")
            if not isinstance(specs, RemotePolicyConfig):
                context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"policy instructions must be a pickled RemotePolicyConfig, not {type(specs).__name__}",
                )
            served = self.served
            kind = served.ep.policy.config.type
            problem = instructions_problem(specs, served)
            if problem is not None:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, problem)
            with self.session_lock:
                if self.episode is None:
                    context.abort(grpc.StatusCode.FAILED_PRECONDITION, "call Ready first")
                self.device, self.policy_type = served.request.device, kind
                self.lerobot_features, self.actions_per_chunk = specs.lerobot_features, specs.actions_per_chunk
                apply_rename_map(served.ep.preprocessor, dict(getattr(specs, "rename_map", None) or {}))
                self.policy, self.preprocessor, self.postprocessor = (
                    served.ep.policy,
                    served.ep.preprocessor,
                    served.ep.postprocessor,
                )
            log.info(
                "client %s: %s %s, %d actions per chunk",
                context.peer(),
                kind,
                served.request.policy,
                specs.actions_per_chunk,
            )
            return services_pb2.Empty()

        # --- observations in, bounded and checked ---
        @_answered("reading an observation")
        def SendObservations(self, request_iterator, context):
            return receive_observation(self, request_iterator, context)

        # --- one chunk at the served budget ---
        def _get_action_chunk(self, observation: dict):
            episode = self.episode
            if episode is None:
                raise EEBenchError("no session: the client must call Ready first")
            task = observation.get("task")
            if episode.handle is not None and task:
                episode.handle.instruction = str(task[0] if isinstance(task, (list, tuple)) else task)
            with self.infer_lock, internal_errors("computing an action chunk"):
                chunk = self.served.chunk([episode], observation)
            r = episode.requests[-1]
            log.info("chunk %d at %s: %.1f ms, %s GFLOPs", r["chunk"], "+".join(r["budgets"]), r["ms"], r["gflops"])
            return chunk[:, : self.actions_per_chunk, :]

    return BudgetPolicyServer


def _answered(doing: str):
    """A servicer method whose errors reach the client as a status, never as grpc's raw
    "Exception calling application": an EEBenchError (the client's request cannot be served) as
    INVALID_ARGUMENT with its line, anything else as a generic INTERNAL with the traceback logged."""
    import functools

    def wrap(method):
        @functools.wraps(method)
        def run(self, request, context):
            import grpc

            try:
                return method(self, request, context)
            except Exception as err:
                if context.code() is not None:  # context.abort already answered
                    raise
                if isinstance(err, EEBenchError):
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(err))
                log.exception("internal error while %s", doing)
                context.abort(grpc.StatusCode.INTERNAL, f"internal error while {doing} (the server's log has it)")

        return run

    return wrap


def receive_observation(self, request_iterator, context):
    """``SendObservations`` of :class:`BudgetPolicyServer` (``self``): the streamed pieces bounded,
    unpickled with the protocol's allowlist, the values checked, and the observation queued for
    the session it came in for."""
    import grpc
    from lerobot.async_inference.helpers import TimedObservation, raw_observation_to_observation
    from lerobot.transport import services_pb2
    from lerobot.transport.utils import receive_bytes_in_chunks

    with self.session_lock:  # this client's session, as it stands when the observation starts
        episode, features = self.episode, self.lerobot_features
        if self.policy is None or episode is None:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "send Ready and the policy instructions first")
    data = receive_bytes_in_chunks(
        _bounded(request_iterator, self.max_bytes, context), None, self.shutdown_event
    )
    if data is None:  # shutting down
        return services_pb2.Empty()
    obs = _unpickle(data, context, "observation")
    if not isinstance(obs, TimedObservation) or not isinstance(getattr(obs, "observation", None), dict):
        context.abort(
            grpc.StatusCode.INVALID_ARGUMENT,
            f"observations must be a pickled TimedObservation, not {type(obs).__name__}",
        )
    problem = observation_problem(obs, features)
    if problem is not None:
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, problem)
    image_features = self.served.ep.policy.config.image_features
    try:  # what _predict_action_chunk does first: an observation the policy cannot read fails here, answered
        raw_observation_to_observation(obs.get_observation(), features, image_features)
    except KeyError as err:
        context.abort(
            grpc.StatusCode.INVALID_ARGUMENT, f"observation does not match the policy's features (lacks {err})"
        )
    except Exception:  # noqa: BLE001 (the details go to the log, not to the client)
        log.exception("reading an observation from %s", context.peer())
        context.abort(
            grpc.StatusCode.INTERNAL, "internal error while reading the observation (the server's log has it)"
        )
    with self.session_lock:
        if self.episode is not episode:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                "another client's Ready started a new session while this observation came in: "
                "call Ready and send the policy instructions again",
            )
        self._enqueue_observation(obs)
    return services_pb2.Empty()


def _unpickle(data: bytes, context, what: str) -> Any:
    """``data`` unpickled admitting only what lerobot's protocol carries; INVALID_ARGUMENT otherwise."""
    import grpc

    from eebench.serve.safe_pickle import RefusedPickle, loads

    try:
        return loads(data)
    except RefusedPickle as err:
        log.warning("refused %s from %s: %s", what, context.peer(), err)
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"{what} refused: {err}")
    except Exception as err:  # noqa: BLE001 (garbage raises many classes)
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"{what} is not a pickle ({type(err).__name__})")


def instructions_problem(specs: Any, served: ServedPolicy) -> str | None:
    """What is wrong with a client's ``RemotePolicyConfig`` for the served policy (None: nothing)."""
    fields = ("policy_type", "pretrained_name_or_path", "lerobot_features", "actions_per_chunk", "device")
    missing = [f for f in fields if not hasattr(specs, f)]
    if missing:
        return f"the RemotePolicyConfig lacks {', '.join(missing)}"
    kind = served.ep.policy.config.type
    if specs.policy_type != kind or specs.pretrained_name_or_path != served.request.policy:
        return (
            f"this server serves {kind} policy {served.request.policy!r}, not {specs.policy_type} "
            f"{specs.pretrained_name_or_path!r}: ask for that one (it loads nothing else)"
        )
    if not isinstance(specs.actions_per_chunk, int) or specs.actions_per_chunk < 1:
        return f"actions_per_chunk {specs.actions_per_chunk!r}: give at least 1"
    if str(specs.device) != served.request.device:
        return (
            f"the policy is served on {served.request.device}, not {specs.device}: "
            f"restart `eebench serve --device {specs.device}` or ask for {served.request.device}"
        )
    return features_problem(specs.lerobot_features, getattr(specs, "rename_map", None), served)


def features_problem(features: Any, rename_map: Any, served: ServedPolicy) -> str | None:
    """What is wrong with a client's ``lerobot_features`` for the served policy (None: nothing):
    a map of feature dicts whose state names as many values as the policy takes."""
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        return "lerobot_features must map feature names to feature dicts (hw_to_dataset_features' output)"
    if rename_map is not None and not (
        isinstance(rename_map, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in rename_map.items())
    ):
        return "rename_map must map observation keys to policy keys (strings)"
    state = served.ep.policy.config.robot_state_feature
    names = features.get("observation.state", {}).get("names")
    if state is not None:
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            return "lerobot_features lacks observation.state's names (the robot's joint keys)"
        if len(names) != state.shape[0]:
            return (
                f"lerobot_features' observation.state has {len(names)} values; the served policy takes "
                f"{state.shape[0]}: send the robot's {state.shape[0]} joint values"
            )
    return None


def observation_problem(obs: Any, features: dict) -> str | None:
    """What is wrong with a TimedObservation's values (None: nothing), naming the field: the
    state's values finite numbers, the cameras HxWx3 uint8 arrays, the task a string."""
    import numbers

    import numpy as np
    import torch

    raw = obs.observation
    missing = [f for f in ("timestamp", "timestep", "must_go") if not hasattr(obs, f)]
    if missing:
        return f"the TimedObservation lacks {', '.join(missing)}"
    if not isinstance(obs.get_timestep(), int) or isinstance(obs.get_timestep(), bool) or obs.get_timestep() < 0:
        return f"timestep {obs.get_timestep()!r}: give a non-negative integer"
    if not isinstance(obs.get_timestamp(), numbers.Real) or not np.isfinite(obs.get_timestamp()):
        return f"timestamp {obs.get_timestamp()!r}: give a finite number of seconds"
    for name in features.get("observation.state", {}).get("names") or []:
        value = raw.get(name)
        if value is None:
            return f"observation lacks the state value {name!r}"
        if isinstance(value, (np.ndarray, torch.Tensor)) and value.ndim == 0:
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return f"observation {name!r} is {type(value).__name__}: send a number"
        if not np.isfinite(float(value)):
            return f"observation {name!r} is {value}: send finite values"
    for key, feature in features.items():
        if feature.get("dtype") not in ("image", "video"):
            continue
        cam = key.removeprefix("observation.images.")
        if cam not in raw:
            return f"observation lacks camera {cam!r} (lerobot_features names {key})"
        image = raw[cam]
        pixels = (isinstance(image, np.ndarray) and image.dtype == np.uint8) or (
            isinstance(image, torch.Tensor) and image.dtype == torch.uint8 and image.layout == torch.strided
        )
        if not pixels:
            kind = getattr(image, "dtype", type(image).__name__)
            return f"observation {cam!r} is {kind}: send HxWx3 uint8 pixels (0-255)"
        if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
            return f"observation {cam!r} has shape {list(image.shape)}: send HxWx3 uint8 pixels"
        if max(image.shape[:2]) > MAX_IMAGE_SIDE:
            return f"observation {cam!r} is {image.shape[1]}x{image.shape[0]}: at most {MAX_IMAGE_SIDE} pixels a side"
    task = raw.get("task", "")
    if not isinstance(task, str):
        return f"observation 'task' is {type(task).__name__}: send the instruction as a string"
    return None


def _bounded(iterator, max_bytes: int, context):
    """The streamed pieces, refused with RESOURCE_EXHAUSTED once they add up to more than ``max_bytes``."""
    import grpc

    total = 0
    for item in iterator:
        total += len(item.data)
        if total > max_bytes:
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"observation over {max_bytes / 2**20:g} MiB: send smaller images or raise --max-message-mb",
            )
        yield item


@dataclass
class LerobotServer:
    """Everything ``eebench serve --protocol lerobot`` runs: the gRPC server, its sessions, their store writes."""

    served: ServedPolicy
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    task: str = ""
    fps: int = 30
    inference_latency: float = 1 / 30
    obs_queue_timeout: float = 2.0
    max_message_mb: float = DEFAULT_MAX_MESSAGE_MB
    stored: list[int] = field(default_factory=list)
    report: Any = lambda line: None

    def __post_init__(self) -> None:
        from lerobot.async_inference.configs import PolicyServerConfig

        if not 0 < self.max_message_mb <= 1024:
            raise EEBenchError(f"--max-message-mb {self.max_message_mb}: give a size in (0, 1024] MiB")
        if self.inference_latency < 0:
            raise EEBenchError(f"--inference-latency {self.inference_latency}: give 0 or more seconds")
        config = PolicyServerConfig(
            host=self.host,
            port=max(self.port, 1),
            fps=self.fps,
            inference_latency=self.inference_latency,
            obs_queue_timeout=self.obs_queue_timeout,
        )
        self.servicer = server_class()(
            config, self.served, task=self.task, max_bytes=int(self.max_message_mb * 2**20), on_session=self.store
        )
        self._grpc = None

    def store(self, episode: ServedEpisode, status: str) -> None:
        import lerobot

        from eebench.serve.record import store_session

        run = store_session(
            self.served,
            episode.requests,
            status=status,
            provenance={
                "protocol": PROTOCOL,
                "client": "lerobot RobotClient",
                "lerobot_version": lerobot.__version__,
                "server": f"{self.host}:{self.port}",
                "session": episode.episode,
                "seed": episode.seed,
                "task": self.task,
            },
        )
        if run is not None:
            self.stored.append(run)
            self.report(
                f"stored session {episode.episode}: {len(episode.requests)} chunks, median "
                f"{episode.latency_ms:.1f} ms, run {run} ({status})"
            )

    def start(self) -> LerobotServer:
        """Bind and serve on gRPC's threads; ``self.port`` is the bound port (0 picks a free one)."""
        from concurrent import futures

        import grpc
        from lerobot.transport import services_pb2_grpc
        from lerobot.transport.utils import MAX_MESSAGE_SIZE

        server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=4),
            options=[
                ("grpc.max_receive_message_length", MAX_MESSAGE_SIZE),
                ("grpc.max_send_message_length", MAX_MESSAGE_SIZE),
            ],
        )
        services_pb2_grpc.add_AsyncInferenceServicer_to_server(self.servicer, server)
        port = server.add_insecure_port(f"{self.host}:{self.port}")
        if port == 0:
            raise EEBenchError(
                f"cannot bind {self.host}:{self.port} (in use, or not an address of this machine): "
                "choose another --port"
            )
        self.port = port
        server.start()
        self._grpc = server
        return self

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def close(self, status: str = "ok") -> None:
        """Stop serving and store the open session with ``status``."""
        if self._grpc is not None:
            self._grpc.stop(grace=1.0).wait()
            self._grpc = None
        with contextlib.suppress(Exception):
            self.servicer.stop()
        self.servicer.end_session(status)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def kept(self) -> str:
        return (
            f"{len(self.stored)} client sessions stored as runs of their own in "
            f"{self.served.request.results or 'the results store'}"
        )
