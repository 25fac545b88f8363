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
ExportFormat = Enum(
    "ExportFormat", {n.replace("-", "_"): n for n in ("csv", "parquet", "json", "lerobot-eval")}, type=str
)
ImportFormat = Enum("ImportFormat", {n.replace("-", "_"): n for n in ("lerobot-eval", "vla-eval")}, type=str)
SummaryBy = Enum("SummaryBy", {n: n for n in ("budget", "group", "task")}, type=str)  # eebench.summary.SUMMARY_BY
RunKind = Enum("RunKind", {n: n for n in ("profile", "eval", "distil", "import")}, type=str)
EXPORT_FORMATS = tuple(f.value for f in ExportFormat if f.value != "lerobot-eval")  # the table formats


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
            fix = ": drop --kind, or run one first" if kind else ": run `eebench eval` or `eebench profile` first"
            raise EEBenchError(f"no runs in results store {store.path}" + (f" of kind {kind!r}" if kind else "") + fix)
        if json_out:
            print_json(records(df))
            return
        # what fits 80 columns; --json has every field (device, host, pid, end time, git revision, extra);
        # state is the run's status, or 'stale' for a run left running by a process that is gone
        cols = ["id", "kind", "state", "policy", "exits_id", "started_at", "rows"]
        rows = [
            f"{e} episodes" if e else f"{p} profiles" if p else f"{d} metrics" if d else "0"
            for e, p, d in zip(df["n_episodes"], df["n_profiles"], df["n_distil"])
        ]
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
    from eebench.cli.render import print_json, print_table, records
    from eebench.errors import EEBenchError
    from eebench.stats import POWER_NOTE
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
    hidden = (
        "V",
        "A",
        "D",
        "axis",
        "episode_latency_ms",
        "mode",
        "step_limit",
        "vs",
        "vs_pairs",
        "vs_diff",
        "vs_low",
        "vs_high",
        "vs_p",
        "vs_detectable",
        "low",
        "high",
        "render",
    )
    if vs is not None:  # the paired column replaces the Wilson bounds, so the table keeps to 80 columns
        df = df.assign(
            **{
                "Δ pp [95%]": [
                    "-" if d != d else f"{d * 100:+.0f} [{lo * 100:+.0f},{hi * 100:+.0f}]"
                    for d, lo, hi in zip(df["vs_diff"], df["vs_low"], df["vs_high"])
                ],
                "p": [("<0.001" if p < 0.001 else f"{p:.2g}") if p == p else "-" for p in df["vs_p"]],
                "detects": [f"{d * 100:.0f}" if d == d else "-" for d in df["vs_detectable"]],
            }
        )
        hidden += ("ci_low", "ci_high") + (("latency_ms", "gflops") if by.value != "budget" else ())
    heading = "task" if by.value == "task" and benchmark else None
    if heading:  # each task on a line of its own above its budgets: the table fits 80 columns
        hidden += ("group", "task")  # the group is in --json
    shown = [c for c in df.columns if c not in hidden] if benchmark else None
    limit = f", {df['render'].iloc[0]}, step limit {df['step_limit'].iloc[0]}" if benchmark else ""
    what = (f"Δ vs {df['vs'].iloc[0]} paired, McNemar p, det: detectable (pp)" if vs is not None
            else "95% Wilson low-high")
    print_table(
        df,
        title=f"success on {benchmark or 'all benchmarks'} by {by.value} ({options.mode}{limit}; ok of n; {what})",
        columns=shown,
        headers={"detects": "det", **({"budget": "task / budget"} if heading else {})},
        heading=heading,
    )
    if vs is not None:
        import textwrap

        print(textwrap.fill(
            f"(Δ: success minus {df['vs'].iloc[0]}'s on the same (task, seed) episodes, Newcombe 95% interval; "
            f"{POWER_NOTE})", 80))


# the command whose runs fill each exported table (named when the table is empty)
_FILLED_BY = {"runs": "eval", "profiles": "profile", "distil": "distil"}

