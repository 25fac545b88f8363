"""``eebench serve --protocol vla-eval``: a model server for allenai's vla-evaluation-harness.

The server is a vla-eval ``PredictModelServer`` (its chunk buffer, its batching across sessions),
served by vla-eval's own connection handler over WebSocket + msgpack. Each observation the
harness sends becomes a lerobot frame the way vla-eval's LeRobot bridge builds one (cameras
mapped to the policy's image features by the benchmark's :class:`Layout`, the state as
``observation.state``, the instruction as ``task``), goes through the policy's own preprocessor,
and is answered with one chunk from :class:`~eebench.serve.policy.ServedPolicy` (postprocessed,
``n_action_steps`` long; the harness executes it action by action). Its action and observation
specs are the benchmark's, restricted to what the policy takes, so the harness's spec check is
clean.

    $ eebench serve --protocol vla-eval --policy smolvla-libero --vad 8,8,10 --port 8000
    $ vla-eval run --config my_libero.yaml --server-url ws://127.0.0.1:8000 --no-docker

Each episode the harness ends is stored as a run of its own (:mod:`eebench.serve.record`):
task and group from the harness's task (LIBERO: suite and task id), episode = its episode
index, seed ``--seed + episode``, success from the episode-end message, the look
``vla-eval@<size>`` and the step limit vla-eval's LIBERO uses (libero_spatial 220, not
lerobot's 280; ``--max-steps`` when the harness config sets ``max_steps``). A failed episode
always runs to the step limit, so one whose step count differs from the limit the server assumed
is reported and not stored (restart with the harness's ``--max-steps``).

Robustness: frames over ``--max-message-mb`` close the connection (WebSocket 1009); a frame
that is not a vla-eval message (not msgpack, no type/payload/seq/timestamp, an unknown type,
nested deeper than 32 levels, an ``__ndarray__`` whose bytes do not fit its shape and dtype, an
image whose PNG or JPEG header declares more than 4 times the camera side) is answered with an
ERROR message naming the field, before any image is decoded, and the connection goes on. What
the frames decode to is bounded across clients too: a frame waits until the images and arrays of
the frames in flight leave room for its own (1 GiB in all). An observation whose values the
policy cannot take (a camera that is not HxWx3 uint8, a state of another length, NaN or inf) is
answered with an ERROR naming the field; an error inside the server is answered with a generic
ERROR, its traceback goes to the server's log. The server keeps serving other clients throughout.

Wraps vla-eval 0.8.0 (pinned): ``model_servers.serve._handle_connection`` and
``_make_process_request`` are used as they are, with websockets' ``max_size`` bounding frames
(vla-eval's own ``serve_async`` sets none). A test fails loudly if they move.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

from eebench.errors import EEBenchError
from eebench.policies.rows import stack_batches
from eebench.serve import internal_errors
from eebench.serve.policy import ServedEpisode, ServedPolicy

HARNESS = "vla-eval"
PROTOCOL = "vla-eval"
DEFAULT_PORT = 8000
DEFAULT_MAX_MESSAGE_MB = 16.0  # two 256 px camera frames are ~0.4 MiB raw
DEFAULT_MAX_WAIT_MS = 10.0  # vla-eval's PredictModelServer default (max_wait_time=0.01)
MAX_SIDE_FACTOR = 4  # an image may be this many times the benchmark's (or the policy's) camera side
DECODE_BUDGET_MB = 1024.0  # decoded images and arrays of every frame in flight, all clients together
MAX_PAYLOAD_DEPTH = 32  # a vla-eval message nests a few levels; msgpack itself allows 1024

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Layout:
    """How one vla-eval benchmark's observations and tasks map onto eebench's names."""

    benchmark: str
    """eebench's name for the benchmark (the store's ``benchmark``)."""
    cameras: dict[str, str]
    """vla-eval camera name (``obs["images"]`` key) -> lerobot image feature."""
    state: str | None
    """Observation key of the proprioceptive state (sent as ``observation.state``)."""
    camera_params: dict[str, str] = field(default_factory=dict)
    """Camera -> the benchmark constructor flag that makes vla-eval send it."""
    state_param: str | None = None
    """The constructor flag that makes vla-eval send the state."""
    image_size: int = 256
    """The camera size the harness renders (the look label of its episodes when no frame was seen)."""
    state_dim: int | None = None
    """Values in the state the harness sends."""
    action_dim: int | None = None
    """Values in an action the harness executes."""

    def task(self, task: dict) -> tuple[str, str]:
        """``(task, group)`` of the harness's task descriptor."""
        raise NotImplementedError

    def step_limit(self, group: str) -> int:
        """vla-eval's own episode limit for the group (its benchmark's default ``max_steps``)."""
        raise NotImplementedError

    def specs(self, policy_cameras: set[str], has_state: bool) -> tuple[dict, dict]:
        """(action spec, observation spec) the server declares: the benchmark's, for what the policy takes."""
        raise NotImplementedError


