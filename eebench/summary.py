"""Success rates with Wilson intervals, costs per budget and the "full budget" rule, from the store.

Everything the ``results``, ``pareto``, ``heatmap`` and ``best`` commands show is computed here
from store query frames, so the four agree on what a budget's success and cost are.

    >>> lo, hi = wilson_interval(5, 10)
    >>> round(lo, 4), round(hi, 4)
    (0.2366, 0.7634)
    >>> wilson_interval(0, 0)
    (nan, nan)
    >>> axis_of((8, 16, 10), (16, 16, 10)), axis_of((8, 8, 10), (16, 16, 10)), axis_of((16, 16, 10), (16, 16, 10))
    ('V', 'joint', 'full')

Rules, chosen once here:

* **Scope.** Plots and selection look at one run mode (default ``exits``; a mode's rows never
  mix with another's), one policy, one exits id and one render at a time. A policy is its
  weights (``policy_id``): rows of one checkpoint typed as a relative and as an absolute path
  are one policy, and ``--policy`` accepts any spelling, an existing path to it, or the id; a
  name that several weights were evaluated under (retrained in place) picks the newest, with a
  note; the plain policy's
  rows (exits id ``none``) join any exits id, since full-depth budgets use no exit. An episode
  is counted once per (policy weights, task, budget, mode, seed, look, step limit): when the same
  one is stored under the plain policy and under the chosen exits id, the exits id's row is kept
  (:func:`counted_once`). When the
  store holds several and none is chosen, the error lists them. Episodes cut at different step
  limits are never pooled: the scope takes the largest limit present (the benchmark's own,
  when any episode ran to it) unless one is chosen.
* **Full budget.** ``(max V, max A, max D)`` over the scope's episodes, unless given: the
  policy's full depths and its default step count are the largest values anyone evaluates.
* **Axis.** A budget that differs from full in V only lies on the V curve (likewise A, D); one
  that differs in two or more is *joint*.
* **Success of a budget over a benchmark** pools all its episodes (k successes of n); with the
  same episodes per task this equals the mean over tasks.
* **Cost.** From ``profile_records`` matched on (policy_id, exits id, mode, V, A, D), optionally on one
  device; when several rows match, the newest. Latency is the profile's median, falling back to
  the median of the episodes' per-chunk latency; FLOPs are the profiler convention (the
  paper's), or the complete count with ``flops="full"``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from eebench.budget import Budget
from eebench.errors import EEBenchError, unknown
from eebench.mode import DEFAULT_MODE
from eebench.stats import Z95, wilson_interval  # noqa: F401 (the summary's interval, used from here)

if TYPE_CHECKING:
    import pandas as pd

    from eebench.store import ResultsStore

log = logging.getLogger(__name__)

BUDGET_COLS = ["V", "A", "D"]


def axis_of(budget: tuple[int, int, int] | Budget, full: tuple[int, int, int] | Budget) -> str:
    """``"full"``, ``"V"``, ``"A"``, ``"D"`` (one axis changed) or ``"joint"``."""
    b = tuple(budget.as_list()) if isinstance(budget, Budget) else tuple(budget)
    f = tuple(full.as_list()) if isinstance(full, Budget) else tuple(full)
    changed = [name for name, x, y in zip("VAD", b, f) if x != y]
    if not changed:
        return "full"
    return changed[0] if len(changed) == 1 else "joint"


def budget_label(budget: tuple[int, int, int], full: tuple[int, int, int]) -> str:
    """Row label in the paper's style: ``Full``, ``VLM8``, ``AE4``, ``D2`` or ``(8,8,3)``."""
    axis = axis_of(budget, full)
    V, A, D = budget
    return {"full": "Full", "V": f"VLM{V}", "A": f"AE{A}", "D": f"D{D}"}.get(axis, f"({V},{A},{D})")


def group_order(benchmark: str, groups: list[str]) -> list[str]:
    """Groups in the benchmark registry's order (Meta-World by difficulty, LIBERO by suite), others alphabetically.

        >>> group_order("metaworld", ["hard", "zzz", "easy"])
        ['easy', 'hard', 'zzz']
    """
    from eebench.envs.registry import BENCHMARKS, benchmark_spec

    known = list(benchmark_spec(benchmark).groups()) if benchmark in BENCHMARKS else []
    return [g for g in known if g in groups] + sorted(g for g in groups if g not in known)


