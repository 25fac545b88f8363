"""``adaptive-steps``: fewer Euler steps when successive velocity predictions agree (ProbeFlow-like).

Rule, per chunk, with one noise draw x_1 shared by every run: integrate with D = ``steps[0]``,
then ``steps[1]``, ... (default 1, 2, then the policy's full D) at V = ``v``, A = ``a``; stop at
the first D whose actions a_D lie within ``threshold`` (RMS over the chunk, normalised action
units) of the previous level's, and execute a_D; otherwise execute the last level. For the
first pair this is exactly a test on the velocity field: a_1 = x_1 - v(x_1, 1) and
a_2 = x_1 - v(x_1, 1)/2 - v(x_1/2, 1/2)/2 give a_1 - a_2 = (v(x_1/2, 1/2) - v(x_1, 1))/2, so the
chunk is integrated in 2 steps when the velocity predicted at t = 1 and at t = 1/2 differ by at
most 2 x ``threshold`` (RMS) -- a nearly straight flow, as ProbeFlow's look-ahead test.

Training-free. Every run is paid for: a chunk accepted at D = 2 costs the D = 1 and D = 2 runs
(each with its own prefix pass, since runs are composed through the public API).

    >>> from eebench.controllers import parse_controller
    >>> parse_controller("adaptive-steps:threshold=0.02,steps=1-3-10").spec
    'adaptive-steps:threshold=0.02,steps=1-3-10'
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eebench.budget import Budget
from eebench.controllers.base import AgreementLadder, register_controller


@register_controller("adaptive-steps")
@dataclass(frozen=True)
class AdaptiveSteps(AgreementLadder):
    """Denoising steps per chunk from the agreement of successive integrations."""

    threshold: float = 0.05
    """Largest RMS difference (normalised action units) of two successive levels' actions that counts as agreement."""
    steps: tuple[int, ...] | None = None
    """The ladder of step counts, increasing (spec: ``1-2-10``); default 1, 2 and the policy's full D."""
    v: int | None = None
    """VLM exit depth of every run; default: full depth."""
    a: int | None = None
    """Expert exit depth of every run; default: full depth."""

    def resolve(self, policy):
        full = policy.full_budget
        return replace(self, steps=self.steps or tuple(sorted({1, 2, full.D})), v=self.v or full.V, a=self.a or full.A)

    def ladder(self):
        return [Budget(self.v, self.a, d) for d in self.steps]
