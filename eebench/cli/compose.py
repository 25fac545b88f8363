"""``eebench compose BENCHMARK``: one operating point per axis, composed into a joint budget (RQ1).

    $ eebench compose metaworld                         # the base/joint table
    $ eebench compose metaworld --rule best --held-out  # judge the choice on other episodes
    $ eebench compose metaworld --run                   # evaluate the joint budget if it is missing
"""

from __future__ import annotations

import enum
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import BenchArgument, HeldOut, Json, ScopeOptions, scope_options


class RuleChoice(str, enum.Enum):
    within_full_ci = "within-full-ci"
    at_least_full = "at-least-full"
    best = "best"


class CostChoice(str, enum.Enum):
    gflops = "gflops"
    latency_ms = "latency_ms"


@app.command("compose")
@scope_options("policy", "exits", "render", "device", "flops", "full", "results")
def compose_cmd(
    benchmark: BenchArgument,
    rule: Annotated[RuleChoice, typer.Option("--rule", help="How each axis's point is chosen: within-full-ci "
                    "(cheapest with success >= the lower end of full's 95% interval), at-least-full "
                    "(cheapest with success >= full's), best (highest success).")] = RuleChoice.within_full_ci,
    cost: Annotated[CostChoice, typer.Option("--cost", help="What 'cheapest' means.")] = CostChoice.gflops,
    run: Annotated[bool, typer.Option("--run", help="Evaluate the joint budget if the store has no episodes of it.")] = False,
    options: ScopeOptions = ScopeOptions(),
    held_out: HeldOut = False,
    json_out: Json = False,
) -> None:
    """Choose a point per axis by --rule, compose them, and compare the joint budget with the base."""
    from eebench.analysis import compose as co
    from eebench.analysis.commands import eval_command
    from eebench.budget import Budget
    from eebench.cli.render import plain, print_json
    from eebench.errors import EEBenchError
    from eebench.heldout import FOLDS, Estimate, cross_fit, seed_folds
    from eebench.store import NO_EXITS, ResultsStore
    from eebench.summary import load_scope

    flops, results = options.flops, options.results
    with ResultsStore.open(results, create=False) as store:
        found = co.compose_in_store(store, benchmark, options.policy, options.exits, options.render, options.full_budget,
                                    rule.value, cost.value, options.device, flops)
    scope, costs, context, comp = found.scope, found.costs, found.context, found.composition
    ep = scope.episodes

    def select(frame):
        return co.compose_budget(co.pooled_rates(frame), scope.full, rule.value, costs, cost.value).joint

    # the joint budget, and with --held-out each fold's joint, must have episodes on every task
    needed = [comp.joint]
    if held_out:
        folds = seed_folds(ep)
        needed += [j for j in (select(ep[folds == k]) for k in FOLDS) if j not in needed]
    lacking = co.tasks_lacking(ep, scope.full, needed)
    if lacking:
        missing_tasks = sorted(set().union(*lacking.values()))
        command = eval_command(context, list(lacking), "exits", missing_tasks)
        if not run:
            names = ", ".join(str(Budget(*b)) for b in lacking)
            some = ep[ep["task"].isin(missing_tasks) & ep["budget"].isin(list(lacking))]  # an interrupted --run's
            what = "fewer episodes than the base" if len(some) else "no episodes"
            raise EEBenchError(f"the joint budget{'s' * (len(lacking) > 1)} {names} ha{'ve' if len(lacking) > 1 else 's'} "
                               f"{what} on {len(missing_tasks)} task(s) "
                               f"(evaluate it: {command}; or add --run)")
        co.evaluate_joint(context, list(lacking), missing_tasks, results, show_progress=True)  # on stderr
        # a plain-policy scope gains the exits id the evaluation used (a budget below full runs exits)
        exits_id = None if scope.exits_id == NO_EXITS else scope.exits_id
        with ResultsStore.open(results, create=False) as store:
            ep = load_scope(store, benchmark, scope.policy_id, exits_id, scope.render, Budget(*scope.full)).episodes
    table = co.composition_table(ep, costs, scope.full, comp.joint)

    def score(frame, joint):
        rows = frame[frame["budget"] == joint]
        return int(rows["success"].sum()), len(rows)

    fit = cross_fit(ep, select, score) if held_out else None
    in_sample = fit.in_sample if fit else Estimate(*score(ep, comp.joint))
    doc = {"policy": scope.policy, "benchmark": benchmark, "exits_id": scope.exits_id, "render": scope.render,
           "full": list(scope.full), **comp.to_json(), "cost": cost.value, "flops": flops, **table,
           "in_sample": {**in_sample.to_json(), "note": "chosen and reported on the same episodes"}}
    if fit:
        doc["held_out"] = fit.to_json(list)["held_out"]
    if json_out:
        print_json(plain(doc))
        return
    _print_table(scope, comp, table, in_sample, fit, profile_hint(table, context, options.device))