@results_app.command("export")
@scope_options("policy", "exits", "render", "mode", "results")
def export_cmd(
    out_arg: Annotated[
        Path | None,
        typer.Argument(
            metavar="[OUT]",
            help="Output file; format from its suffix (.csv, .parquet, .json) unless --format.",
            show_default=False,
        ),
    ] = None,
    out_opt: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Output file, or the folder of --format lerobot-eval (one <V>-<A>-<D>/eval_info.json per budget).",
            show_default=False,
        ),
    ] = None,
    table: Annotated[
        ExportTable, typer.Option("--table", help="Which table of the store, or a summary.")
    ] = ExportTable.episodes,
    fmt: Annotated[
        ExportFormat | None,
        typer.Option(
            "--format",
            help="File format (default: from OUT's suffix); lerobot-eval: lerobot-eval's eval_info.json per budget.",
        ),
    ] = None,
    benchmark: Annotated[
        BenchmarkName | None,
        typer.Option("--benchmark", "-b", help="Only this benchmark (episodes, summary, lerobot-eval)."),
    ] = None,
    by: Annotated[
        SummaryBy, typer.Option("--by", help="For --table summary: rows per budget, group or task.")
    ] = SummaryBy.task,
    options: ScopeOptions = ScopeOptions(),
) -> None:
    """Write a table of the store (or a summary) as CSV, Parquet or JSON, or episodes as lerobot-eval eval_info.json."""
    from eebench.errors import EEBenchError, on_interrupt

    if (out_arg is None) == (out_opt is None):
        raise EEBenchError(
            "give the output once: as OUT or as --out" if out_arg else "no output given: name it as OUT or --out"
        )
    out = out_arg or out_opt
    benchmark = benchmark.value if benchmark is not None else None
    # what is written appears whole or not at all: nothing to keep, nothing partial left
    with on_interrupt(lambda: ("nothing written", "run the same command again")):
        if fmt is not None and fmt.value == "lerobot-eval":
            _export_lerobot_eval(out, benchmark, options)
        else:
            _export_table(out, table.value, fmt.value if fmt is not None else None, benchmark, by.value, options)


def _export_table(out: Path, table: str, fmt: str | None, benchmark: str | None, by: str,
                  options: ScopeOptions) -> None:
    """``results export OUT``: one table as CSV, Parquet or JSON, rendered in memory and written whole."""
    from eebench.checks import check_output_file
    from eebench.errors import EEBenchError, unknown
    from eebench.outputs import atomic_write
    from eebench.store import ResultsStore
    from eebench.summary import summary_table

    fmt = fmt if fmt is not None else out.suffix.lstrip(".").lower()
    if fmt not in EXPORT_FORMATS:
        raise EEBenchError(f"cannot tell the export format of {out}: use a .csv, .parquet or .json name, or --format")
    flag = "OUT"
    check_output_file(out, flag)
    policy, mode = options.policy, options.mode
    with ResultsStore.open(options.results, create=False) as store:
        if table == "episodes":
            if benchmark is not None and benchmark not in store.benchmarks():
                raise unknown("benchmark", benchmark, store.benchmarks())
            # controllers and every execution mode too
            df = store.episodes(benchmark=benchmark, policy=policy, mode=mode, controller=None, execution=None)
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
            + f" (choose another --table or benchmark, or fill it first with `eebench {_FILLED_BY.get(table, 'eval')}`)"
        )
    if fmt == "csv":
        data = df.to_csv(index=False)
    elif fmt == "parquet":
        data = df.to_parquet(None, index=False)
    else:
        data = df.to_json(None, orient="records", indent=2)
    atomic_write(out, data, f"the {table} table", flag)
    print(f"wrote {len(df)} {table} rows to {out}")


