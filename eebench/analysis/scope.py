"""The episodes and profiles of one policy/exits/look, across run modes, for the ablations.

:func:`eebench.summary.load_scope` picks the policy, exits id, look and step limit from the
``exits`` episodes (one-line errors when the store holds several and none is chosen); the other
modes' episodes of that same scope join them, since the ablations compare modes, and the
policy's profile records of every mode come beside them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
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
    modes: tuple[str, ...] = ("exits", "truncate", "no-kv-synthesis"),
) -> ModeScope:
    """Episodes of ``modes`` for one benchmark/policy/exits/look/step limit, and the policy's profiles.

    The ``exits`` episodes fix the scope (policy, exits id, look, step limit, full budget); the
    other modes' episodes are those of the same scope.
    """
    import pandas as pd

    from eebench.analysis.commands import eval_context
    from eebench.store import NO_EXITS
    from eebench.summary import axis_of, load_scope

    base = load_scope(store, benchmark, policy, exits_id, render, full, mode="exits")
    frames = [base.episodes]
    for m in modes:
        if m == "exits":
            continue
        other = store.episodes(benchmark=benchmark, policy_id=base.policy_id, render=base.render, mode=m,
                               step_limit=base.step_limit)
        other = other[other["exits_id"].isin({base.exits_id, NO_EXITS})].copy()
        other["budget"] = list(zip(other["V"].astype(int), other["A"].astype(int), other["D"].astype(int)))
        other["axis"] = [axis_of(b, base.full) for b in other["budget"]]
        if len(other):  # (concatenating an empty frame would blur the column dtypes)
            frames.append(other)
    episodes = pd.concat(frames, ignore_index=True)
    scope = replace(base, episodes=episodes)
    profiles = store.profiles(policy_id=base.policy_id, device=device, mode=None)
    profiles = profiles[profiles["exits_id"].isin({base.exits_id, NO_EXITS})]
    return ModeScope(scope, profiles, eval_context(store, base))
