"""Benchmark layouts of the Gemma-family presets (no torch import): cameras, state, action, prompt.

    >>> from eebench.policies.gemma.layouts import LIBERO, TINY
    >>> LIBERO["cameras"], LIBERO["extra"]["empty_cameras"]
    (('observation.images.image', 'observation.images.image2'), 1)
"""

from __future__ import annotations

from eebench.policies.gemma.geometry import PAPER_EXITS, REAL_PALIGEMMA, TINY_PALIGEMMA

# Test geometry with LIBERO's layout: 4 x 4 patches of 8 px (16 tokens per camera), 24-token prompt.
TINY = dict(
    cameras=("observation.images.image", "observation.images.image2"), state_dim=8, action_dim=7,
    vlm_exits=(2, 4), expert_exits=(2, 4), lang_tokens=16, image_size=32, chunk_size=10, n_action_steps=5,
    num_steps=10, tokenizer_max_length=24, pad_language_to="max_length", extra={"geometry": TINY_PALIGEMMA},
)

# LIBERO layout. lerobot's LIBERO env produces two cameras, observation.images.image (agentview)
# and .image2 (wrist); state 8-d, action 7-d. openpi's pi0 / pi0.5 bases have THREE image slots
# (base, left wrist, right wrist); the LIBERO fine-tunes keep the third one as an empty camera
# (lerobot's ``empty_cameras=1``: a -1 image, masked out, that still goes through SigLIP).
# So the prefix is 3 x 256 image tokens + 200 prompt tokens (padded to tokenizer_max_length). This
# is the layout whose FLOPs match the paper for pi0.5 (5000.2 profiler-convention GFLOPs per
# chunk, the same figure for LIBERO and Meta-World: both feed three image slots); with only 2
# slots a chunk is 3707 GFLOPs (complete count), far from it.
LIBERO = dict(
    cameras=("observation.images.image", "observation.images.image2"), state_dim=8, action_dim=7,
    vlm_exits=PAPER_EXITS, expert_exits=PAPER_EXITS, lang_tokens=200, image_size=224, chunk_size=50,
    n_action_steps=50, num_steps=10, tokenizer_max_length=200, pad_language_to="max_length",
    extra={"geometry": REAL_PALIGEMMA, "empty_cameras": 1},
)

# Meta-World layout (lerobot/metaworld_mt50): one camera observation.image, 4-d state and action;
# the other two of the three image slots are empty cameras (see LIBERO).
METAWORLD = dict(LIBERO, cameras=("observation.image",), state_dim=4, action_dim=4,
                 extra={"geometry": REAL_PALIGEMMA, "empty_cameras": 2})
