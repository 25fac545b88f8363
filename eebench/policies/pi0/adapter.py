"""pi0 adapter: the only module that knows what is pi0's own in lerobot's ``PI0Pytorch``.

Everything PaliGemma + Gemma expert is shared with pi0.5 (``eebench.policies.gemma.adapter``).
pi0's own: the suffix is [state token (``state_proj``); H action tokens], the time fused into the
action tokens by ``action_time_mlp`` (no adaRMS: the expert's norms are plain, ``adarms_cond`` is
None), so ``denoise_step`` takes the state; ET_A runs causally over all H + 1 suffix tokens and the
action head reads the last H.
"""

from __future__ import annotations

from eebench.policies.adapter import Prefix, register_adapter
from eebench.policies.gemma.adapter import GemmaFamilyAdapter
from eebench.policies.gemma.geometry import PAPER_EXITS


@register_adapter
class PI0Adapter(GemmaFamilyAdapter):
    family = "pi0"
    family_label = "pi0"
    # The paper trains no pi0 exits; pi0 has pi0.5's backbone and expert (PaliGemma gemma_2b +
    # gemma_300m, 18 layers each), so its paper sweeps place exits where pi0.5's are.
    paper_exit_fractions = tuple(d / 18 for d in PAPER_EXITS)

    def batch_prefix(self, batch: dict, state=None) -> Prefix:
        return super().batch_prefix(batch, state=self.policy.prepare_state(batch))

    def denoise(self, prefix: Prefix, cache, x_t, timestep):
        return self.model.denoise_step(
            state=prefix.state, prefix_pad_masks=prefix.pad_masks, past_key_values=cache, x_t=x_t, timestep=timestep,
        )

    def suffix_layout(self) -> dict:
        return {"state_tokens": 1, "adarms": False}
