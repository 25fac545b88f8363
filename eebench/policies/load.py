"""Load a frozen lerobot policy by preset name, hub id, or local checkpoint directory.

    >>> from eebench.policies.load import load_policy
    >>> loaded = load_policy("smolvla-tiny")          # built locally, random weights
    >>> loaded.family, loaded.source
    ('smolvla', 'smolvla-tiny')

A hub id or a directory goes through lerobot's own ``from_pretrained`` and processor loading,
exactly as ``lerobot-eval`` does; offline with nothing cached this fails in one line. After
loading, every tensor of the policy's state dict is checked against ``model.safetensors``
(names, shapes, values): lerobot's pi0.5 ``from_pretrained`` keeps random weights with only a
warning when the state dict does not load, so a partial checkpoint is an error here, naming the
tensors. What differs per family (how a preset is built, what a checkpoint carries beside
lerobot's files) comes from ``eebench/policies/<family>/build.py`` and ``checkpoint.py``.

A loaded policy's ``revision`` (its ``policy_id`` in the results store) is its identity: a
preset's fingerprint (every field of the preset), or for a checkpoint (a directory or a hub id)
``sha256:<weights>+config:<behaviour>`` (:func:`checkpoint_revision`): the hash of
``model.safetensors`` and the hash of everything else loaded with it that can change the actions,
in canonical form, so an edit of ``n_action_steps`` is a new id and a re-indented ``config.json``
is not (:func:`behaviour_identity` says which fields count).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eebench.errors import EEBenchError, load_json
from eebench.policies.adapter import families, family_module
from eebench.policies.presets import PRESETS, Preset, get_preset

WEIGHTS_FILE = "model.safetensors"  # lerobot's SAFETENSORS_SINGLE_FILE
CONFIG_FILE = "config.json"
# The processors lerobot's make_pre_post_processors reads beside the config (its default pipeline names);
# their steps' state files (normalisation statistics) are named inside them.
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
# config.json fields that cannot change a loaded policy's actions: where it is published (the hub's
# bookkeeping), what it was fine-tuned from (lerobot loads the weights given, never these), the device
# (eebench sets it from --device), and the optimiser's and scheduler's settings (training only).
# Every other field counts, including ones only training reads (freeze_*, train_*): when in doubt, a
# field is part of the identity, since a needless new id costs a re-run and a missing one a stale result.
NON_BEHAVIOUR_FIELDS = frozenset(
    {"push_to_hub", "repo_id", "private", "tags", "license", "pretrained_path", "pretrained_revision", "device"}
)
NON_BEHAVIOUR_PREFIXES = ("optimizer_", "scheduler_")
CONFIG_ID_MARK = "+config:"  # between the weights' hash and the behaviour's in a checkpoint's revision


@dataclass
class LoadedPolicy:
    """A frozen lerobot policy with its processors and where it came from."""

    policy: Any  # lerobot PreTrainedPolicy
    preprocessor: Any
    postprocessor: Any
    family: str
    source: str  # preset name, hub id, or directory as given
    revision: str | None = None
    preset: Preset | None = None
    meta: dict = field(default_factory=dict)  # tensors_loaded: (from the checkpoint, in the policy)

    def weights_hash(self) -> str:
        """sha256 over the frozen policy's state dict (names, shapes, bytes), 16 hex digits."""
        return state_dict_hash(self.policy.state_dict())


