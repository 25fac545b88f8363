"""pi0.5 adapter: the only module that knows what is pi0.5's own in lerobot's ``PI05Pytorch``.

Everything PaliGemma + Gemma expert is shared with pi0 (``eebench.policies.gemma.adapter``). pi0.5's
own: the prefix is images + language (the state is discretised into the prompt); the suffix is
the H noisy action tokens; the expert's RMSNorms are adaptive (``PiGemmaRMSNorm`` conditioned on
the time embedding ``adarms_cond``, with gated residuals), so ET_A and the final norm take that
same ``adarms_cond``.
"""

from __future__ import annotations

from eebench.policies.adapter import Prefix, register_adapter
from eebench.policies.gemma.adapter import GemmaFamilyAdapter
from eebench.policies.gemma.geometry import PAPER_EXITS


@register_adapter
class PI05Adapter(GemmaFamilyAdapter):
    family = "pi05"
    family_label = "pi0.5"
    paper_exit_fractions = tuple(d / 18 for d in PAPER_EXITS)  # the paper's pi0.5 rows: {6, 9, 12, 14, 16} of 18

    def denoise(self, prefix: Prefix, cache, x_t, timestep):
        return self.model.denoise_step(
            prefix_pad_masks=prefix.pad_masks, past_key_values=cache, x_t=x_t, timestep=timestep
        )

    def expert_condition(self, prefix: Prefix, x_t, timestep):
        """adaRMS: the expert's norms are conditioned on the time embedding (``embed_suffix``'s 4th output)."""
        return self.model.embed_suffix(x_t, timestep)[3]

    def suffix_layout(self) -> dict:
        # H action tokens; the time MLP (2 e x e) runs once per step on the time embedding and every
        # adaRMS norm has a dense (e -> 3e) on it: 2 per expert layer, 1 final.
        return {"state_tokens": 0, "adarms": True}