def profile_hint(table: dict, context, device: str | None) -> str:
    """The joint's reductions against base (``latency -41.2%, GFLOPs -38.0%``); where a budget has no profile
    (or one without latency, from the meta device), says the reduction is unknown and gives the
    ``eebench profile`` line that measures it."""
    import math

    from eebench.analysis.commands import profile_command

    known, unknown, unprofiled = [], [], []
    for key, name in (("latency_ms", "latency"), ("gflops", "GFLOPs")):
        pct = table[f"{key.removesuffix('_ms')}_reduction_pct"]
        if not math.isnan(pct):
            known.append(f"{name} {-pct:+.1f}%")
            continue
        unknown.append(name)
        unprofiled += [tuple(table[v]["budget"]) for v in ("base", "joint")
                       if math.isnan(table[v][key]) and tuple(table[v]["budget"]) not in unprofiled]
    if not unknown:
        return ", ".join(known)
    what = " and ".join(unknown)
    text = f"{what} reduction unknown"
    if unprofiled:
        budgets = " and ".join("({},{},{})".format(*b) for b in unprofiled)
        lacks = "no profile" if len(unknown) == 2 else f"no profiled {what}"
        text += (f": {budgets} ha{'ve' if len(unprofiled) > 1 else 's'} {lacks} "
                 f"(measure it: {profile_command(context, unprofiled, 'exits', device or 'cpu')})")
    return ", ".join([*known, text])


def _print_table(scope, comp, table, in_sample, fit, reductions: str) -> None:
    import pandas as pd

    from eebench.analysis.compose import RULE_TEXT
    from eebench.cli.render import print_table

    rows = []
    for version in ("base", "joint"):
        r = table[version]
        rows.append({"version": version.capitalize(), "(V,A,D)": "({},{},{})".format(*r["budget"]),
                     "SR (%)": f"{r['success'] * 100:.1f} [{r['ci_low'] * 100:.1f}, {r['ci_high'] * 100:.1f}]",
                     "latency (ms)": r["latency_ms"], "GFLOPs": r["gflops"]})
    print_table(pd.DataFrame(rows), title=f"base and joint budget: {scope.policy} on {scope.benchmark}")
    print(f"rule ({comp.rule}): {RULE_TEXT[comp.rule]}; points: "
          + ", ".join(f"{a} -> ({b[0]},{b[1]},{b[2]})" for a, b in comp.points.items()))
    print(f"joint vs base: success {table['delta_success_pp']:+.1f} pp, {reductions}")
    print(f"joint success, in-sample (chosen and reported on the same episodes): {in_sample.text()}")
    if fit:
        print("joint success, held-out (chosen on one half of each task's seeds, judged on the other, both ways): "
              f"{fit.held_out.text()}; joint chosen per fold: " + ", ".join(str(tuple(c)) for c in fit.fold_choices))
    else:
        print("(judge the choice on episodes it did not choose on with --held-out)")