@dataclass(frozen=True)
class Scope:
    """The slice of the store one plot or selection is about."""

    benchmark: str
    policy: str
    exits_id: str
    render: str
    full: tuple[int, int, int]
    episodes: pd.DataFrame  # the scope's episode rows
    mode: str = DEFAULT_MODE
    step_limit: int | None = None  # the step limit of the scope's episodes
    policy_id: str = ""  # the weights' identity; ``policy`` is how the store's rows name them

    @property
    def full_budget(self) -> Budget:
        return Budget(*self.full)


def _choose(kind: str, wanted: str | None, present: list[str], option: str) -> str:
    if wanted is not None:
        if wanted not in present:
            raise unknown(kind, wanted, present)
        return wanted
    if len(present) > 1:
        raise EEBenchError(f"the store holds several {kind}s here ({', '.join(present)}); choose one with {option}")
    return present[0]


def load_scope(
    store: ResultsStore,
    benchmark: str,
    policy: str | None = None,
    exits_id: str | None = None,
    render: str | None = None,
    full: Budget | None = None,
    mode: str = DEFAULT_MODE,
    step_limit: int | None = None,
) -> Scope:
    """The episodes of one benchmark/mode/policy/exits/render/step limit, with the full budget; one-line errors
    otherwise."""
    from eebench.store import NO_EXITS

    if not store.benchmarks():
        raise EEBenchError(
            f"no episodes in results store {store.path}: run `eebench eval` or `eebench results import` first"
        )
    known = store.benchmarks(mode=mode)
    if benchmark not in known:
        others = [m for m in store.modes() if m != mode and benchmark in store.benchmarks(mode=m)]
        if others:
            raise EEBenchError(f"no {mode} episodes of {benchmark} in {store.path} (it has {', '.join(others)}): "
                               f"choose --mode {others[0]}, or run `eebench eval --mode {mode}`")
        raise unknown("benchmark", benchmark, store.benchmarks())
    df = store.episodes(benchmark=benchmark, mode=mode)
    if df.empty and not store.episodes(benchmark=benchmark, mode=mode, execution=None).empty:
        raise EEBenchError(f"no sync episodes of {benchmark} in {store.path}, only async/rtc ones (reports read sync "
                           "episodes, the realtime report pairs against them): run `eebench eval` with the default "
                           "--execution sync first")
    policy_id, policy = _choose_policy(df, policy)
    df = df[df["policy_id"] == policy_id]
    exit_ids = sorted(set(df["exits_id"]) - {NO_EXITS}) or [NO_EXITS]
    if exits_id is not None and exits_id == NO_EXITS:
        chosen = NO_EXITS
    else:
        chosen = _choose("exits id", exits_id, exit_ids, "--exits")
    df = counted_once(df[df["exits_id"].isin({chosen, NO_EXITS})], chosen)
    looks = sorted(df["render"].unique())
    if render is not None and "@" not in render:  # eval's --render values (fast, faithful) name the look alone
        same = [label for label in looks if label.split("@")[0] == render]
        if len(same) > 1:
            raise EEBenchError(f"the store holds the {render} look at several sizes ({', '.join(same)}); "
                               f"choose one with --render {same[0]}")
        render = same[0] if same else render
    render = _choose("render", render, looks, "--render")
    df = df[df["render"] == render]
    limits = sorted(int(x) for x in df["step_limit"].unique())
    if step_limit is None:
        step_limit = limits[-1]
    elif step_limit not in limits:
        raise EEBenchError(
            f"no episodes with step limit {step_limit} here; the store has {', '.join(map(str, limits))}: "
            "give one of them with --step-limit, or leave --step-limit out"
        )
    df = df[df["step_limit"] == step_limit].copy()
    if full is None:
        full_t = (int(df["V"].max()), int(df["A"].max()), int(df["D"].max()))
    else:
        full_t = tuple(full.as_list())
    df["budget"] = list(zip(df["V"].astype(int), df["A"].astype(int), df["D"].astype(int)))
    if full_t not in set(df["budget"]):  # a reference budget with no episodes compares nothing
        stored = ", ".join("({},{},{})".format(*b) for b in sorted(set(df["budget"]), reverse=True))
        raise EEBenchError(f"--full ({full_t[0]},{full_t[1]},{full_t[2]}): no episodes at this budget here; "
                           f"the store holds {stored} (give one of them, or leave --full out)")
    df["axis"] = [axis_of(b, full_t) for b in df["budget"]]
    return Scope(benchmark, policy, chosen, render, full_t, df, mode, step_limit, policy_id)


EPISODE_KEY = ["policy_id", "task", "V", "A", "D", "mode", "seed", "render", "step_limit"]


