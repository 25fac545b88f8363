"""``eebench ablation truncation|kv BENCHMARK``: the paper's RQ3 ablations from the results store.

    $ eebench ablation truncation metaworld            # figure (PNG + PDF) and table
    $ eebench ablation kv libero --json                # KV-cache synthesis table with paired ΔSR

Both read the store only; what they lack is named with the ``eebench eval`` / ``profile``
command that makes it (exit status 2).
"""

from __future__ import annotations

from pathlib import Path

import typer

from eebench.cli.app import app
from eebench.cli.options import BenchArgument, Json, ScopeOptions, scope_options
from eebench.cli.pareto import OutDir

ablation_app = typer.Typer(help="The paper's ablations: early exits vs layer truncation, KV-cache synthesis.",
                           no_args_is_help=True)
app.add_typer(ablation_app, name="ablation")


@ablation_app.command("truncation")
@scope_options("policy", "exits", "render", "full", "results")
def truncation_cmd(
    benchmark: BenchArgument,
    options: ScopeOptions = ScopeOptions(),
    out_dir: OutDir = Path("results") / "plots",
    json_out: Json = False,
) -> None:
    """Early exits vs layer truncation: mean success (95% Wilson bars) against exit depth, V and A."""
    import pandas as pd

    from eebench.analysis.truncation import truncation_document
    from eebench.budget import Budget
    from eebench.checks import check_output_dir
    from eebench.cli.render import print_json, print_table
    from eebench.plots.style import short_policy_name
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out", create=False)  # before the store is read; created when the figure is saved
    with ResultsStore.open(options.results, create=False) as store:
        doc = truncation_document(store, benchmark, options, out_dir)
    if json_out:
        print_json(doc)
        return
    table, ref, full_t = pd.DataFrame(doc["rows"]), doc["full"], doc["full"]["budget"]
    name = short_policy_name(doc["policy"])
    table = table.fillna(float("nan"))
    shown = table.assign(
        cut=[f"axis {r.axis}" for r in table.itertuples()],
        budget=[f"({r.V},{r.A},{r.D})" for r in table.itertuples()],
        exits=[_sr(r.exits_rate, r.exits_ci_low, r.exits_ci_high) for r in table.itertuples()],
        truncation=[_sr(r.truncate_rate, r.truncate_ci_low, r.truncate_ci_high) for r in table.itertuples()],
        gap_pp=[f"{100 * r.gap_paired:+.0f} [{100 * r.gap_ci_low:+.0f},{100 * r.gap_ci_high:+.0f}]"
                if r.pairs else "-" for r in table.itertuples()],
        detects=[f"{100 * d:.0f}" if d == d else "-" for d in table["gap_detectable"]],
    )
    print_table(shown, title=f"exits vs truncation: {name} on {benchmark}",
                columns=["budget", "exits", "truncation", "gap_pp", "detects"], heading="cut")
    print(f"full {Budget(*full_t)}: {_sr(ref['rate'], ref['ci_low'], ref['ci_high'])} ({ref['successes']}/{ref['n']})\n"
          "gap_pp: exits - truncation [95%], paired on the same (task, seed); detects:\n"
          "the smallest gap these pairs find at 80% power (two-sided 5%)")
    for path in doc["files"]:
        print(f"wrote {path}")


def _sr(rate: float, low: float, high: float) -> str:
    """``75.0 [53.1, 88.8]`` (percent)."""
    return f"{rate * 100:.1f} [{low * 100:.1f}, {high * 100:.1f}]"


@ablation_app.command("kv")
@scope_options("policy", "exits", "render", "device", "flops", "full", "results")
def kv_cmd(
    benchmark: BenchArgument,
    options: ScopeOptions = ScopeOptions(),
    json_out: Json = False,
) -> None:
    """KV-cache synthesis ablation per VLM exit V (expert at full): GFLOPs, latency, paired ΔSR."""
    import pandas as pd

    from eebench.analysis.kv import kv_document
    from eebench.cli.render import gflops_text as g
    from eebench.cli.render import print_json, print_table
    from eebench.store import ResultsStore

    flops = options.flops
    with ResultsStore.open(options.results, create=False) as store:
        doc = kv_document(store, benchmark, options)
    if json_out:
        print_json(doc)
        return
    table = pd.DataFrame(doc["rows"]).fillna(float("nan"))
    full = doc["full"]
    shown = pd.DataFrame({
        "V": table["V"],
        "VLM GFLOPs w/o->w/": [f"{g(r.vlm_gflops_without)}->{g(r.vlm_gflops_with)} ({r.vlm_speedup_x:.1f}x)"
                               for r in table.itertuples()],
        "VLA GFLOPs w/o->w/": [f"{g(r.vla_gflops_without)}->{g(r.vla_gflops_with)} ({r.vla_saving_pct:+.1f}%)"
                               for r in table.itertuples()],
        "ms w/o->w/": [f"{r.latency_ms_without:.1f}->{r.latency_ms_with:.1f}" for r in table.itertuples()],
        "dSR pp [95%]": [f"{r.delta_sr * 100:+.1f} [{r.delta_ci_low * 100:+.0f},{r.delta_ci_high * 100:+.0f}]"
                         for r in table.itertuples()],
    })
    from eebench.cli.render import print_wrapped
    from eebench.plots.style import short_policy_name

    print_table(shown, title=f"KV-cache synthesis: {short_policy_name(doc['policy'])} on {benchmark}, "
                f"A={full[1]}, D={full[2]}")
    print_wrapped(f"w/o: mode no-kv-synthesis, w/: mode exits. VLM: backbone decoder layers that run; VLA: the whole "
          f"call ({flops} FLOP count); saving (w/o - w/) / w/o; ms: profiled median latency; dSR: w/ - w/o, paired "
          "on the same (task, seed), 95% Newcombe interval; these pairs detect "
          + ", ".join(f"{100 * d:.0f}" if d == d else "-" for d in table["detectable"]) + " pp at 80% power")
