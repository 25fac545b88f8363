"""``consistency-exit``: go deeper in the action expert only when adjacent exits disagree (DeeR-like).

Rule, per chunk, with one noise draw shared by every run: run the expert to its shallowest exit
``exits[0]``, then the next, ... (default: every attached expert exit, then full depth) at
V = ``v`` and D = ``d``; stop at the first exit A whose actions lie within ``threshold`` (RMS
over the chunk, normalised action units) of the previous exit's, and execute A's actions;
otherwise execute the last (deepest) level.

Training-free (it needs the exits; distilled ones give meaningful agreement). Every run is paid
for, but a chunk's runs share their work (:mod:`eebench.policies.chunk`): the prefix and backbone
once, so stopping at the second exit costs the prefix and two denoising passes, below the full
budget. Thresholds from data, never from test episodes: ``eebench controllers calibrate``.

    >>> from eebench.controllers import parse_controller
    >>> parse_controller("consistency-exit:threshold=0.1,exits=2-4-8").params()["exits"]
    [2, 4, 8]
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eebench.budget import Budget
from eebench.controllers.base import AgreementLadder, register_controller


@register_controller("consistency-exit")
@dataclass(frozen=True)
class ConsistencyExit(AgreementLadder):
    """Expert exit depth per chunk from the agreement of adjacent exits."""

    threshold: float = 0.05
    """Largest RMS difference (normalised action units) of two adjacent exits' actions that counts as agreement."""
    exits: tuple[int, ...] | None = None
    """The ladder of expert depths A, increasing (spec: ``2-4-8``); default: the attached exits, then full depth."""
    v: int | None = None
    """VLM exit depth of every run; default: full depth."""
    d: int | None = None
    """Denoising steps of every run; default: the policy's own."""
    target: float | None = None
    """The mean cost per chunk, as a fraction of the full budget's, ``threshold`` was calibrated for
    (``eebench controllers calibrate``); None: set by hand."""
    dataset: str | None = None
    """The identity of the frames ``threshold`` was calibrated on (name@hash/frames)."""

    def resolve(self, policy):
        full = policy.full_budget
        exits = self.exits or tuple(sorted(set(policy.expert_exits) | {full.A}))
        return replace(self, exits=exits, v=self.v or full.V, d=self.d or full.D)

    def ladder(self):
        return [Budget(self.v, a, self.d) for a in self.exits]
