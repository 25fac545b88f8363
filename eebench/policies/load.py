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
    revision = _file_revision(weights)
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
    h = hashlib.sha256()
    with weights.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()[:16]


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