class LiberoLayout(Layout):
    """vla-eval's LIBERO: ``agentview`` and ``wrist`` cameras, 8-d ``states``, 7-d delta actions."""

    def task(self, task: dict) -> tuple[str, str]:
        from eebench.envs import libero

        suite, task_id = task.get("suite"), task.get("task_id")
        if not isinstance(suite, str) or not isinstance(task_id, int):
            raise EEBenchError(f"LIBERO episode_start needs task.suite and task.task_id, got {sorted(task)}")
        ref = libero.resolve_tasks(f"{suite}:{task_id}")[0]
        return ref.name, ref.group

    def step_limit(self, group: str) -> int:
        from vla_eval.benchmarks.libero.benchmark import MAX_STEP_MAPPING

        return int(MAX_STEP_MAPPING.get(group, 300))  # 300: vla-eval's own default for an unlisted suite

    def specs(self, policy_cameras: set[str], has_state: bool) -> tuple[dict, dict]:
        from vla_eval import specs

        action = {"position": specs.POSITION_DELTA, "rotation": specs.ROTATION_AA, "gripper": specs.GRIPPER_CLOSE_POS}
        obs = {cam: specs.IMAGE_RGB for cam, key in self.cameras.items() if key in policy_cameras}
        obs["language"] = specs.LANGUAGE
        if has_state:
            obs["state"] = specs.STATE_EEF_POS_AA_GRIP
        return action, obs


# eebench benchmark -> its vla-eval layout (the cameras are lerobot's LIBERO mapping, envs/libero.CAMERAS)
LAYOUTS: dict[str, Layout] = {
    "libero": LiberoLayout(
        "libero",
        {"agentview": "observation.images.image", "wrist": "observation.images.image2"},
        "states",
        camera_params={"wrist": "send_wrist_image"},
        state_param="send_state",
        image_size=256,  # LIBERO_ENV_RESOLUTION
        state_dim=8,  # eef position, axis-angle rotation, 2 gripper joints
        action_dim=7,
    ),
}


def layout_for(benchmark: str) -> Layout:
    from eebench.errors import unknown

    if benchmark not in LAYOUTS:
        raise unknown("vla-eval benchmark layout", benchmark, LAYOUTS)
    return LAYOUTS[benchmark]


def check_policy_fits(policy: str, benchmark: str) -> None:
    """Before a model is built, from the policy's preset or ``config.json``: it takes no camera
    vla-eval's benchmark does not send, and its state and actions have the benchmark's sizes
    (a policy whose files say nothing here is checked once it is loaded)."""
    layout = layout_for(benchmark)
    found = _policy_inputs(policy)
    if found is None:
        return
    cameras, state_dim, action_dim = found
    missing = sorted(cameras - set(layout.cameras.values()))
    if missing:
        raise EEBenchError(
            f"policy {policy} takes cameras {', '.join(missing)} that vla-eval's {benchmark} does not send "
            f"(it sends {', '.join(sorted(layout.cameras.values()))}); serve a policy made for it"
        )
    for what, theirs, mine in (("state", layout.state_dim, state_dim), ("action", layout.action_dim, action_dim)):
        if theirs is not None and mine is not None and theirs != mine:
            raise EEBenchError(
                f"policy {policy} has a {mine}-d {what} but vla-eval's {benchmark} has {theirs}-d ones: "
                "serve a policy made for it"
            )


def _policy_inputs(policy: str) -> tuple[set[str], int | None, int | None] | None:
    """(cameras, state dim, action dim) from a preset or a checkpoint's config.json; None: not known here."""
    import json
    from pathlib import Path

    from eebench.policies.presets import PRESETS

    if policy in PRESETS:
        preset = PRESETS[policy]
        return set(preset.cameras), preset.state_dim, preset.action_dim
    try:
        config = json.loads((Path(policy).expanduser() / "config.json").read_text())
        features = config.get("input_features") or {}
        cameras = {k for k, f in features.items() if isinstance(f, dict) and f.get("type") == "VISUAL"}
        state = (features.get("observation.state") or {}).get("shape")
        action = ((config.get("output_features") or {}).get("action") or {}).get("shape")
        return cameras, int(state[0]) if state else None, int(action[0]) if action else None
    except (OSError, ValueError, AttributeError, TypeError, IndexError, KeyError):
        return None


