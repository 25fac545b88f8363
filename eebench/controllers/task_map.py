"""``task-map``: each task's own budget from a budget map (what ``eebench best --out`` writes).

    $ eebench best metaworld --out results/budget_map.json
    $ eebench eval --tasks easy --controller task-map:results/budget_map.json

The map is chosen on stored episodes, so its success is in-sample unless it was chosen on other
seeds than those it is evaluated on. The spec records the map's content hash, not its path.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from pathlib import Path

from eebench.budget import Budget
from eebench.controllers.base import PerTaskController, register_controller
from eebench.errors import EEBenchError


@register_controller("task-map")
@dataclass(frozen=True)
class TaskMap(PerTaskController):
    """Run the map's budget for the task; a task the map lacks is an error before anything runs."""

    path: str = ""
    """The budget map JSON file."""
    budgets: dict = field(default_factory=dict, repr=False, compare=False)
    sha: str = field(default="", repr=False)

    positional = "path"

    def bind(self, policy, fit=None):
        from eebench.select import load_budget_map

        if not self.path:
            raise EEBenchError("task-map needs a budget map file: --controller task-map:results/budget_map.json")
        bmap = load_budget_map(self.path)
        sha = hashlib.sha256(Path(self.path).read_bytes()).hexdigest()[:12]
        return replace(self, budgets={t: policy.budget(b) for t, b in bmap.budgets.items()}, sha=sha)

    def identity(self):
        return {"map": self.sha}

    def params(self):
        return {"path": self.path, "map_sha256": self.sha, "budgets": {t: b.as_list() for t, b in self.budgets.items()}}

    def check_tasks(self, tasks: list[str]) -> None:
        missing = [t for t in tasks if t not in self.budgets]
        if missing:
            raise EEBenchError(f"budget map {self.path} has no budget for {', '.join(missing)}; "
                               "make one that covers them with `eebench best`")

    def budget_for(self, task: str, instruction: str) -> Budget:
        if task not in self.budgets:
            self.check_tasks([task])
        return self.budgets[task]
