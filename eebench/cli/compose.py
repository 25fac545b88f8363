"""``eebench compose BENCHMARK``: one operating point per axis, composed into a joint budget (RQ1).

    $ eebench compose metaworld                         # the base/joint table (paired non-inferiority, 5 pp)
    $ eebench compose metaworld --rule within-full-ci   # the rule before paired comparisons
    $ eebench compose metaworld --rule best --held-out  # judge the choice on other episodes
    $ eebench compose metaworld --run                   # evaluate the joint budget if it is missing
"""

from __future__ import annotations

import enum
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import (
    FOLDS_DEFAULT,
    REPEATS_DEFAULT,
    BenchArgument,
    Folds,
    HeldOut,
    Json,
    Repeats,
    ScopeOptions,
    scope_options,
)

RuleChoice = enum.Enum("RuleChoice", {r.replace("-", "_"): r for r in
                                      ("paired-non-inferior", "within-full-ci", "at-least-full", "best")}, type=str)


class CostChoice(str, enum.Enum):
    gflops = "gflops"
    latency_ms = "latency_ms"


@app.command("compose")
@scope_options("policy", "exits", "render", "device", "flops", "full", "step_limit", "results")
def compose_cmd(
    benchmark: BenchArgument,
    rule: Annotated[
        RuleChoice,
        typer.Option(
            "--rule",
            help="How each axis's point is chosen: paired-non-inferior "
            "(cheapest whose paired 95% interval of success minus full's is above -margin), within-full-ci "
            "(cheapest with success >= the lower end of full's 95% interval), at-least-full "
            "(cheapest with success >= full's), best (highest success).",
        ),
    ] = RuleChoice("paired-non-inferior"),
    margin: Annotated[
        float, typer.Option("--margin", help="paired-non-inferior: the margin in percentage points.", min=0, max=100)
    ] = 5.0,
    cost: Annotated[CostChoice, typer.Option("--cost", help="What 'cheapest' means.")] = CostChoice.gflops,
    run: Annotated[
        bool, typer.Option("--run", help="Evaluate the joint budget if the store has no episodes of it.")
    ] = False,
    options: ScopeOptions = ScopeOptions(),
    held_out: HeldOut = False,
    folds: Folds = FOLDS_DEFAULT,
    repeats: Repeats = REPEATS_DEFAULT,
    json_out: Json = False,
) -> None:
    """Choose a point per axis by --rule, compose them, and compare the joint budget with the base."""
    from dataclasses import replace

    from eebench.analysis import compose as co
    from eebench.analysis.commands import eval_command
    from eebench.budget import Budget
    from eebench.cli.render import plain, print_json
    from eebench.errors import EEBenchError
    from eebench.heldout import FoldScheme, training_sets
    from eebench.store import NO_EXITS, ResultsStore

    scheme = FoldScheme(folds, repeats) if held_out else None
    results, share = options.results, margin / 100
    with ResultsStore.open(results, create=False) as store:
        found = co.compose_in_store(store, benchmark, options, rule.value, cost.value, share)
    scope, context, comp = found.scope, found.context, found.composition
    ep = scope.episodes
    select = co.selector(found, rule.value, cost.value, share)

    # the joint budget, and with --held-out each fold's joint, must have episodes on every task
    needed = [comp.joint]
    if scheme:
        needed += [j for j in dict.fromkeys(select(ep[~scored]) for _, _, scored in training_sets(ep, scheme))
                   if j not in needed]
    lacking = co.tasks_lacking(ep, scope.full, needed)
    if lacking:
        missing_tasks = sorted(set().union(*lacking.values()))
        command = eval_command(context, list(lacking), "exits", missing_tasks)
        if not run:
            names = ", ".join(str(Budget(*b)) for b in lacking)
            some = ep[ep["task"].isin(missing_tasks) & ep["budget"].isin(list(lacking))]  # an interrupted --run's
            what = "fewer episodes than the base" if len(some) else "no episodes"
            again = _compose_command(benchmark, scope, context, rule.value, margin, cost.value, options)
            raise EEBenchError(
                f"the joint budget{'s' * (len(lacking) > 1)} {names} ha{'ve' if len(lacking) > 1 else 's'} "
                f"{what} on {len(missing_tasks)} task(s) "
                f"(evaluate it: {command}; or: {again} --run)"
            )
        if context.exits_unknown:  # else --run would evaluate with the policy's untrained exits
            raise EEBenchError(
                f"the episodes were written with exits {scope.exits_id}, but their runs do not say where that "
                f"checkpoint is, so --run cannot add episodes with it: run {command} (DIR: the folder distil wrote)"
            )
        co.evaluate_joint(context, list(lacking), missing_tasks, results, show_progress=True)  # on stderr
        # a plain-policy scope gains the exits id the evaluation used (a budget below full runs exits)
        exits_id = None if scope.exits_id == NO_EXITS else scope.exits_id
        again = replace(options, policy=scope.policy_id, exits=exits_id, render=scope.render,
                        full=",".join(map(str, scope.full)), step_limit=scope.step_limit)
        with ResultsStore.open(results, create=False) as store:
            ep = again.load(store, benchmark, mode="exits").episodes
        short = co.missing_episodes(ep, scope.full, needed)
        if short:  # reported only on the base's episodes: say what is missing instead
            raise EEBenchError(
                f"the joint budget still lacks {short} of the base's episodes after --run (the evaluation stored "
                f"them under other conditions than the base's); evaluate them: {command}"
            )
    doc = co.compose_document(
        found, ep, cost.value, options.flops, scheme, share, select if ep is scope.episodes else None
    )
    if json_out:
        print_json(plain(doc))
        return
    _print_table(doc, profile_hint(doc, context, options.device))