def state_dict_hash(state: dict) -> str:
    import torch

    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name]
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        if t.device.type != "meta":
            h.update(t.detach().to("cpu").contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def freeze(policy) -> None:
    policy.eval()
    for p in policy.parameters():
        p.requires_grad_(False)


def build_preset(preset: Preset | str, device: str = "cpu", meta: bool = False) -> LoadedPolicy:
    """Build a preset policy locally (random weights from ``preset.seed``).

    ``meta=True`` builds it on the meta device: no memory, no compute (for FLOP counting).
    """
    preset = get_preset(preset) if isinstance(preset, str) else preset
    return family_module(preset.family, "build").build(preset, device=device, meta=meta)


def save_checkpoint(loaded: LoadedPolicy, directory: str | Path) -> Path:
    """Write ``loaded`` as a self-contained checkpoint directory that ``load_policy`` reads offline."""
    return family_module(loaded.family, "checkpoint").save_checkpoint(loaded, directory)


def load_policy(source: str, device: str = "cpu", meta: bool = False) -> LoadedPolicy:
    """Load by preset name, local checkpoint directory, or hub id (in that order)."""
    kind = check_source(source)
    if kind == "preset":
        return build_preset(source, device=device, meta=meta)
    path = str(Path(source).expanduser()) if kind == "checkpoint" else source
    return _load_pretrained(path, source, device)


def check_source(source: str) -> str:
    """What ``source`` names, ``"preset"``, ``"checkpoint"`` (a directory, checked) or ``"hub"``;
    a one-line error otherwise. Needs no torch, so commands call it before building anything.

    >>> check_source("smolvla-tiny")
    'preset'
    """
    if source in PRESETS:
        return "preset"
    path = Path(source).expanduser()
    if path.is_dir():
        check_checkpoint_directory(path, source)
        return "checkpoint"
    if "/" in source and not source.startswith((".", "/")) and source.count("/") == 1:
        return "hub"
    from eebench.errors import did_you_mean

    raise EEBenchError(
        f"unknown policy {source!r}{did_you_mean(source, PRESETS)}: not a preset, a checkpoint directory or a hub id "
        f"(owner/name); presets: {', '.join(sorted(PRESETS))}"
    )


def check_checkpoint_directory(path: Path, source: str) -> str:
    """A checkpoint directory's config.json and weights, checked before any model is built; returns its type."""
    config = path / CONFIG_FILE
    if not config.is_file():
        raise EEBenchError(
            f"checkpoint directory {source!r} has no {CONFIG_FILE}: give a lerobot policy directory "
            "(save_pretrained writes config.json and model.safetensors), or a preset"
        )
    try:
        data = load_json(config.read_text(), str(config))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise EEBenchError(f"{config} is not valid JSON ({err}); restore it from the policy's checkpoint") from None
    policy_type = data.get("type") if isinstance(data, dict) else None
    if not policy_type:
        raise EEBenchError(f"{config} names no policy \"type\"; restore it from the policy's checkpoint")
    if policy_type not in families():
        raise EEBenchError(
            f"policy {source!r} is a lerobot {policy_type!r} policy; eebench supports: {', '.join(families())} "
            "(give a policy of one of these)"
        )
    if not (path / WEIGHTS_FILE).is_file():
        raise EEBenchError(
            f"checkpoint directory {source!r} has no {WEIGHTS_FILE}; copy the policy's weights beside its config.json"
        )
    return policy_type


@contextmanager
def _scratch_tempdir():
    """``tempfile``'s files go to a directory removed afterwards. lerobot's
    ``PreTrainedConfig.from_pretrained`` writes the parsed config to a ``NamedTemporaryFile(delete=False)``
    and never removes it: without this every load of a checkpoint left a ``/tmp/tmp*.json``."""
    saved = tempfile.tempdir
    with tempfile.TemporaryDirectory(prefix="eebench-load-") as scratch:
        tempfile.tempdir = scratch
        try:
            yield
        finally:
            tempfile.tempdir = saved


def _load_pretrained(path_or_id: str, source: str, device: str) -> LoadedPolicy:
    """lerobot's own loading path: config, weights, and the saved pre/post-processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    local = Path(path_or_id).is_dir()
    try:
        with _scratch_tempdir():
            config = PreTrainedConfig.from_pretrained(path_or_id)
    except Exception as err:  # hub errors come in many classes; classify by message
        if local:
            raise EEBenchError(f"cannot read the config of checkpoint {source!r}: {_first_line(err)} "
                               "(restore its config.json from the policy's checkpoint)") from None
        raise _hub_error(source, err) from None
    if config.type not in families():
        raise EEBenchError(
            f"policy {source!r} is a lerobot {config.type!r} policy; eebench supports: {', '.join(families())} "
            "(give a policy of one of these)"
        )
    config.device = device
    build, overrides = family_module(config.type, "checkpoint").loading(path_or_id, config)
    try:
        with quiet_lerobot(), build:
            policy = get_policy_class(config.type).from_pretrained(path_or_id, config=config)
        pre, post = make_pre_post_processors(
            config, pretrained_path=path_or_id,
            preprocessor_overrides={"device_processor": {"device": device}, **overrides},
        )
    except EEBenchError:
        raise
    except Exception as err:
        if local:
            raise EEBenchError(
                f"cannot load checkpoint {source!r}: {_state_dict_error(err) or _first_line(err)} "
                "(restore the checkpoint, or save the policy again with save_pretrained)"
            ) from None
        raise _hub_error(source, err) from None
    weights = _weights_file(path_or_id)
    loaded_count = check_weights_loaded(policy, weights, source)
    freeze(policy)
    revision = checkpoint_revision(path_or_id)
    return LoadedPolicy(
        policy.to(device),
        pre,
        post,
        family=config.type,
        source=source,
        revision=revision,
        meta={"tensors_loaded": loaded_count},
    )


def _weights_file(path_or_id: str) -> Path:
    path = Path(path_or_id) / WEIGHTS_FILE
    if path.is_file():
        return path
    from huggingface_hub import try_to_load_from_cache

    cached = try_to_load_from_cache(path_or_id, WEIGHTS_FILE)
    if not isinstance(cached, str):
        raise EEBenchError(
            f"policy {path_or_id!r} has no {WEIGHTS_FILE} in the local cache; download it or use a checkpoint directory"
        )
    return Path(cached)


def check_weights_loaded(policy, weights: Path, source: str) -> tuple[int, int]:
    """Every tensor of ``policy``'s state dict equals the one of that name in ``weights``.

    Tensors that share storage (tied weights, written once by safetensors) count as loaded when
    one of their names is in the file. Returns (tensors loaded, tensors in the policy); raises
    an ``EEBenchError`` naming the missing, unexpected, mis-shaped or not-loaded tensors.
    """
    import torch
    from safetensors import safe_open

    state = policy.state_dict()
    try:
        handle = safe_open(str(weights), framework="pt")
    except Exception as err:
        raise EEBenchError(f"cannot read {weights} ({_first_line(err)}); restore the checkpoint's weights") from None
    with handle as f:
        in_file = set(f.keys())
        storage: dict[int, set[str]] = {}
        for name, tensor in state.items():
            storage.setdefault(
                tensor.untyped_storage().data_ptr() if tensor.device.type != "meta" else id(tensor), set()
            ).add(name)
        tied = {name: names for names in storage.values() for name in names}
        missing = sorted(n for n in state if n not in in_file and not (tied[n] & in_file))
        unexpected = sorted(in_file - set(state))
        shapes, values = [], []
        for name in sorted(in_file & set(state)):
            stored = f.get_slice(name)
            if tuple(stored.get_shape()) != tuple(state[name].shape):
                shapes.append(f"{name} {tuple(stored.get_shape())} vs {tuple(state[name].shape)}")
            elif not torch.equal(f.get_tensor(name).to(state[name].dtype), state[name].detach().cpu()):
                values.append(name)
    problems = [
        (missing, "missing from the checkpoint"),
        (unexpected, "not in the policy"),
        (shapes, "of another shape (checkpoint vs policy)"),
        (values, "not loaded (random weights kept)"),
    ]
    text = "; ".join(f"{len(names)} {what}: {_names(names)}" for names, what in problems if names)
    if text:
        raise EEBenchError(
            f"checkpoint {source!r} does not fully load: {text} (use the checkpoint this policy was saved as)"
        )
    return len(state), len(state)


def _names(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _file_revision(weights: Path) -> str:
    return "sha256:" + file_sha256(weights)[:16]


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks (a multi-GiB checkpoint never sits in memory)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def checkpoint_revision(path_or_id: str) -> str:
    """A checkpoint's identity: ``sha256:<weights, 16 hex>+config:<behaviour, 12 hex>``.

    The weights are ``model.safetensors``' bytes; the behaviour is :func:`behaviour_identity` of the
    files beside it (a directory's, or for a hub id the local cache's). Torch-free: the FLOP cache
    keys checkpoints by it without building anything.
    """
    return _file_revision(_weights_file(path_or_id)) + CONFIG_ID_MARK + behaviour_identity(
        lambda name: _checkpoint_file(path_or_id, name), _family_files(path_or_id))


def weights_revision(revision: str | None) -> str | None:
    """The weights' part of a revision (a preset's fingerprint is all weights: returned as it is).

    >>> weights_revision("sha256:0123456789abcdef+config:0123456789ab")
    'sha256:0123456789abcdef'
    """
    return revision.split(CONFIG_ID_MARK)[0] if revision else revision


def behaviour_config(config: dict) -> dict:
    """``config.json`` without the fields that cannot change actions (:data:`NON_BEHAVIOUR_FIELDS`).

    >>> behaviour_config({"type": "smolvla", "n_action_steps": 5, "repo_id": "me/x", "optimizer_lr": 1e-4})
    {'type': 'smolvla', 'n_action_steps': 5}
    """
    return {k: v for k, v in config.items()
            if k not in NON_BEHAVIOUR_FIELDS and not k.startswith(NON_BEHAVIOUR_PREFIXES)}


def behaviour_identity(read, family_files: dict | None = None) -> str:
    """12 hex digits over what a checkpoint carries beside its weights that can change its actions.

    ``read(name)`` gives a file's path (or None when absent). Counted: ``config.json``
    (:func:`behaviour_config`), the processors (:data:`PROCESSOR_FILES`: tokenizer, normalisation
    and device steps with their settings), the state files their steps name (normalisation
    statistics, by content) and ``family_files`` (``{relative name: path}``: what eebench's family
    code reads beside lerobot's files, :func:`_family_files`). JSON is parsed and dumped with sorted
    keys, so whitespace and key order do not count; a file that is not JSON counts by its bytes
    (loading it then fails on its own).

    >>> import json, tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "config.json").write_text(json.dumps({"type": "smolvla", "n_action_steps": 5}))
    >>> a = behaviour_identity(lambda name: d / name if (d / name).exists() else None)
    >>> _ = (d / "config.json").write_text(json.dumps({"n_action_steps": 5, "type": "smolvla"}, indent=4))
    >>> a == behaviour_identity(lambda name: d / name if (d / name).exists() else None)
    True
    """
    parts: dict = {}
    config = _json_or_bytes(read(CONFIG_FILE))
    parts[CONFIG_FILE] = behaviour_config(config) if isinstance(config, dict) else config
    for name in PROCESSOR_FILES:
        processor = _json_or_bytes(read(name))
        if processor is None:
            continue
        parts[name] = processor
        steps = processor.get("steps") if isinstance(processor, dict) else None
        for step in steps if isinstance(steps, list) else []:
            state = step.get("state_file") if isinstance(step, dict) else None
            if isinstance(state, str):
                found = read(state) if Path(state).name == state else None  # a plain name beside the file
                parts[state] = file_sha256(found) if found is not None else None
    for name, path in sorted((family_files or {}).items()):
        parts[name] = _json_or_bytes(path)
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _family_files(path_or_id: str) -> dict:
    """``{relative name: path}`` of the files the checkpoint's family reads beside lerobot's
    (``BEHAVIOUR_FILES`` of ``eebench/policies/<family>/checkpoint.py``: SmolVLA's ``vlm/``, the Gemma
    families' geometry and ``tokenizer/``), every file of a directory; none for a hub id."""
    local = Path(path_or_id)
    if not local.is_dir():
        return {}
    try:
        family = json.loads((local / CONFIG_FILE).read_text()).get("type")
    except (OSError, ValueError, AttributeError, RecursionError):
        return {}
    if family not in families():
        return {}
    found = {}
    for name in getattr(family_module(family, "checkpoint"), "BEHAVIOUR_FILES", ()):
        path = local / name
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path] * path.is_file()
        found.update({f.relative_to(local).as_posix(): f for f in files})
    return found


