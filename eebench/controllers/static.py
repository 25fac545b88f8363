"""``static``: one budget for every chunk of every task (what ``eval --vad`` runs).

    >>> from eebench.controllers import parse_controller
    >>> parse_controller("static:8,8,10").budget_for("reach-v3", "Reach a goal position")
    Budget(V=8, A=8, D=10)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from eebench.budget import Budget
from eebench.controllers.base import PerTaskController, register_controller


@register_controller("static")
@dataclass(frozen=True)
class Static(PerTaskController):
    """Run ``vad`` for every chunk."""

    vad: Budget | None = None
    """The budget; default: the policy's full budget."""

    positional = "vad"

    def bind(self, policy, fit=None):
        return replace(self, vad=policy.budget(self.vad or policy.full_budget))

    def budget_for(self, task: str, instruction: str) -> Budget:
        if self.vad is None:
            raise RuntimeError("static controller used before bind(policy)")
        return self.vad