def model_server_class():
    """The ``PredictModelServer`` subclass (built on first use: vla-eval is an optional extra)."""
    try:
        from vla_eval.model_servers.predict import PredictModelServer
    except ImportError:
        raise EEBenchError("vla-eval is not installed: install the serve extra (pip install -e '.[serve]')") from None

    class EEBenchModelServer(PredictModelServer):
        """Serves a :class:`ServedPolicy`; every ended episode is handed to ``on_episode`` (the store)."""

        def __init__(
            self,
            served: ServedPolicy,
            layout: Layout,
            *,
            max_steps: int | None = None,
            max_batch_size: int = 1,
            max_wait_time: float = DEFAULT_MAX_WAIT_MS / 1000,
            on_episode: Callable[..., None] | None = None,
        ) -> None:
            super().__init__(chunk_size=served.chunk_steps, max_batch_size=max_batch_size, max_wait_time=max_wait_time)
            self.served, self.layout, self.max_steps = served, layout, max_steps
            config = served.ep.policy.config
            self.policy_cameras = set(config.image_features)
            self.has_state = config.robot_state_feature is not None
            self.state_dim = int(config.robot_state_feature.shape[0]) if self.has_state else None
            sides = [max(f.shape[-2:]) for f in config.image_features.values()] + [layout.image_size]
            self.max_side = MAX_SIDE_FACTOR * max(sides)
            missing = sorted(self.policy_cameras - set(layout.cameras.values()))
            if missing:
                raise EEBenchError(
                    f"policy {served.request.policy} takes cameras {', '.join(missing)} that vla-eval's "
                    f"{layout.benchmark} does not send ({', '.join(layout.cameras)}); serve a policy made for it"
                )
            self.on_episode = on_episode
            self.episodes: dict[str, ServedEpisode] = {}
            self.looks: dict[str, str] = {}
            self.lock = threading.Lock()

        # --- declarations (HELLO) ---
        def get_observation_params(self) -> dict[str, Any]:
            params = {
                flag: True
                for cam, flag in self.layout.camera_params.items()
                if self.layout.cameras[cam] in self.policy_cameras
            }
            if self.has_state and self.layout.state_param:
                params[self.layout.state_param] = True
            return params

        def get_action_spec(self):
            return self.layout.specs(self.policy_cameras, self.has_state)[0]

        def get_observation_spec(self):
            return self.layout.specs(self.policy_cameras, self.has_state)[1]

        # --- episodes ---
        async def on_episode_start(self, config: dict[str, Any], ctx) -> None:
            task = config.get("task") if isinstance(config, dict) else None
            if not isinstance(task, dict):
                raise EEBenchError("episode_start needs a 'task' object")
            from eebench.checks import MAX_SEED

            index, top = task.get("episode_idx", 0), MAX_SEED - self.served.request.seed
            if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index <= top:
                raise EEBenchError(f"task.episode_idx {index!r}: give an episode index from 0 to {top}")
            with internal_errors("starting an episode"):
                name, group = self.layout.task(task)
                episode = self.served.start_episode(name, group, str(task.get("name", "")), index)
            with self.lock:
                self.episodes[ctx.session_id] = episode
            await super().on_episode_start(config, ctx)

        async def on_episode_end(self, result: dict[str, Any], ctx) -> None:
            await super().on_episode_end(result, ctx)
            with self.lock:
                episode = self.episodes.pop(ctx.session_id, None)
                look = self.looks.pop(ctx.session_id, None)
            metrics = result.get("metrics") if isinstance(result, dict) else None
            if episode is None or not isinstance(metrics, dict) or "success" not in metrics:
                if episode is not None:
                    log.warning(
                        "episode %s of %s ended without an outcome (client gone?): not stored",
                        episode.episode,
                        episode.task,
                    )
                return
            if self.on_episode is not None:
                from anyio.to_thread import run_sync

                await run_sync(self.on_episode, episode, bool(metrics["success"]), result.get("steps"), look)

        # --- inference ---
        async def on_observation(self, obs, ctx) -> None:
            check_observation(obs, self.layout, self.policy_cameras, self.state_dim)  # before it joins a batch
            await super().on_observation(obs, ctx)

        def frame(self, obs: dict, ctx) -> dict:
            """The preprocessed batch of one vla-eval observation (vla-eval's LeRobot bridge's frame)."""
            import numpy as np
            from lerobot.policies.utils import prepare_observation_for_inference

            images = obs.get("images") if isinstance(obs, dict) else None
            if not isinstance(images, dict):
                raise EEBenchError("observation needs an 'images' object of camera -> HxWx3 uint8")
            frame = {}
            for cam, key in self.layout.cameras.items():
                if key in self.policy_cameras:
                    if cam not in images:
                        raise EEBenchError(f"observation lacks camera {cam!r} (it has {sorted(images)})")
                    frame[key] = np.ascontiguousarray(np.asarray(images[cam], dtype=np.uint8))
            if self.has_state:
                state = obs.get(self.layout.state)
                if state is None:
                    raise EEBenchError(f"observation lacks the state {self.layout.state!r}")
                frame["observation.state"] = np.asarray(state, dtype=np.float32)
            with self.lock:
                if ctx.session_id not in self.looks:
                    first = frame[next(iter(frame))]
                    self.looks[ctx.session_id] = f"{HARNESS}@{first.shape[0]}"
            device = next(self.served.ep.policy.parameters()).device
            batch = prepare_observation_for_inference(frame, device, task=str(obs.get("task_description", "")))
            return self.served.ep.preprocessor(batch)

        def episode_of(self, ctx) -> ServedEpisode:
            with self.lock:
                episode = self.episodes.get(ctx.session_id)
            if episode is None:
                raise EEBenchError("observation before episode_start: send episode_start first")
            return episode

        def predict(self, obs, ctx):
            return self.predict_batch([obs], [ctx])[0]

        def predict_batch(self, obs_batch, ctx_batch):
            import torch

            episodes = [self.episode_of(ctx) for ctx in ctx_batch]
            with internal_errors("answering an observation"):
                batch = stack_batches([self.frame(o, c) for o, c in zip(obs_batch, ctx_batch)])
                with torch.inference_mode():
                    chunk = self.served.chunk(episodes, batch)
                    actions = self.served.ep.postprocessor(chunk)
                actions = actions.detach().to("cpu").float().numpy()
            return [{"actions": a} for a in actions]

    return EEBenchModelServer


