"""What a report reads from the store: the scope options, and the episodes and profiles of one
policy/exits/look across run modes, for the ablations.

:class:`ScopeOptions` is the store scope a report command was given (``--policy``, ``--exits``,
``--render``, ``--device``, ``--flops``, ``--full``, ``--mode``, ``--step-limit``, ``--results``),
passed whole to summaries, analyses and plots.

:func:`eebench.summary.load_scope` picks the policy, exits id, look and step limit from the
``exits`` episodes (one-line errors when the store holds several and none is chosen); the other
modes' episodes of that same scope join them, since the ablations compare modes, and the
policy's profile records of every mode come beside them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from eebench.mode import DEFAULT_MODE

if TYPE_CHECKING:
    import pandas as pd

    from eebench.analysis.commands import EvalContext
    from eebench.store import ResultsStore
    from eebench.summary import Scope


@dataclass(frozen=True)
class ScopeOptions:
    """The store-scope options of a report, as plain values (an option a command does not offer keeps its default)."""

    policy: str | None = None
    """--policy: only this policy; None: the store's only one."""
    exits: str | None = None
    """--exits: only this exits id; None: the policy's only one."""
    render: str | None = None
    """--render: only episodes of this look (faithful, fast, or a stored label such as fast@64)."""
    device: str | None = None
    """--device: only profile records of this device; None: any."""
    flops: str = "profiler"
    """--flops: which FLOP count, profiler (the paper's convention) or full."""
    full: str | None = None
    """--full: the full budget as typed, V,A,D; None: the largest V, A and D seen."""
    mode: str = DEFAULT_MODE
    """--mode: only rows of this run mode."""
    step_limit: int | None = None
    """--step-limit: only episodes of this step limit; None: the largest."""
    results: str | None = None
    """--results: the results store; None: results/eebench.sqlite."""

    @property
    def full_budget(self):
        """``--full`` parsed (an ``eebench.budget.Budget``), or None when it was not given."""
        from eebench.budget import Budget

        return Budget.parse(self.full) if self.full else None

    def load(self, store: ResultsStore, benchmark: str, mode: str | None = None) -> Scope:
        """The scope these options choose in ``store`` (:func:`eebench.summary.load_scope`), in ``mode`` or theirs."""
        from eebench.summary import load_scope

        return load_scope(store, benchmark, self.policy, self.exits, self.render, self.full_budget,
                          mode=mode or self.mode, step_limit=self.step_limit)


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
    options: ScopeOptions = ScopeOptions(),
    modes: tuple[str, ...] = ("exits", "truncate", "no-kv-synthesis"),
) -> ModeScope:
    """Episodes of ``modes`` for one benchmark/policy/exits/look/step limit, and the policy's profiles.

    The ``exits`` episodes fix the scope (policy, exits id, look, step limit, full budget); the
    other modes' episodes are those of the same scope.
    """
    import pandas as pd

    from eebench.analysis.commands import eval_context
    from eebench.store import NO_EXITS
    from eebench.summary import axis_of, counted_once

    base = options.load(store, benchmark, mode="exits")
    frames = [base.episodes]
    for m in modes:
        if m == "exits":
            continue
        other = store.episodes(benchmark=benchmark, policy_id=base.policy_id, render=base.render, mode=m,
                               step_limit=base.step_limit)
        other = counted_once(other[other["exits_id"].isin({base.exits_id, NO_EXITS})], base.exits_id).copy()
        other["budget"] = list(zip(other["V"].astype(int), other["A"].astype(int), other["D"].astype(int)))
        other["axis"] = [axis_of(b, base.full) for b in other["budget"]]
        if len(other):  # (concatenating an empty frame would blur the column dtypes)
            frames.append(other)
    episodes = pd.concat(frames, ignore_index=True)
    scope = replace(base, episodes=episodes)
    profiles = store.profiles(policy_id=base.policy_id, device=options.device, mode=None)
    profiles = profiles[profiles["exits_id"].isin({base.exits_id, NO_EXITS})]
    return ModeScope(scope, profiles, eval_context(store, base))
