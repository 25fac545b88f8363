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
    from eebench.analysis import truncation as tr
    from eebench.analysis.commands import missing_error
    from eebench.analysis.scope import load_mode_scope
    from eebench.budget import Budget
    from eebench.cli.render import plain, print_json, print_table, records
    from eebench.plots import slug
    from eebench.plots.style import close, save, short_policy_name
    from eebench.checks import check_output_dir
    from eebench.store import ResultsStore

    check_output_dir(out_dir, "--out", create=False)  # before the store is read; created when the figure is saved
    with ResultsStore.open(options.results, create=False) as store:
        ms = load_mode_scope(store, benchmark, options)
    ep, full_t = ms.episodes, ms.full
    gaps = tr.gaps(ep, full_t)
    if gaps:
        raise missing_error(gaps, ms.context)
    table = tr.truncation_table(ep, full_t)
    ref = tr.full_reference(ep, full_t)
    name = short_policy_name(ms.scope.policy)
    fig = tr.draw_truncation(table, ref, full_t, f"{name} on {benchmark}: early exits vs layer truncation")
    try:
        files = save(fig, out_dir, f"truncation_{slug(benchmark)}_{slug(name)}")
    finally:
        close(fig)
    if json_out:
        print_json(plain({"policy": ms.scope.policy, "benchmark": benchmark, "exits_id": ms.scope.exits_id,
                          "render": ms.scope.render, "full": {"budget": list(full_t), **ref},
                          "rows": records(table), "files": [str(f) for f in files]}))
        return
    shown = table.assign(
        budget=[f"({r.V},{r.A},{r.D})" for r in table.itertuples()],
        exits=[_sr(r.exits_rate, r.exits_ci_low, r.exits_ci_high) for r in table.itertuples()],
        truncation=[_sr(r.truncate_rate, r.truncate_ci_low, r.truncate_ci_high) for r in table.itertuples()],
        gap_pp=table["gap"] * 100,
    )
    print_table(shown, title=f"exits vs truncation: {name} on {benchmark}",
                columns=["axis", "depth", "budget", "exits", "truncation", "gap_pp"])
    print(f"full {Budget(*full_t)}: {_sr(ref['rate'], ref['ci_low'], ref['ci_high'])} ({ref['successes']}/{ref['n']})")
    for path in files:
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

    from eebench.analysis import kv
    from eebench.analysis.commands import missing_error
    from eebench.analysis.scope import load_mode_scope
    from eebench.cli.render import gflops_text as g
    from eebench.cli.render import plain, print_json, print_table, records
    from eebench.store import ResultsStore

    flops = options.flops
    with ResultsStore.open(options.results, create=False) as store:
        ms = load_mode_scope(store, benchmark, options)
    gaps = kv.gaps(ms.episodes, ms.profiles, ms.full)
    if gaps:
        raise missing_error(gaps, ms.context, options.device or "cpu")
    table = kv.kv_table(ms.episodes, ms.profiles, ms.full, flops)
    if json_out:
        print_json(plain({"policy": ms.scope.policy, "benchmark": benchmark, "exits_id": ms.scope.exits_id,
                          "render": ms.scope.render, "full": list(ms.full), "flops": flops,
                          "vlm_gflops": "backbone decoder layers that run (profile breakdown: backbone_layers)",
                          "delta_sr": "SR(exits) - SR(no-kv-synthesis) on the same (task, seed); Newcombe 95% interval",
                          "rows": records(table)}))
        return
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
    print_table(shown, title=f"KV-cache synthesis: {ms.scope.policy} on {benchmark}, A={ms.full[1]}, D={ms.full[2]}")
    print(f"w/o: mode no-kv-synthesis, w/: mode exits. VLM: backbone decoder layers that run; VLA: the whole "
          f"call ({flops} FLOP count); saving (w/o - w/) / w/o; ms: profiled median latency; dSR: w/ - w/o, paired "
          "on the same (task, seed), 95% Newcombe interval")