def _json_or_bytes(path: Path | None):
    """A file's parsed JSON, else ``{"sha256": <its bytes'>}`` (None when there is no file)."""
    if path is None:
        return None
    raw = Path(path).read_bytes()
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return {"not_json_sha256": hashlib.sha256(raw).hexdigest()}


def _checkpoint_file(path_or_id: str, name: str) -> Path | None:
    """A checkpoint's file ``name`` in its directory, or for a hub id in the local cache; None when absent."""
    local = Path(path_or_id)
    if local.is_dir():
        path = local / name
        return path if path.is_file() else None
    from huggingface_hub import try_to_load_from_cache

    cached = try_to_load_from_cache(path_or_id, name)
    return Path(cached) if isinstance(cached, str) else None


def _state_dict_error(err: Exception) -> str:
    """torch's multi-line ``load_state_dict`` error as one line naming the tensors ('' for other errors)."""
    import re

    text = str(err)
    if "Error(s) in loading state_dict" not in text:
        return ""
    sizes = re.findall(
        r"size mismatch for ([\w.]+): copying a param with shape torch.Size\((\[[^\]]*\])\) from "
        r"checkpoint, the shape in current model is torch.Size\((\[[^\]]*\])\)",
        text,
    )
    parts = [f"tensor {name} has shape {theirs}, the policy's is {mine}" for name, theirs, mine in sizes[:3]]
    if len(sizes) > 3:
        parts.append(f"and {len(sizes) - 3} more of another shape")
    for kind in ("Missing key(s)", "Unexpected key(s)"):
        found = re.search(kind + r" in state_dict: (.*?)\.\s*$", text, re.M)
        if found:
            names = [n.strip().strip('"') for n in found.group(1).split(",")]
            parts.append(f"{kind.split()[0].lower()} tensors {_names(names, 3)}")
    detail = "; ".join(parts) or text.splitlines()[0]
    return f"its weights do not fit the policy its config.json describes ({detail}); restore the checkpoint's files"


