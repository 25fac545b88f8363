"""The episodes and profiles of one policy/exits/look, across run modes, for the ablations.

:func:`eebench.summary.load_scope` picks the policy, exits id and look (one-line errors when
the store holds several and none is chosen); here its episodes keep every run mode, since the
ablations compare modes, and the matching profile records come beside them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

    from eebench.analysis.commands import EvalContext
    from eebench.store import ResultsStore
    from eebench.summary import Scope


@dataclass(frozen=True)
class ModeScope:
    """A :class:`eebench.summary.Scope` across modes, its profiles and its eval conditions."""

    scope: Scope
    profiles: pd.DataFrame  # the policy's profile rows (plain-policy and this exits id), every mode
    context: EvalContext  # how to evaluate more episodes like these

    @property
    def episodes(self) -> pd.DataFrame:
        return self.scope.episodes

    @property
    def full(self) -> tuple[int, int, int]:
        return self.scope.full


def load_mode_scope(
    store: ResultsStore,
    benchmark: str,
    policy: str | None = None,
    exits_id: str | None = None,
    render: str | None = None,
    full=None,
    device: str | None = None,
) -> ModeScope:
    """Episodes of every mode for one benchmark/policy/exits/look, and the policy's profiles."""
    from eebench.analysis.commands import eval_context
    from eebench.store import NO_EXITS
    from eebench.summary import load_scope

    scope = load_scope(store, benchmark, policy, exits_id, render, full, mode=None)
    profiles = store.profiles(policy=scope.policy, device=device, mode=None)
    profiles = profiles[profiles["exits_id"].isin({scope.exits_id, NO_EXITS})]
    return ModeScope(scope, profiles, eval_context(store, scope))
