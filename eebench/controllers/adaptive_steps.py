"""``adaptive-steps``: fewer Euler steps when the flow is straight (ProbeFlow-like), two rules.

Both rules run at V = ``v``, A = ``a`` with one noise draw x_1 shared by every run, and a chunk's
runs share their work (:mod:`eebench.policies.chunk`: the prefix once, the first velocity
v(x_1, 1) once for every D), so a chunk accepted at D = 2 costs what the static (V, A, 2) budget costs.

``rule=agreement`` (default): integrate with D = ``steps[0]``, then ``steps[1]``, ... (default 1, 2,
then the policy's full D); stop at the first D whose actions a_D lie within ``threshold`` (RMS over
the chunk, normalised action units) of the previous level's, and execute a_D; otherwise execute
the last level.

``rule=look-ahead`` (ProbeFlow's decision from a look-ahead velocity): evaluate the velocity at
t = 1 and at the look-ahead point t = 1/2 (one Euler half-step on), v_h = v(x_1 - v_1/2, 1/2).
These are exactly the two evaluations of the D = 2 integration, and a_1 - a_2 = (v_h - v_1)/2,
so e = RMS(a_1 - a_2) is half the RMS difference of the two velocities. Euler's error falls as
1/D, and e estimates err(1) - err(2) = err(1)/2, so a D-step chunk is off by about 2e/D: the rule
executes the smallest D of ``steps`` with 2e/D <= ``threshold`` (the largest if none), reusing
v_1 (and, at D = 1 or 2, the whole run). A straight flow (v_h = v_1) is integrated in one step.
It pays the look-ahead (2 velocity evaluations) on every chunk and walks no ladder.

Training-free; thresholds from data, never from test episodes: ``eebench controllers calibrate``.

    >>> from eebench.controllers import parse_controller
    >>> parse_controller("adaptive-steps:threshold=0.02,steps=1-3-10").spec
    'adaptive-steps:threshold=0.02,steps=1-3-10'
    >>> parse_controller("adaptive-steps:rule=look-ahead").spec
    'adaptive-steps:threshold=0.05,rule=look-ahead'
    >>> look_ahead_steps(0.03, 0.05, (1, 2, 3, 5, 10))   # 2e/D <= t: D >= 1.2
    2
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eebench.budget import Budget
from eebench.controllers.base import AgreementLadder, first_agreement, register_controller, rms_difference


def look_ahead_steps(e: float, threshold: float, steps) -> int:
    """The smallest D of ``steps`` whose estimated Euler error 2e/D is at most ``threshold`` (else the largest)."""
    for d in sorted(steps):
        if 2 * e <= threshold * d:
            return d
    return max(steps)


@register_controller("adaptive-steps")
@dataclass(frozen=True)
class AdaptiveSteps(AgreementLadder):
    """Denoising steps per chunk from the agreement of successive integrations, or a look-ahead."""

    rules = ("agreement", "look-ahead")

    threshold: float = 0.05
    """Largest RMS difference (normalised action units) of two successive levels' actions that counts as agreement."""
    steps: tuple[int, ...] | None = None
    """The ladder of step counts, increasing (spec: ``1-2-10``); default 1, 2 and the policy's full D."""
    v: int | None = None
    """VLM exit depth of every run; default: full depth."""
    a: int | None = None
    """Expert exit depth of every run; default: full depth."""
    rule: str = "agreement"
    """``agreement`` (walk the ladder until two levels agree) or ``look-ahead`` (choose D from the
    velocities at t = 1 and t = 1/2); see the module docstring."""
    target: float | None = None
    """The mean cost per chunk, as a fraction of the full budget's, ``threshold`` was calibrated for
    (``eebench controllers calibrate``); None: set by hand."""
    dataset: str | None = None
    """The identity of the frames ``threshold`` was calibrated on (name@hash/frames)."""

    def resolve(self, policy):
        full = policy.full_budget
        steps = self.steps or tuple(sorted({1, 2, full.D}))
        return replace(self, steps=steps, v=self.v or full.V, a=self.a or full.A)

    def ladder(self):
        if self.rule == "look-ahead":  # the look-ahead's two runs come first
            return [Budget(self.v, self.a, d) for d in sorted({1, 2} | set(self.steps))]
        return [Budget(self.v, self.a, d) for d in self.steps]

    def act(self, ctx, run):
        if self.rule == "agreement":
            return first_agreement(run, self.ladder(), self.threshold)
        e = rms_difference(run(Budget(self.v, self.a, 1)), run(Budget(self.v, self.a, 2)))
        budget = Budget(self.v, self.a, look_ahead_steps(e, self.threshold, self.steps))
        return run(budget), budget

