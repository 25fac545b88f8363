"""``eebench results``: list runs, summarise success and cost, export tables, import lerobot evals.

    $ eebench results runs
    $ eebench results summary metaworld --by group
    $ eebench results export episodes.parquet --table episodes
    $ eebench results import outputs/eval/eval_info.json --policy smolvla-metaworld --vad 16,16,10
    $ eebench results merge shard1.sqlite shard2.sqlite --out all.sqlite
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from eebench.cli.app import app
from eebench.cli.options import BenchmarkName, Json, Results, ScopeOptions, scope_options

results_app = typer.Typer(
    name="results",
    help="List runs, summarise success per task/group/budget (95% Wilson intervals), export, import lerobot-eval.",
    no_args_is_help=True,
)
app.add_typer(results_app, name="results")

ExportTable = Enum("ExportTable", {n: n for n in ("episodes", "runs", "profiles", "distil", "summary")}, type=str)
ExportFormat = Enum("ExportFormat", {n: n for n in ("csv", "parquet", "json")}, type=str)
SummaryBy = Enum("SummaryBy", {n: n for n in ("budget", "group", "task")}, type=str)  # eebench.summary.SUMMARY_BY
RunKind = Enum("RunKind", {n: n for n in ("profile", "eval", "distil", "import")}, type=str)
EXPORT_FORMATS = tuple(f.value for f in ExportFormat)


@results_app.command("runs")
def runs_cmd(
    kind: Annotated[RunKind | None, typer.Option("--kind", help="Only runs of this kind.")] = None,
    results: Results = None,
    json_out: Json = False,
) -> None:
    """List the runs in the store with their provenance and row counts."""
    from eebench.cli.render import print_json, print_table, records
    from eebench.errors import EEBenchError
    from eebench.store import ResultsStore

    kind = kind.value if kind is not None else None
    with ResultsStore.open(results, create=False) as store:
        df = store.runs(kind)
        if df.empty:
            raise EEBenchError(f"no runs in results store {store.path}" + (f" of kind {kind!r}" if kind else ""))
        if json_out:
            print_json(records(df))
            return
        # what fits 80 columns; --json has every field (device, host, pid, end time, git revision, extra);
        # state is the run's status, or 'stale' for a run left running by a process that is gone
        cols = ["id", "kind", "state", "policy", "exits_id", "started_at", "rows"]
        rows = [f"{e} episodes" if e else f"{p} profiles" if p else f"{d} metrics" if d else "0"
                for e, p, d in zip(df["n_episodes"], df["n_profiles"], df["n_distil"])]
        df = df.assign(started_at=df["started_at"].astype(str).str.slice(5, 16).str.replace("T", " "), rows=rows)
        print_table(df, title=f"runs in {store.path}", columns=cols)


@results_app.command("summary")
@scope_options("policy", "exits", "render", "device", "flops", "full", "mode", "results")
def summary_cmd(
    benchmark: Annotated[
        str | None,
        typer.Argument(
            metavar="[BENCH]", help="metaworld or libero (default: every benchmark, no costs).", show_default=False
        ),
    ] = None,
    by: Annotated[
        SummaryBy, typer.Option("--by", help="Rows per budget, per group and budget, or per task and budget.")
    ] = SummaryBy.budget,
    vs: Annotated[
        str | None,
        typer.Option(
            "--vs",
            help="Add each budget's success minus this budget's (full, or V,A,D), "
            "paired on the same (task, seed): 95% Newcombe interval, McNemar p, and the "
            "difference the pairs could detect.",
        ),
    ] = None,
    options: ScopeOptions = ScopeOptions(),
    json_out: Json = False,
) -> None:
    """Success rate per budget (and group or task) with 95% Wilson intervals, latency and GFLOPs."""
    from eebench.analysis.stats import POWER_NOTE
    from eebench.cli.render import print_json, print_table, records
    from eebench.errors import EEBenchError
    from eebench.store import ResultsStore
    from eebench.summary import summary_table

    if vs is not None and benchmark is None:
        raise EEBenchError(
            "--vs compares budgets within one benchmark: name it (e.g. `eebench results summary metaworld --vs full`)"
        )
    if vs is not None and vs != "full":
        from eebench.budget import Budget

        Budget.parse(vs)  # a bad budget fails before the store is read

    with ResultsStore.open(options.results, create=False) as store:
        df = summary_table(store, benchmark, by.value, options, vs)
    if json_out:
        print_json(records(df))
        return
    hidden = ("V", "A", "D", "axis", "episode_latency_ms", "mode", "step_limit", "vs", "vs_pairs", "vs_diff", "vs_low",
              "vs_high", "vs_p", "vs_detectable", "low", "high")
    if vs is not None:  # the paired column replaces the Wilson bounds, so the table keeps to 80 columns
        df = df.assign(**{"Δ pp [95%]": [
            "-" if d != d else f"{d * 100:+.0f} [{lo * 100:+.0f},{hi * 100:+.0f}]"
            for d, lo, hi in zip(df["vs_diff"], df["vs_low"], df["vs_high"])],
            "p": [f"{p:.2g}" if p == p else "-" for p in df["vs_p"]],
            "detects": [f"{d * 100:.0f}" if d == d else "-" for d in df["vs_detectable"]]})
        hidden += ("ci_low", "ci_high") + (("latency_ms", "gflops") if by.value != "budget" else ())
    shown = [c for c in df.columns if c not in hidden] if benchmark else None
    limit = f", step limit {df['step_limit'].iloc[0]}" if benchmark else ""
    what = (f"Δ vs {df['vs'].iloc[0]} paired, McNemar p, detects (pp)" if vs is not None else "95% Wilson low-high")
    print_table(
        df,
        title=f"success on {benchmark or 'all benchmarks'} by {by.value} ({options.mode}{limit}; ok of n; {what})",
        columns=shown,
        headers={"detects": "detect"},
    )
    if vs is not None:
        print(
            f"(Δ: success minus {df['vs'].iloc[0]}'s on the same (task, seed) episodes, Newcombe 95% interval; "
            f"{POWER_NOTE})"
        )


@results_app.command("export")
@scope_options("policy", "mode", "results")
def export_cmd(
    out: Annotated[
        Path,
        typer.Argument(
            metavar="OUT",
            help="Output file; format from its suffix (.csv, .parquet, .json) unless --format.",
            show_default=False,
        ),
    ],
    table: Annotated[
        ExportTable, typer.Option("--table", help="Which table of the store, or a summary.")
    ] = ExportTable.episodes,
    fmt: Annotated[
        ExportFormat | None, typer.Option("--format", help="File format (default: from OUT's suffix).")
    ] = None,
    benchmark: Annotated[
        BenchmarkName | None, typer.Option("--benchmark", "-b", help="Only this benchmark (episodes, summary).")
    ] = None,
    by: Annotated[
        SummaryBy, typer.Option("--by", help="For --table summary: rows per budget, group or task.")
    ] = SummaryBy.task,
    options: ScopeOptions = ScopeOptions(),
) -> None:
    """Write one table of the store (or a summary) of one run mode as CSV, Parquet or JSON."""
    from eebench.checks import check_output_file
    from eebench.errors import EEBenchError, unknown
    from eebench.store import ResultsStore
    from eebench.summary import summary_table

    table, by = table.value, by.value
    benchmark = benchmark.value if benchmark is not None else None
    fmt = fmt.value if fmt is not None else out.suffix.lstrip(".").lower()
    if fmt not in EXPORT_FORMATS:
        raise EEBenchError(f"cannot tell the export format of {out}: use a .csv, .parquet or .json name, or --format")
    check_output_file(out, "OUT")
    policy, mode = options.policy, options.mode
    with ResultsStore.open(options.results, create=False) as store:
        if table == "episodes":
            if benchmark is not None and benchmark not in store.benchmarks():
                raise unknown("benchmark", benchmark, store.benchmarks())
            df = store.episodes(benchmark=benchmark, policy=policy, mode=mode, controller=None)  # controllers too
        elif table == "runs":
            df = store.runs()
        elif table == "profiles":
            df = store.profiles(policy=policy, mode=mode)
        elif table == "distil":
            df = store.distil_metrics(policy=policy)
        else:
            df = summary_table(store, benchmark, by, options)
    if df.empty:
        raise EEBenchError(
            f"nothing to export: the {table} table has no rows" + (f" for {benchmark}" if benchmark else "")
        )
    if fmt == "csv":
        df.to_csv(out, index=False)
    elif fmt == "parquet":
        df.to_parquet(out, index=False)
    else:
        df.to_json(out, orient="records", indent=2)
    print(f"wrote {len(df)} {table} rows to {out}")


@results_app.command("import")
def import_cmd(
    eval_info: Annotated[Path, typer.Argument(help="eval_info.json written by lerobot-eval.")],
    policy: Annotated[
        str, typer.Option("--policy", "-p", help="Policy id to file the episodes under (e.g. smolvla-metaworld).")
    ],
    vad: Annotated[
        str, typer.Option("--vad", help="The budget lerobot ran at: the policy's full budget, e.g. 16,16,10.")
    ],
    benchmark: Annotated[
        BenchmarkName | None,
        typer.Option("--benchmark", "-b", help="Benchmark of the episodes (default: guessed from task groups)."),
    ] = None,
    exits: Annotated[str, typer.Option("--exits", help="Exits id (stock lerobot has none).")] = "none",
    seed: Annotated[int, typer.Option("--seed", help="lerobot-eval's --seed (episode i used seed+i).")] = 1000,
    render: Annotated[
        str,
        typer.Option(
            "--render", help="Look label for these episodes (default: the benchmark's stock look, faithful@<size>)."
        ),
    ] = "faithful",
    revision: Annotated[str | None, typer.Option("--revision", help="Policy revision or weights hash.")] = None,
    results: Results = None,
    json_out: Json = False,
) -> None:
    """Import a lerobot-eval result as episodes of a run of kind 'import' (stock numbers beside eebench's)."""
    from eebench.budget import Budget
    from eebench.cli.render import print_json
    from eebench.lerobot_import import prepare_import, store_import
    from eebench.store import ResultsStore

    budget = Budget.parse(vad)
    batch = prepare_import(eval_info, policy, budget, benchmark.value if benchmark else None, exits, seed, render,
                           revision)  # before the store is opened: a malformed file writes nothing
    with ResultsStore.open(results) as store:
        run, added, total = store_import(store, batch)
        path = store.path
    if json_out:
        print_json({"run_id": run, "new_episodes": added, "episodes_in_file": total, "store": str(path)})
    else:
        print(f"imported {added} new of {total} episodes from {eval_info} as run {run} in {path}")


@results_app.command("merge")
def merge_cmd(
    stores: Annotated[list[Path], typer.Argument(help="Results stores to merge (e.g. the shards of one sweep).")],
    into: Annotated[Path, typer.Option("--out", "-o", help="Store to merge into (created if missing).")],
    as_json: Json = False,
) -> None:
    """Merge stores into one: the union of their episodes and profiles, runs copied with provenance; idempotent."""
    from eebench.checks import check_output_file
    from eebench.cli.render import print_json
    from eebench.merge import check_sources, merge_stores

    check_sources(stores, into)
    check_output_file(into, "--out")
    counts = merge_stores(stores, into)
    if as_json:
        print_json(counts | {"into": str(into)})
        return
    added = ", ".join(f"{n} {t}" for t, n in counts.items() if t not in ("sources", "runs", "runs_known"))
    print(f"merged {counts['sources']} stores into {into}: {counts['runs']} runs copied "
          f"({counts['runs_known']} already there), new rows: {added or 'none'}")