def counted_once(episodes: pd.DataFrame, exits_id: str, also: list[str] = ()) -> pd.DataFrame:
    """``episodes`` with each (policy weights, task, budget, mode, seed, look, step limit) once: a row
    stored under ``exits_id`` wins over the same episode stored under the plain policy (``none``);
    ``also``: further key columns (a controller's spec).

        >>> import pandas as pd
        >>> ep = pd.DataFrame({"policy_id": ["p"] * 3, "task": ["t"] * 3, "V": [16] * 3, "A": [16] * 3, "D": [10] * 3,
        ...                    "mode": ["exits"] * 3, "seed": [0, 0, 1], "render": ["fast@64"] * 3,
        ...                    "step_limit": [5] * 3,
        ...                    "exits_id": ["none", "e1", "none"], "id": [1, 2, 3]})
        >>> counted_once(ep, "e1")[["seed", "exits_id"]].values.tolist()
        [[0, 'e1'], [1, 'none']]
    """
    if episodes.empty:
        return episodes
    own = (episodes["exits_id"] == exits_id).astype(int)
    keep = episodes.assign(_own=own).sort_values(["_own", "id"], ascending=[False, True], kind="stable")
    keep = keep.drop_duplicates([*EPISODE_KEY, *also], keep="first").drop(columns="_own")
    return episodes[episodes.index.isin(keep.index)]


def _choose_policy(df: pd.DataFrame, wanted: str | None) -> tuple[str, str]:
    """``(policy_id, name)`` of the policy ``wanted`` names among the episodes ``df``.

    One policy is one ``policy_id``; its name is the spelling most of its rows carry. ``wanted``
    matches an id, any spelling, or an existing path that resolves to a spelling's path.
    """
    from pathlib import Path

    spellings = {pid: g["policy"].value_counts() for pid, g in df.groupby("policy_id", sort=True)}
    name = {pid: counts.index[0] for pid, counts in spellings.items()}
    newest = df.groupby("policy_id")["id"].max()
    shown = sorted({n if list(name.values()).count(n) == 1 else f"{n} ({pid})" for pid, n in name.items()})
    if wanted is None:
        if len(name) > 1:
            raise EEBenchError(f"the store holds several policies here ({', '.join(shown)}); choose one with --policy")
        [pid] = name
        return pid, name[pid]
    def existing(text: str) -> Path | None:
        """The resolved path ``text`` names, if it exists (``~user`` of no such user: none)."""
        try:
            path = Path(text).expanduser()
            return path.resolve() if path.exists() else None
        except (RuntimeError, OSError):
            return None

    target = existing(wanted)

    def named(pid: str) -> bool:  # does wanted name this policy?
        typed = list(spellings[pid].index)
        return wanted == pid or wanted in typed or (target is not None and target in map(existing, typed))

    matches = [pid for pid in name if named(pid)]
    if not matches:
        raise unknown("policy", wanted, sorted(set(name.values())))
    pid = max(matches, key=lambda p: newest[p])
    if len(matches) > 1:
        log.info("%s names %d different weights in the store (%s); using the newest, %s: pass --policy %s for another",
                 wanted, len(matches), ", ".join(matches), pid, matches[0] if matches[0] != pid else matches[1])
    return pid, name[pid]