@results_app.command("import")
def import_cmd(
    eval_info: Annotated[
        Path,
        typer.Argument(
            help="eval_info.json written by lerobot-eval, or a vla-eval <benchmark>_aggregate.json (--format vla-eval)."
        ),
    ],
    policy: Annotated[
        str, typer.Option("--policy", "-p", help="Policy id to file the episodes under (e.g. smolvla-metaworld).")
    ],
    vad: Annotated[str, typer.Option("--vad", help="The budget the policy ran at, e.g. its full budget 16,16,10.")],
    fmt: Annotated[
        ImportFormat,
        typer.Option("--format", help="lerobot-eval (eval_info.json) or vla-eval (a vla-eval results file)."),
    ] = ImportFormat.lerobot_eval,
    benchmark: Annotated[
        BenchmarkName | None,
        typer.Option(
            "--benchmark", "-b", help="lerobot-eval: benchmark of the episodes (default: guessed from task groups)."
        ),
    ] = None,
    exits: Annotated[str, typer.Option("--exits", help="Exits id (stock lerobot has none).")] = "none",
    seed: Annotated[
        int,
        typer.Option(
            "--seed", help="Seed of episode 0 (episode i used seed+i; lerobot-eval's --seed, eebench serve's --seed)."
        ),
    ] = 1000,
    render: Annotated[
        str | None,
        typer.Option(
            "--render",
            help="lerobot-eval: look label for these episodes (default: the benchmark's stock look, faithful@<size>).",
        ),
    ] = None,
    revision: Annotated[str | None, typer.Option("--revision", help="Policy revision or weights hash.")] = None,
    results: Results = None,
    json_out: Json = False,
) -> None:
    """Import a lerobot-eval or vla-eval result as episodes of a run of kind 'import' (beside eebench's own)."""
    from eebench.budget import Budget
    from eebench.checks import check_seed
    from eebench.cli.render import print_json
    from eebench.errors import EEBenchError
    from eebench.store import ResultsStore

    budget = Budget.parse(vad)
    check_seed(seed)
    errored = 0
    if fmt.value == "vla-eval":
        if benchmark is not None or render is not None:
            raise EEBenchError("a vla-eval results file names its benchmark and look: drop --benchmark/--render")
        from eebench.vlaeval_import import import_results, read_results

        read_results(eval_info, seed)  # a wrong file fails before the store is opened
        with ResultsStore.open(results) as store:
            run, added, total, errored = import_results(store, eval_info, policy, budget, exits, seed, revision)
            path = store.path
    else:
        from eebench.lerobot_import import prepare_import, store_import

        # read and checked before the store is opened: a malformed file writes nothing
        batch = prepare_import(eval_info, policy, budget, benchmark.value if benchmark else None, exits, seed,
                               render, revision)
        with ResultsStore.open(results) as store:
            run, added, total = store_import(store, batch)
            path = store.path
    if json_out:
        print_json(
            {
                "run_id": run,
                "new_episodes": added,
                "episodes_in_file": total,
                "errored_left_out": errored,
                "store": str(path),
            }
        )
    else:
        left = f" ({errored} episodes the harness marked as errors left out)" if errored else ""
        print(f"imported {added} new of {total} episodes from {eval_info} as run {run} in {path}{left}")


def _export_lerobot_eval(out: Path, benchmark: str | None, options: ScopeOptions) -> None:
    """``results export --format lerobot-eval -o DIR``: one eval_info.json per budget of one scope."""
    from eebench.checks import check_output_dir
    from eebench.errors import EEBenchError
    from eebench.lerobot_export import export_scope
    from eebench.outputs import staged_dir
    from eebench.store import ResultsStore
    from eebench.summary import load_scope

    with ResultsStore.open(options.results, create=False) as store:
        if benchmark is None:
            known = store.benchmarks(mode=options.mode)
            if len(known) != 1:
                raise EEBenchError(
                    f"the store holds {', '.join(known) or 'no'} {options.mode} episodes: choose one with --benchmark"
                )
            benchmark = known[0]
        scope = load_scope(store, benchmark, options.policy, options.exits, options.render, mode=options.mode)
    check_output_dir(out, "--out", create=False)
    with staged_dir(out, "lerobot-eval files", "--out") as stage:
        written = [out / p.relative_to(stage) for p in export_scope(scope, stage)]
    print(
        f"wrote {len(written)} eval_info.json files ({scope.benchmark}, {scope.policy}, {scope.render}, "
        f"step limit {scope.step_limit}) under {out}"
    )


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
    print(
        f"merged {counts['sources']} stores into {into}: {counts['runs']} runs copied "
        f"({counts['runs_known']} already there), new rows: {added or 'none'}"
    )