# --- serving with bounded frames -----------------------------------------------------------------


class DecodeBudget:
    """Bytes that frames in flight may decode to, shared by every connection: a frame waits until
    the frames before it have been answered and leave room for its images and arrays."""

    def __init__(self, total_bytes: int) -> None:
        self.total, self.used = int(total_bytes), 0
        self._changed = None

    async def acquire(self, n: int) -> None:
        import anyio

        if self._changed is None:
            self._changed = anyio.Condition()
        async with self._changed:
            while self.used and self.used + n > self.total:
                await self._changed.wait()
            self.used += n

    async def release(self, n: int) -> None:
        async with self._changed:
            self.used -= n
            self._changed.notify_all()


class _CheckedSocket:
    """The client's WebSocket as vla-eval's handler reads it: a frame that is no vla-eval message,
    or would decode to too much, is answered with an ERROR and skipped (the connection goes on);
    the others pass once the shared :class:`DecodeBudget` has room for what they decode to."""

    def __init__(self, ws: Any, max_side: int | None = None, budget: DecodeBudget | None = None) -> None:
        self._ws, self.max_side, self.budget = ws, max_side, budget

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ws, name)

    def __aiter__(self):
        return self._frames()

    async def _frames(self):
        async for raw in self._ws:
            budget = self.budget
            problem, decoded = inspect_frame(raw, self.max_side)
            if problem is None and budget is not None and decoded > budget.total:
                problem = (
                    f"the frame's images and arrays decode to {decoded / 2**20:.0f} MiB, over the server's "
                    f"{budget.total / 2**20:.0f} MiB: send fewer or smaller images"
                )
            if problem is None:
                if budget is None:
                    yield raw
                    continue
                await budget.acquire(decoded)
                try:
                    yield raw  # the handler answers this frame before it asks for the next
                finally:
                    await budget.release(decoded)
                continue
            from vla_eval.protocol.messages import Message, MessageType, pack_message

            log.warning("refused a frame: %s", problem)
            await self._ws.send(pack_message(Message(type=MessageType.ERROR, payload={"error": problem}, seq=0)))