def rate_table(episodes: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """Success counts, rate and 95% Wilson bounds per ``by`` key, plus median per-chunk latency."""
    import pandas as pd

    if episodes.empty:
        return pd.DataFrame(columns=[*by, "n", "successes", "rate", "ci_low", "ci_high", "episode_latency_ms"])
    import warnings

    g = episodes.groupby(by, sort=True, dropna=False)
    with warnings.catch_warnings():
        # budgets whose episodes recorded no latency: a NaN median is the right answer, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        out = g.agg(n=("success", "size"), successes=("success", "sum"), episode_latency_ms=("latency_ms", "median"))
        out = out.reset_index()
    out["successes"] = out["successes"].astype(int)
    out["rate"] = out["successes"] / out["n"]
    bounds = [wilson_interval(k, n) for k, n in zip(out["successes"], out["n"])]
    out["ci_low"] = [b[0] for b in bounds]
    out["ci_high"] = [b[1] for b in bounds]
    return out[[*by, "n", "successes", "rate", "ci_low", "ci_high", "episode_latency_ms"]]


def cost_table(store: ResultsStore, scope: Scope, device: str | None = None, flops: str = "profiler") -> pd.DataFrame:
    """Per budget (V, A, D): ``latency_ms`` and ``gflops`` from the newest profile row of the scope's policy, exits
    and mode."""
    import pandas as pd

    from eebench.store import GFLOPS_COLUMNS, NO_EXITS

    if flops not in GFLOPS_COLUMNS:
        raise EEBenchError(f"--flops must be one of {', '.join(GFLOPS_COLUMNS)}, not {flops!r}")
    exits_id = scope.exits_id
    if device is not None:
        devices = sorted(set(store.profiles(policy_id=scope.policy_id, mode=scope.mode)["device"]))
        if device not in devices:
            fix = (f"the store has {', '.join(devices)}: choose one, or leave --device out" if devices
                   else f"the store has none: run `eebench profile --policy {scope.policy}`, or leave --device out")
            raise EEBenchError(f"--device {device}: no profile records of this device for {scope.policy} ({fix})")
    prof = store.profiles(policy_id=scope.policy_id, device=device, mode=scope.mode)
    prof = prof[prof["exits_id"].isin({exits_id, NO_EXITS})]
    if prof.empty:
        return pd.DataFrame(columns=[*BUDGET_COLS, "latency_ms", "gflops", "device"])
    # Rows of the chosen exits id win over plain-policy rows for the same budget, then newest wins.
    prof = prof.assign(_own=(prof["exits_id"] == exits_id).astype(int)).sort_values(["_own", "id"])
    prof = prof.groupby(BUDGET_COLS, as_index=False).last()
    if flops == "fvcore":  # never filled in from another convention: fvcore's is half of theirs for a matmul
        missing = prof[prof["gflops_fvcore"].isna()]
        if len(missing):
            budgets = ", ".join(f"({r.V},{r.A},{r.D})" for r in missing.itertuples())
            raise EEBenchError(f"--flops fvcore: the profiles of {budgets} have no fvcore count (profiled before "
                               f"it was counted); run `eebench profile --policy {scope.policy}` for them again, "
                               "or choose --flops profiler")
        gflops = prof["gflops_fvcore"]
    else:
        primary, fallback = (
            ("gflops_profiler", "gflops_full") if flops == "profiler" else ("gflops_full", "gflops_profiler")
        )
        gflops = prof[primary].where(prof[primary].notna(), prof[fallback])
    return pd.DataFrame(
        {
            "V": prof["V"].astype(int),
            "A": prof["A"].astype(int),
            "D": prof["D"].astype(int),
            "latency_ms": prof["latency_median_ms"].astype(float),
            "gflops": gflops.astype(float),
            "device": prof["device"],
        }
    )


def budget_table(scope: Scope, costs: pd.DataFrame) -> pd.DataFrame:
    """One row per budget: pooled success with Wilson bounds, axis, label and cost columns.

    ``latency_ms`` is the profiled median if any, else the episodes' median per-chunk latency
    (``latency_source`` says which).
    """
    import pandas as pd

    table = rate_table(scope.episodes, BUDGET_COLS)
    table = table.merge(costs.drop(columns=["device"], errors="ignore"), on=BUDGET_COLS, how="left")
    if "latency_ms" not in table:
        table["latency_ms"] = float("nan")
        table["gflops"] = float("nan")
    profiled = table["latency_ms"].notna()
    table["latency_source"] = [
        "profile" if p else ("episodes" if pd.notna(e) else "none")
        for p, e in zip(profiled, table["episode_latency_ms"])
    ]
    table["latency_ms"] = table["latency_ms"].where(profiled, table["episode_latency_ms"])
    table["budget"] = list(zip(table["V"].astype(int), table["A"].astype(int), table["D"].astype(int)))
    table["axis"] = [axis_of(b, scope.full) for b in table["budget"]]
    table["label"] = [budget_label(b, scope.full) for b in table["budget"]]
    return table


def order_budgets(budgets: list[tuple[int, int, int]], full: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    """Full first, then the V, A and D curves from deepest to shallowest, then joint budgets."""
    rank = {"full": 0, "V": 1, "A": 2, "D": 3, "joint": 4}

    def key(b: tuple[int, int, int]) -> tuple:
        axis = axis_of(b, full)
        return (rank[axis], *(-x for x in b))

    return sorted(set(budgets), key=key)


SUMMARY_BY = ("budget", "group", "task")


def summary_table(store: ResultsStore, benchmark: str | None, by: str, options, vs: str | None = None) -> pd.DataFrame:
    """Success per budget (and group or task) of one run mode with Wilson bounds, latency and GFLOPs
    where known (what ``eebench results summary`` prints); ``options`` an
    :class:`eebench.analysis.scope.ScopeOptions`.

    ``vs`` (``"full"`` or ``"V,A,D"``) adds each row's success minus that budget's, paired on the
    same (task, seed) episodes of the row: ``vs_diff``, its Newcombe 95% bounds ``vs_low`` and
    ``vs_high``, McNemar's exact ``vs_p``, ``vs_pairs`` and ``vs_detectable`` (the smallest
    difference the pairs detect at 80% power).
    """
    from eebench.errors import unknown
    from eebench.select import budget_text

    if by not in SUMMARY_BY:
        raise unknown("--by", by, SUMMARY_BY)
    keys = {"budget": [], "group": ["group"], "task": ["group", "task"]}[by]
    mode = options.mode
    if benchmark is None:
        given = [f for f, v in (("--full", options.full), ("--device", options.device)) if v is not None]
        if given:  # every benchmark's table has no full budget and no costs to read them into
            raise EEBenchError(
                f"{' and '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to one benchmark's "
                f"table: give BENCH (e.g. `eebench results summary "
                f"{(store.benchmarks(mode=mode) or ['metaworld'])[0]} {given[0]} ...`), "
                f"or leave {' and '.join(given)} out"
            )
        ep = store.episodes(mode=mode)
        if ep.empty:
            raise EEBenchError(
                f"no {mode} episodes in results store {store.path}: run `eebench eval --mode {mode}` "
                "or `eebench results import` first"
            )
        return rate_table(ep, ["benchmark", "policy", "exits_id", "render", "mode", "step_limit", *keys, *BUDGET_COLS])
    scope = options.load(store, benchmark)
    table = rate_table(scope.episodes, [*keys, *BUDGET_COLS])
    costs = cost_table(store, scope, options.device, options.flops).drop(columns=["device"])
    table = table.merge(costs, on=BUDGET_COLS, how="left")
    table["latency_ms"] = table["latency_ms"].where(table["latency_ms"].notna(), table["episode_latency_ms"])
    budgets = list(zip(table["V"], table["A"], table["D"]))
    table.insert(len(keys), "budget", [budget_text(b, scope.full) for b in budgets])
    table["axis"] = [axis_of(b, scope.full) for b in budgets]
    rank = {b: i for i, b in enumerate(order_budgets(budgets, scope.full))}
    table["_rank"] = [rank[b] for b in budgets]
    table = table.sort_values([*keys, "_rank"]).drop(columns=["_rank", "episode_latency_ms"])
    table["mode"] = scope.mode
    table["render"] = scope.render  # the look: a harness's (vla-eval@256) marks its episodes apart from native ones
    table["step_limit"] = scope.step_limit
    if vs is not None:
        table = _with_paired(table, scope, keys, vs)
    return table.reset_index(drop=True)


def _with_paired(table: pd.DataFrame, scope: Scope, keys: list[str], vs: str) -> pd.DataFrame:
    """``table`` with the paired columns against budget ``vs`` (see :func:`summary_table`)."""
    from eebench.stats import Paired

    ref = scope.full if vs == "full" else tuple(Budget.parse(vs).as_list())
    ep = scope.episodes
    at = {
        b: g.groupby([*keys, "task", "seed"] if "task" not in keys else [*keys, "seed"])["success"].first()
        for b, g in ep.groupby("budget")
    }
    if ref not in at:
        raise EEBenchError(
            f"--vs {vs}: no episodes at {Budget(*ref)} in this scope "
            f"(choose one of: full, {', '.join(str(Budget(*b)) for b in sorted(at))})"
        )
    base = at[ref]
    cols: dict[str, list] = {c: [] for c in ("vs_pairs", "vs_diff", "vs_low", "vs_high", "vs_p", "vs_detectable")}
    for row in table.itertuples(index=False):
        if (int(row.V), int(row.A), int(row.D)) == ref:  # the reference itself: nothing to compare
            for c in cols:
                cols[c].append(math.nan)
            continue
        mine = at[(int(row.V), int(row.A), int(row.D))]
        if keys:  # the row's group (and task) only
            where = tuple(getattr(row, k) for k in keys)
            mine = mine.xs(where, level=list(range(len(keys))), drop_level=False) if len(mine) else mine
        shared = mine.index.intersection(base.index)
        pair = Paired.of(mine.loc[shared].astype(bool), base.loc[shared].astype(bool))
        low, high = pair.interval
        for c, v in zip(cols, (pair.n, pair.difference, low, high, pair.p_value, pair.detectable)):
            cols[c].append(v)
    return table.assign(vs=str(Budget(*ref)), **cols)
