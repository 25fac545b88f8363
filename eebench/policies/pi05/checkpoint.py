"""pi0.5 checkpoint directories: lerobot's files plus the geometry and the local tokenizer
(``eebench.policies.gemma.checkpoint``)."""

from __future__ import annotations

from eebench.policies.gemma import checkpoint as gemma

save_checkpoint = gemma.save_checkpoint
BEHAVIOUR_FILES = gemma.BEHAVIOUR_FILES


def loading(path_or_id: str, config):
    """(context to build the policy in, processor overrides) for a pi0.5 checkpoint."""
    return gemma.loading("pi05", path_or_id)
