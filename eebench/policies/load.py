"""Load a frozen lerobot policy by preset name, hub id, or local checkpoint directory.

    >>> from eebench.policies.load import load_policy
    >>> loaded = load_policy("smolvla-tiny")          # built locally, random weights
    >>> loaded.family, loaded.source
    ('smolvla', 'smolvla-tiny')

A hub id or a directory goes through lerobot's own ``from_pretrained`` and processor loading,
exactly as ``lerobot-eval`` does; offline with nothing cached this fails in one line.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eebench.errors import EEBenchError
from eebench.policies.presets import PRESETS, Preset, get_preset, local_vlm_dir

FAMILIES = {"smolvla": "smolvla", "pi05": "pi05"}  # lerobot policy type -> eebench adapter family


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
    meta: dict = field(default_factory=dict)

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


def _smolvla_config(preset: Preset, device: str):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    s = preset.vision.image_size
    inputs = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, preset.image_size, preset.image_size)) for cam in preset.cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(preset.state_dim,))
    return SmolVLAConfig(
        vlm_model_name=str(local_vlm_dir(preset)),
        load_vlm_weights=False,
        num_vlm_layers=preset.num_vlm_layers,
        expert_width_multiplier=preset.expert_width,
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(preset.action_dim,))},
        chunk_size=preset.chunk_size,
        n_action_steps=preset.n_action_steps,
        num_steps=preset.num_steps,
        resize_imgs_with_padding=(s, s),
        pad_language_to=preset.pad_language_to,
        tokenizer_max_length=preset.tokenizer_max_length,
        device=device,
        push_to_hub=False,
    )


def build_preset(preset: Preset | str, device: str = "cpu", meta: bool = False) -> LoadedPolicy:
    """Build a preset policy locally (random weights from ``preset.seed``).

    ``meta=True`` builds it on the meta device: no memory, no compute (for FLOP counting).
    """
    import torch

    preset = get_preset(preset) if isinstance(preset, str) else preset
    if preset.family == "smolvla":
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
        from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

        config = _smolvla_config(preset, device)
        policy_cls, make_processors = SmolVLAPolicy, make_smolvla_pre_post_processors
    elif preset.family == "pi05":
        from eebench.policies.pi05 import build_pi05_preset

        return build_pi05_preset(preset, device=device, meta=meta)
    else:
        raise EEBenchError(f"preset {preset.name!r} has unknown family {preset.family!r}")

    with _quiet_lerobot():
        if meta:
            with torch.device("meta"):
                policy = policy_cls(config)
        else:
            torch.manual_seed(preset.seed)
            policy = policy_cls(config).to(device)
    freeze(policy)
    pre, post = make_processors(config, dataset_stats=None)
    return LoadedPolicy(policy, pre, post, family=preset.family, source=preset.name, revision=preset.fingerprint(), preset=preset)


def load_policy(source: str, device: str = "cpu", meta: bool = False) -> LoadedPolicy:
    """Load by preset name, local checkpoint directory, or hub id (in that order)."""
    if source in PRESETS:
        return build_preset(source, device=device, meta=meta)
    path = Path(source).expanduser()
    if path.is_dir():
        return _load_pretrained(str(path), source, device)
    if "/" in source and not source.startswith((".", "/")) and source.count("/") == 1:
        return _load_pretrained(source, source, device)
    from eebench.errors import did_you_mean

    raise EEBenchError(
        f"unknown policy {source!r}{did_you_mean(source, PRESETS)}: not a preset, a checkpoint directory or a hub id "
        f"(owner/name); presets: {', '.join(sorted(PRESETS))}"
    )


def _load_pretrained(path_or_id: str, source: str, device: str) -> LoadedPolicy:
    """lerobot's own loading path: config, weights, and the saved pre/post-processors."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    try:
        config = PreTrainedConfig.from_pretrained(path_or_id)
    except Exception as err:  # hub errors come in many classes; classify by message
        raise _hub_error(source, err) from None
    if config.type not in FAMILIES:
        raise EEBenchError(f"policy {source!r} is a lerobot {config.type!r} policy; eebench supports: {', '.join(FAMILIES)}")
    config.device = device
    _fix_local_vlm_path(config, path_or_id)
    build, overrides = _family_loading(config.type, path_or_id)
    try:
        with _quiet_lerobot(), build:
            policy = get_policy_class(config.type).from_pretrained(path_or_id, config=config)
        pre, post = make_pre_post_processors(
            config, pretrained_path=path_or_id,
            preprocessor_overrides={"device_processor": {"device": device}, **overrides},
        )
    except EEBenchError:
        raise
    except Exception as err:
        raise _hub_error(source, err) from None
    freeze(policy)
    revision = _checkpoint_revision(path_or_id)
    return LoadedPolicy(policy.to(device), pre, post, family=FAMILIES[config.type], source=source, revision=revision)


def _family_loading(policy_type: str, path_or_id: str):
    """(context to build the policy in, processor overrides) for a family's checkpoints.

    SmolVLA: checkpoints saved by eebench carry their VLM directory as ``vlm/``.
    pi0.5: checkpoints saved by eebench carry their geometry (tiny presets are shrunk through
    lerobot's constructors) and a local tokenizer (lerobot's processor otherwise asks the hub for
    ``google/paligemma-3b-pt-224``).
    """
    import contextlib

    if policy_type == "pi05":
        from eebench.policies.pi05 import checkpoint_geometry, pretrained_overrides, shrunk_pi05

        return shrunk_pi05(checkpoint_geometry(path_or_id)), pretrained_overrides(path_or_id)
    local_vlm = Path(path_or_id) / "vlm"
    if policy_type == "smolvla" and local_vlm.is_dir():
        # the saved tokenizer step names the VLM directory it was trained with; use the copy inside
        return contextlib.nullcontext(), {"tokenizer_processor": {"tokenizer_name": str(local_vlm)}}
    return contextlib.nullcontext(), {}


def _fix_local_vlm_path(config, checkpoint: str) -> None:
    """Checkpoints made by eebench carry their VLM directory beside the weights as ``vlm/``."""
    local = Path(checkpoint) / "vlm"
    if getattr(config, "vlm_model_name", None) and local.is_dir():
        config.vlm_model_name = str(local)


def _checkpoint_revision(path_or_id: str) -> str | None:
    path = Path(path_or_id)
    weights = path / "model.safetensors"
    if weights.exists():
        h = hashlib.sha256()
        with weights.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return "sha256:" + h.hexdigest()[:16]
    return None


def _hub_error(source: str, err: Exception) -> EEBenchError:
    text = f"{type(err).__name__}: {err}"
    offline = os.environ.get("HF_HUB_OFFLINE") in {"1", "true", "True"}
    hubby = any(w in text for w in ("offline", "Offline", "connect", "Connection", "resolve", "Repository", "404", "hf.co", "huggingface", "LocalEntryNotFound", "snapshot"))
    if offline or hubby:
        return EEBenchError(
            f"cannot load {source!r}: the model hub is unreachable or offline and it is not in the local cache; "
            f"use a checkpoint directory or a preset ({', '.join(sorted(PRESETS))})"
        )
    return EEBenchError(f"cannot load policy {source!r}: {text.splitlines()[0]}")


class _quiet_lerobot:
    """lerobot prints 'Reducing the number of VLM layers ...' on every build; keep stdout clean."""

    def __enter__(self):
        import contextlib
        import io

        self._redirect = contextlib.redirect_stdout(io.StringIO())
        self._redirect.__enter__()
        return self

    def __exit__(self, *exc):
        return self._redirect.__exit__(*exc)
