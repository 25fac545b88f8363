"""pi0.5 checkpoint directories: lerobot's files plus the geometry and the local tokenizer
(see ``eebench.policies.gemma.checkpoint``)."""

from __future__ import annotations

from eebench.policies.gemma.checkpoint import save_checkpoint  # noqa: F401  (this family's writer)


def loading(path_or_id: str, config):
    """(context to build the policy in, processor overrides) for a pi0.5 checkpoint."""
    from lerobot.policies.pi05 import modeling_pi05

    from eebench.policies.gemma.checkpoint import loading as gemma_loading

    return gemma_loading(modeling_pi05, path_or_id)