def _compose_command(benchmark: str, scope, context, rule: str, margin: float, cost: str, options) -> str:
    """This ``eebench compose`` line with the scope spelt out (policy, exits, look, step limit, store)."""
    import shlex

    words = ["eebench", "compose", benchmark, "--policy", scope.policy, "--exits", scope.exits_id,
             "--render", scope.render, "--step-limit", scope.step_limit, "--rule", rule]
    if rule == "paired-non-inferior" and margin != 5.0:
        words += ["--margin", f"{margin:g}"]
    if cost != "gflops":
        words += ["--cost", cost]
    if options.full:
        words += ["--full", options.full]
    if options.device:
        words += ["--device", options.device]
    if options.flops != "profiler":
        words += ["--flops", options.flops]
    if context.results:
        words += ["--results", context.results]
    return " ".join(shlex.quote(str(w)) for w in words)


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


def _print_table(doc: dict, reductions: str) -> None:
    import pandas as pd

    from eebench.cli.render import print_table, print_wrapped
    from eebench.stats import POWER_NOTE, Paired

    rows = []
    for version in ("base", "joint"):
        r = doc[version]
        rows.append({"version": version.capitalize(), "(V,A,D)": "({},{},{})".format(*r["budget"]),
                     "SR (%)": f"{r['success'] * 100:.1f} [{r['ci_low'] * 100:.1f}, {r['ci_high'] * 100:.1f}]",
                     "latency (ms)": r["latency_ms"], "GFLOPs": r["gflops"]})
    from eebench.plots.style import short_policy_name

    print_table(pd.DataFrame(rows), title=f"base and joint budget: {short_policy_name(doc['policy'])} on "
                f"{doc['benchmark']}")

    def paired(d: dict) -> str:
        return Paired(d["both"], d["only_first"], d["only_second"], d["neither"]).text()

    print_wrapped(f"rule ({doc['rule']}): {doc['rule_text']}; points: "
          + ", ".join(f"{a} -> ({b[0]},{b[1]},{b[2]})" for a, b in doc["points"].items()))
    print(f"joint vs base: success {doc['delta_success_pp']:+.1f} pp, {reductions}")
    print_wrapped(f"paired on the same (task, seed), joint - base: {paired(doc['paired'])}")
    print_wrapped(f"joint success, in-sample (chosen and reported on the same episodes): {doc['in_sample']['text']}")
    if "held_out" in doc:
        ho = doc["held_out"]
        print_wrapped(f"joint success, held-out ({ho['how']}): {ho['text']}; vs base, paired: {paired(ho['vs_full'])}; "
              "joint chosen per fold: " + ", ".join(str(tuple(c)) for c in ho["joints"]))
    else:
        print_wrapped("(judge the choice on episodes it did not choose on with --held-out)")
    print_wrapped(f"({POWER_NOTE})")