def _first_line(err: Exception) -> str:
    text = f"{type(err).__name__}: {err}"
    return text.splitlines()[0]


def _hub_error(source: str, err: Exception) -> EEBenchError:
    text = f"{type(err).__name__}: {err}"
    offline = os.environ.get("HF_HUB_OFFLINE") in {"1", "true", "True"}
    hubby = any(
        w in text
        for w in (
            "offline",
            "Offline",
            "connect",
            "Connection",
            "resolve",
            "Repository",
            "404",
            "hf.co",
            "huggingface",
            "LocalEntryNotFound",
            "snapshot",
        )
    )
    if offline or hubby:
        return EEBenchError(
            f"cannot load {source!r}: the model hub is unreachable or offline and it is not in the local cache; "
            f"use a checkpoint directory or a preset ({', '.join(sorted(PRESETS))})"
        )
    return EEBenchError(f"cannot load policy {source!r}: {text.splitlines()[0]} "
                        f"(check the name, or use a checkpoint directory or a preset)")


class quiet_lerobot:
    """lerobot prints 'Reducing the number of VLM layers ...' on every build and logs warnings about
    the keys it loads (which ``check_weights_loaded`` turns into one error): keep stdout clean and
    drop lerobot's and transformers' records below ERROR (:func:`eebench.logs.quiet`; eebench's own
    records still pass)."""

    def __enter__(self):
        import contextlib
        import io

        from eebench.logs import quiet

        self._stack = contextlib.ExitStack()
        self._stack.enter_context(contextlib.redirect_stdout(io.StringIO()))
        self._stack.enter_context(quiet(("lerobot", "transformers")))
        return self

    def __exit__(self, *exc):
        return self._stack.__exit__(*exc)
