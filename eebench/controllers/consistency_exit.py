"""``consistency-exit``: go deeper in the action expert only when adjacent exits disagree (DeeR-like).

Both rules run at V = ``v`` and D = ``d`` with one noise draw shared by every run, over the
ladder ``exits`` (default: every attached expert exit, then full depth), and a chunk's runs share
their work (:mod:`eebench.policies.chunk`: the prefix and backbone once, the first velocity once
per A).

``rule=agreement`` (default, DeeR's comparison of adjacent exits' outputs): integrate at the
shallowest exit ``exits[0]``, then the next, ...; stop at the first exit A whose actions lie
within ``threshold`` (RMS over the chunk, normalised action units) of the previous exit's, and
execute A's actions; otherwise execute the last (deepest) level. Stopping at the second exit
costs the prefix once and two whole denoising passes.

``rule=probe``: the same walk on one-step probes (D = 1: the chunk x_1 - v_A(x_1, 1) each exit
predicts from the first velocity, one expert evaluation per exit), then integrate with D steps at
the chosen exit, reusing its first velocity. Stopping at the second exit costs the prefix, one
evaluation at the first exit and a D-step pass at the second: well below the full budget.

Training-free (it needs the exits; distilled ones give meaningful agreement). Thresholds from
data, never from test episodes: ``eebench controllers calibrate``.

    >>> from eebench.controllers import parse_controller
    >>> parse_controller("consistency-exit:threshold=0.1,exits=2-4-8").params()["exits"]
    [2, 4, 8]
    >>> parse_controller("consistency-exit:rule=probe").spec
    'consistency-exit:threshold=0.05,rule=probe'
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eebench.budget import Budget
from eebench.controllers.base import AgreementLadder, first_agreement, register_controller


@register_controller("consistency-exit")
@dataclass(frozen=True)
class ConsistencyExit(AgreementLadder):
    """Expert exit depth per chunk from the agreement of adjacent exits (or of their one-step probes)."""

    rules = ("agreement", "probe")

    threshold: float = 0.05
    """Largest RMS difference (normalised action units) of two adjacent exits' actions that counts as agreement."""
    exits: tuple[int, ...] | None = None
    """The ladder of expert depths A, increasing (spec: ``2-4-8``); default: the attached exits, then full depth."""
    v: int | None = None
    """VLM exit depth of every run; default: full depth."""
    d: int | None = None
    """Denoising steps of every run; default: the policy's own."""
    rule: str = "agreement"
    """``agreement`` (adjacent exits' whole integrations agree) or ``probe`` (their one-step
    probes agree, then one integration at the chosen exit); see the module docstring."""
    target: float | None = None
    """As adaptive-steps': the target cost ``threshold`` was calibrated for (None: set by hand)."""
    dataset: str | None = None
    """As adaptive-steps': the frames it was calibrated on."""

    def resolve(self, policy):
        full = policy.full_budget
        exits = self.exits or tuple(sorted(set(policy.expert_exits) | {full.A}))
        return replace(self, exits=exits, v=self.v or full.V, d=self.d or full.D)

    def ladder(self):
        return [Budget(self.v, a, 1 if self.rule == "probe" else self.d) for a in self.exits]

    def budgets(self):
        if self.rule == "probe":  # the probes, then an integration at any exit
            return self.ladder() + [Budget(self.v, a, self.d) for a in self.exits if self.d > 1]
        return self.ladder()

    def act(self, ctx, run):
        if self.rule == "agreement":
            return first_agreement(run, self.ladder(), self.threshold)
        _, probe = first_agreement(run, self.ladder(), self.threshold)
        budget = Budget(self.v, probe.A, self.d)
        return run(budget), budget