def message_problem(raw: Any, max_side: int | None = None) -> str | None:
    """Why ``raw`` is not a vla-eval message (None if it is one); cheap: images are not decoded.

    >>> import msgpack
    >>> message_problem(b"not msgpack")[:31]
    'not a msgpack vla-eval message '
    >>> message_problem(msgpack.packb({"type": "hello", "payload": {}, "seq": 1, "timestamp": 0.0}))
    >>> message_problem(msgpack.packb({"type": "shutdown", "payload": {}, "seq": 1, "timestamp": 0.0}))
    "unknown message type 'shutdown' (vla-eval protocol 1 has: hello, observation, ..., error)"
    >>> state = {"__ndarray__": True, "data": b"\\0" * 12, "dtype": "<f4", "shape": [8]}
    >>> message_problem(msgpack.packb({"type": "observation", "payload": {"states": state}, "seq": 1,
    ...                                "timestamp": 0.0}))
    'payload.states: 12 bytes do not fit an array of shape [8] and dtype <f4 (32 bytes)'
    """
    return inspect_frame(raw, max_side)[0]


def inspect_frame(raw: Any, max_side: int | None = None) -> tuple[str | None, int]:
    """(why ``raw`` is not a vla-eval message or None, the bytes its images and arrays decode to).

    Arrays are checked against their declared shape and dtype, and PNG and JPEG images by their
    headers (no pixel is decoded): a side over ``max_side`` is refused.
    """
    import msgpack
    from vla_eval.protocol.messages import PROTOCOL_VERSION, MessageType

    if not isinstance(raw, (bytes, bytearray)):
        return "text frame: vla-eval messages are binary msgpack", 0
    try:
        doc = msgpack.unpackb(raw, raw=False)
    except Exception as err:  # noqa: BLE001 (msgpack raises several classes for garbage)
        return f"not a msgpack vla-eval message ({type(err).__name__})", 0
    if not isinstance(doc, dict):
        return f"a vla-eval message is a msgpack map, not {type(doc).__name__}", 0
    missing = [k for k in ("type", "payload", "seq", "timestamp") if k not in doc]
    if missing:
        return f"message lacks {', '.join(missing)}", 0
    if doc["type"] not in {t.value for t in MessageType}:
        return (
            f"unknown message type {doc['type']!r} (vla-eval protocol {PROTOCOL_VERSION} has: "
            + ", ".join(t.value for t in MessageType)
            + ")"
        ), 0
    if not isinstance(doc["payload"], dict) or not isinstance(doc["seq"], int):
        return "message payload must be a map and seq an integer", 0
    decoded = 0
    stack: list[tuple[str, Any, int]] = [("payload", doc["payload"], 1)]
    while stack:  # iterative: msgpack nests up to 1024 levels, deeper than Python's recursion
        where, value, depth = stack.pop()
        if depth > MAX_PAYLOAD_DEPTH:
            return f"{where}: the payload nests deeper than {MAX_PAYLOAD_DEPTH} levels", 0
        if isinstance(value, dict):
            if "__ndarray__" in value or "__image__" in value:
                problem, size = _array_problem(where, value, max_side)
                if problem is not None:
                    return problem, 0
                decoded += size
                continue
            stack.extend((f"{where}.{k}", v, depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((f"{where}[{i}]", v, depth + 1) for i, v in enumerate(value))
    return None, decoded


def _array_problem(where: str, value: dict, max_side: int | None) -> tuple[str | None, int]:
    """What is wrong with one encoded array or image (vla-eval's numpy and image codecs), and its decoded size."""
    import numpy as np

    fmt = value.get("format", "raw") if "__image__" in value else "raw"
    data, shape = value.get("data"), value.get("shape")
    if not isinstance(data, bytes):
        return f"{where}: an encoded array needs 'data' bytes", 0
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape) or len(shape) > 8:
        return f"{where}: 'shape' must be a list of at most 8 non-negative integers, not {shape!r}", 0
    if fmt == "raw":
        try:
            dtype = np.dtype(value.get("dtype"))
        except (TypeError, ValueError):
            return f"{where}: unknown dtype {value.get('dtype')!r}", 0
        if dtype.kind not in "biuf":
            return f"{where}: dtype {dtype} is not bool, integer or float", 0
        size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if size != len(data):
            return (
                f"{where}: {len(data)} bytes do not fit an array of shape {shape} and dtype "
                f"{value.get('dtype')} ({size} bytes)"
            ), 0
        if max_side is not None and len(shape) == 3 and max(shape[:2]) > max_side:
            return f"{where}: a {shape[0]}x{shape[1]} image is over this server's {max_side} pixels a side", 0
        return None, size
    if fmt not in ("png", "jpeg"):
        return f"{where}: image format {fmt!r} is not raw, png or jpeg", 0
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as image:  # reads the header only
            (width, height), bands, kind = image.size, len(image.getbands()), image.format
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as err:
        return f"{where}: not a {fmt} image ({type(err).__name__})", 0
    if kind != fmt.upper():
        return f"{where}: the data is {kind}, not {fmt}", 0
    if max_side is not None and max(width, height) > max_side:
        return (
            f"{where}: a {width}x{height} image is over this server's {max_side} pixels a side "
            "(send the benchmark's camera size)"
        ), 0
    return None, width * height * bands


def check_observation(obs: Any, layout: Layout, cameras: set[str], state_dim: int | None) -> None:
    """A one-line EEBenchError naming the field when a decoded observation holds what the policy
    cannot take: a camera that is not HxWx3 uint8, a state of another length, NaN or inf."""
    import numpy as np

    if not isinstance(obs, dict):
        raise EEBenchError(f"an observation is a map, not {type(obs).__name__}")
    images = obs.get("images")
    if not isinstance(images, dict):
        raise EEBenchError("observation needs an 'images' object of camera -> HxWx3 uint8")
    for cam, key in layout.cameras.items():
        if key not in cameras:
            continue
        if cam not in images:
            raise EEBenchError(f"observation lacks camera {cam!r} (it has {sorted(images)})")
        image = images[cam]
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            kind = image.dtype if isinstance(image, np.ndarray) else type(image).__name__
            raise EEBenchError(f"images.{cam} is {kind}: send HxWx3 uint8 pixels (0-255)")
        if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
            raise EEBenchError(f"images.{cam} has shape {list(image.shape)}: send HxWx3 uint8 pixels")
    if state_dim is not None:
        name = layout.state
        state = obs.get(name)
        if state is None:
            raise EEBenchError(f"observation lacks the state {name!r}")
        try:
            values = np.asarray(state, dtype=np.float64)
        except (TypeError, ValueError):
            raise EEBenchError(f"{name} must be {state_dim} numbers") from None
        if values.ndim != 1 or values.shape[0] != state_dim:
            raise EEBenchError(f"{name} has shape {list(values.shape)}: the policy takes {state_dim} values")
        if not np.isfinite(values).all():
            raise EEBenchError(f"{name} holds NaN or inf: send finite values")
    text = obs.get("task_description", "")
    if not isinstance(text, str):
        raise EEBenchError(f"task_description must be a string, not {type(text).__name__}")


async def _serve(model_server: Any, host: str, port: int, max_bytes: int, *, task_status) -> None:
    import anyio
    from vla_eval.model_servers.serve import _handle_connection, _make_process_request
    from websockets.asyncio.server import serve as ws_serve

    budget = DecodeBudget(int(DECODE_BUDGET_MB * 2**20))
    max_side = getattr(model_server, "max_side", None)

    async def handler(ws: Any) -> None:
        await _handle_connection(_CheckedSocket(ws, max_side, budget), model_server)

    async with anyio.create_task_group() as tg:
        await model_server.on_serve_start(tg)
        async with ws_serve(
            handler,
            host,
            port,
            process_request=_make_process_request(model_server),
            compression=None,
            max_size=max_bytes,
            ping_interval=None,
        ) as server:
            task_status.started(server.sockets[0].getsockname()[1])
            await anyio.sleep_forever()


class Background:
    """A model server on a daemon thread (vla-eval's ``api.serve_background`` with bounded frames)."""

    def __init__(self, model_server: Any, host: str, port: int, max_bytes: int) -> None:
        from anyio.from_thread import start_blocking_portal

        self.host = host
        self._portal_cm = start_blocking_portal()
        try:
            self._future, self.port = self._portal_cm.__enter__().start_task(
                _serve, model_server, host, port, max_bytes
            )
        except BaseException as exc:
            self._portal_cm.__exit__(type(exc), exc, exc.__traceback__)
            if isinstance(exc, OSError):
                raise EEBenchError(
                    f"cannot listen on {host}:{port} ({exc.strerror or exc}): choose another --port"
                ) from None
            raise

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def close(self) -> None:
        if self._portal_cm is not None:
            self._future.cancel()
            self._portal_cm.__exit__(None, None, None)
            self._portal_cm = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class VlaEvalServer:
    """Everything ``eebench serve --protocol vla-eval`` runs: the model server, its store writes, its tallies."""

    served: ServedPolicy
    benchmark: str = "libero"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    max_steps: int | None = None
    max_batch_size: int = 1
    max_wait_ms: float = DEFAULT_MAX_WAIT_MS
    """After a batch, how long vla-eval waits for the next one to fill before it runs what has come
    (its ``max_wait_time``): longer fills batches under load, shorter answers a lone session sooner."""
    max_message_mb: float = DEFAULT_MAX_MESSAGE_MB
    stored: list[int] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    report: Callable[[str], None] = lambda line: None

    def __post_init__(self) -> None:
        if self.max_batch_size < 1:
            raise EEBenchError(f"--max-batch-size {self.max_batch_size}: give at least 1")
        if not 0 <= self.max_wait_ms <= 60_000:
            raise EEBenchError(f"--max-wait-ms {self.max_wait_ms}: give 0..60000 milliseconds")
        if not 0 < self.max_message_mb <= 1024:
            raise EEBenchError(f"--max-message-mb {self.max_message_mb}: give a size in (0, 1024] MiB")
        self.layout = layout_for(self.benchmark)
        theirs = self.served.budget_map_benchmark
        if theirs is not None and theirs != self.layout.benchmark:
            raise EEBenchError(
                f"budget map {self.served.request.budget_map} was chosen on {theirs}, not {self.layout.benchmark}: "
                f"serve a map made with `eebench best {self.layout.benchmark} --out`"
            )
        self.model_server = model_server_class()(
            self.served,
            self.layout,
            max_steps=self.max_steps,
            max_batch_size=self.max_batch_size,
            max_wait_time=self.max_wait_ms / 1000,
            on_episode=self.store,
        )

    def step_limit(self, group: str) -> int:
        return self.max_steps or self.layout.step_limit(group)

    def store(self, episode: ServedEpisode, success: bool, steps: int | None, look: str | None) -> None:
        """Store one ended episode (a run of its own), unless its step count shows another step limit."""
        import vla_eval

        from eebench.serve.record import store_episode

        limit = self.step_limit(episode.group)
        if steps is not None and (steps > limit or (not success and steps != limit)):
            why = (
                f"{episode.task} episode {episode.episode} ran {steps} steps but the server assumed vla-eval's "
                f"limit {limit}: not stored (restart `eebench serve` with --max-steps {steps} "
                "if the harness config sets it)"
            )
            self.refused.append(why)
            self.report(why)
            return
        run = store_episode(
            self.served,
            episode,
            benchmark=self.layout.benchmark,
            render=look or f"{HARNESS}@{self.layout.image_size}",
            step_limit=limit,
            success=success,
            steps=steps,
            provenance={
                "protocol": PROTOCOL,
                "harness": HARNESS,
                "harness_version": vla_eval.__version__,
                "server": f"{self.host}:{self.port}",
                "max_batch_size": self.max_batch_size,
                "max_wait_ms": self.max_wait_ms,
            },
        )
        self.stored.append(run)
        self.report(
            f"stored {episode.task} episode {episode.episode} (seed {episode.seed}): "
            f"{'success' if success else 'failure'} in {steps} steps, {len(episode.requests)} chunks, "
            f"median {episode.latency_ms:.1f} ms per chunk, run {run}"
        )

    def start(self) -> Background:
        """Listen (on a daemon thread) and return the handle; ``.url`` is where the harness connects."""
        handle = Background(self.model_server, self.host, self.port, int(self.max_message_mb * 2**20))
        self.port = handle.port
        return handle

    def kept(self) -> str:
        """What the store holds from this server (the Ctrl-C line)."""
        runs = f" (runs {self.stored[0]}-{self.stored[-1]})" if self.stored else ""
        open_ = len(self.model_server.episodes)
        return (
            f"{len(self.stored)} served episodes stored as runs of their own{runs} in "
            f"{self.served.request.results or 'the results store'}; {open_} episodes in flight were not stored"
        )
