"""One report of everything the store supports for a policy: ``eebench report BENCH --policy P -o DIR``.

Parts, in the paper's order (:data:`PARTS`): the summary with paired differences to the full
budget, the per-task heatmap, the Pareto curves, early exits against layer truncation, the KV-cache
synthesis ablation, the joint composition, the held-out per-task best, the controllers, and success
in real time (budgets under ``async``/``rtc`` execution, :mod:`eebench.analysis.realtime`). Each
part carries the command that reproduces it, the runs behind it (their revisions and dates) and its
power statement (the smallest difference its pairs detect at 80% power); a part the store cannot
fill says so and names the command that would fill it (the analysis's own one-line error).

``DIR`` gets ``report.html`` (self-contained: styles inline, figures embedded as data URIs, no
script), its markdown twin ``report.md`` (figures beside it under ``figures/``), and each part's
JSON document and markdown table as ``<part>.json`` / ``<part>.md``.

    >>> [p.key for p in PARTS]
    ['summary', 'heatmap', 'pareto', 'truncation', 'ablation_kv', 'compose', 'best_held_out', 'controllers', 'realtime']
"""

from __future__ import annotations

import base64
import html
import json
import math
import shlex
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eebench.errors import EEBenchError

if TYPE_CHECKING:
    from eebench.analysis.scope import ScopeOptions
    from eebench.store import ResultsStore


@dataclass(frozen=True)
class PartSpec:
    """One part of the report: its title, the command behind it, the run modes it reads."""

    key: str
    title: str
    command: str  # the eebench words, before BENCH and the scope options
    modes: tuple[str, ...] = ("exits",)
    controllers: bool = False  # reads controller episodes too
    executions: bool = False  # reads the episodes of every execution mode


PARTS = (
    PartSpec("summary", "Success per budget, paired against the full budget", "results summary"),
    PartSpec("heatmap", "Success per task and budget", "heatmap"),
    PartSpec("pareto", "Success against cost", "pareto"),
    PartSpec("truncation", "Early exits against layer truncation", "ablation truncation", ("exits", "truncate")),
    PartSpec("ablation_kv", "KV-cache synthesis ablation", "ablation kv", ("exits", "no-kv-synthesis")),
    PartSpec("compose", "Base and joint budget", "compose"),
    PartSpec("best_held_out", "Per-task best budget, in-sample and held out", "best"),
    PartSpec("controllers", "Compute controllers against the static budgets", "controllers", controllers=True),
    PartSpec("realtime", "Success in real time: budgets while the robot keeps moving", "realtime", executions=True),
)


@dataclass
class Part:
    """A part as written: its document and table, or what it lacks and the command that fills it."""

    spec: PartSpec
    command: str
    doc: dict | None = None
    markdown: str = ""
    figures: list[Path] = field(default_factory=list)
    power: str = ""
    missing: str = ""  # the analysis's one-line error: what is missing and the command that makes it
    runs: list[dict] = field(default_factory=list)


@dataclass
class Report:
    benchmark: str
    policy: str
    scope: dict
    parts: list[Part]
    files: list[Path] = field(default_factory=list)


def portable_policy(policy: str, policy_id: str, root: Path | None = None) -> str:
    """How the report names a policy: a preset or hub name as stored; a checkpoint directory relative to ``root``
    (default: the working directory, the repository a build runs in); one outside ``root`` by its weights id,
    which every report accepts as ``--policy``. Never the absolute path of the machine that wrote it.

        >>> portable_policy("smolvla-tiny", "fp:1a2b")
        'smolvla-tiny'
        >>> portable_policy("/repo/results/ckpt/pretrained_model", "sha256:8a07", root=Path("/repo"))
        'results/ckpt/pretrained_model'
        >>> portable_policy("/elsewhere/ckpt", "sha256:8a07", root=Path("/repo"))
        'sha256:8a07'
    """
    path = Path(policy)
    if not path.is_absolute():
        return policy
    root = (root or Path.cwd()).resolve()
    try:
        return str(path.relative_to(root))
    except ValueError:
        return policy_id


def relative_to_root(text: str, root: Path | None = None) -> str:
    """``text`` with every absolute path under ``root`` (default: the working directory) written relative to it.

        >>> relative_to_root("eebench eval --exits /repo/results/exits --tasks all", root=Path("/repo"))
        'eebench eval --exits results/exits --tasks all'
    """
    prefix = str((root or Path.cwd()).resolve()).rstrip("/") + "/"
    return text.replace(prefix, "") if prefix != "/" else text


def _scope_words(options: ScopeOptions, scope) -> str:
    words = ["--policy", portable_policy(scope.policy, scope.policy_id), "--exits", scope.exits_id,
             "--render", scope.render]
    if options.results:
        words += ["--results", relative_to_root(str(options.results))]
    return " ".join(shlex.quote(str(w)) for w in words)


def _pp(x) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{100 * x:.1f} pp"


def _range(values) -> str:
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return "no pairs to judge"
    lo, hi = min(values), max(values)
    return f"{100 * lo:.1f} pp" if abs(hi - lo) < 5e-4 else f"{100 * lo:.1f}-{100 * hi:.1f} pp"


def _wilson_half(n: int) -> float:
    from eebench.stats import wilson_interval

    low, high = wilson_interval(n / 2, n)
    return (high - low) / 2


def fold_scheme(episodes, folds: int = 5, repeats: int = 20) -> Any:
    """The report's held-out folds: ``folds`` (fewer when a task has fewer seeds, at least 2) over ``repeats``."""
    from eebench.heldout import FoldScheme

    fewest = int(episodes.groupby("task")["seed"].nunique().min()) if len(episodes) else 2
    return FoldScheme(folds=max(2, min(folds, fewest)), repeats=repeats)


def build_report(store: ResultsStore, benchmark: str, options: ScopeOptions, figures_dir: Path, folds: int = 5,
                 repeats: int = 20) -> Report:
    """Every part the store supports for the scope ``options`` chooses (figures saved under ``figures_dir``);
    held out over ``folds`` folds (at most the fewest seeds a task has) and ``repeats`` dealings."""
    from dataclasses import replace

    options = replace(options, mode="exits")
    scope = options.load(store, benchmark)
    scheme = fold_scheme(scope.episodes, folds, repeats)
    words = _scope_words(options, scope)
    builders: dict[str, Callable[[], tuple[dict, str, list[Path], str]]] = {
        "summary": lambda: _summary(store, benchmark, options),
        "heatmap": lambda: _heatmap(store, benchmark, options, scope, figures_dir),
        "pareto": lambda: _pareto(store, benchmark, options, figures_dir),
        "truncation": lambda: _truncation(store, benchmark, options, figures_dir),
        "ablation_kv": lambda: _kv(store, benchmark, options),
        "compose": lambda: _compose(store, benchmark, options, scheme),
        "best_held_out": lambda: _best(store, benchmark, options, scheme),
        "controllers": lambda: _controllers(store, benchmark, options, scheme, figures_dir),
        "realtime": lambda: _realtime(store, benchmark, options, figures_dir),
    }
    extra = {"compose": f" --held-out --folds {scheme.folds} --repeats {scheme.repeats}",
             "best_held_out": f" --held-out --folds {scheme.folds} --repeats {scheme.repeats}",
             "controllers": f" --folds {scheme.folds} --repeats {scheme.repeats}", "summary": " --vs full"}
    parts = []
    for spec in PARTS:
        part = Part(spec, f"eebench {spec.command} {benchmark} {words}{extra.get(spec.key, '')}")
        try:
            part.doc, part.markdown, part.figures, part.power = builders[spec.key]()
        except EEBenchError as err:
            part.missing = relative_to_root(str(err))
        part.runs = runs_behind(store, scope, spec)
        parts.append(part)
    policy = portable_policy(scope.policy, scope.policy_id)
    return Report(benchmark, policy, {"policy": policy, "policy_id": scope.policy_id,
                                            "exits_id": scope.exits_id, "render": scope.render,
                                            "step_limit": scope.step_limit, "full": list(scope.full),
                                            "folds": scheme.to_json()}, parts)


def runs_behind(store: ResultsStore, scope, spec: PartSpec) -> list[dict]:
    """The eval and profile runs whose rows a part reads: id, kind, date, git revision, weights, machine."""
    from eebench.store import NO_EXITS

    ids: set[int] = set()
    for mode in spec.modes:
        ep = store.episodes(benchmark=scope.benchmark, policy_id=scope.policy_id, render=scope.render, mode=mode,
                            step_limit=scope.step_limit, controller=None if spec.controllers else "static",
                            execution=None if spec.executions else "sync")
        ids |= set(int(x) for x in ep[ep["exits_id"].isin({scope.exits_id, NO_EXITS})]["run_id"])
    prof = store.profiles(policy_id=scope.policy_id, mode=None)  # the costs beside the success
    ids |= set(int(x) for x in prof[prof["exits_id"].isin({scope.exits_id, NO_EXITS})]["run_id"])
    runs = store.runs()
    runs = runs[runs["id"].isin(ids)].sort_values("id")
    return [{"id": int(r["id"]), "kind": r["kind"], "started_at": str(r["started_at"])[:19].replace("T", " "),
             "git_revision": (r["git_revision"] or "-")[:10], "policy_revision": r["policy_revision"] or "-",
             "exits_hash": (r["exits_hash"] or "-")[:10], "eebench": r["eebench_version"] or "-",
             "machine": _machine(r.get("host"), r.get("device"))}
            for _, r in runs.iterrows()]


def _machine(host, device) -> str:
    """``host (device)`` of a run, ``-`` where neither was recorded.

        >>> _machine("vm", "cpu"), _machine(None, None)
        ('vm (cpu)', '-')
    """
    host = host if isinstance(host, str) and host else None
    device = device if isinstance(device, str) and device else None
    if host and device:
        return f"{host} ({device})"
    return host or device or "-"


# ---- the parts --------------------------------------------------------------------------------

def _summary(store, benchmark, options):
    from eebench.analysis.document import records
    from eebench.analysis.tables import summary_markdown
    from eebench.stats import POWER_NOTE
    from eebench.summary import summary_table

    rows = records(summary_table(store, benchmark, "budget", options, vs="full"))
    doc = {"benchmark": benchmark, "vs": "full", "paired": POWER_NOTE, "rows": rows}
    power = (f"paired against the full budget on the same (task, seed): the pairs detect "
             f"{_range(r['vs_detectable'] for r in rows)} at 80% power (two-sided 5%)")
    return doc, summary_markdown(rows), [], power


def _heatmap(store, benchmark, options, scope, figures_dir):
    from eebench.plots.heatmap import heatmap_plot

    files = heatmap_plot(store, benchmark, options, figures_dir)
    cells = scope.episodes.groupby(["task", "budget"]).size()
    n = int(cells.min()) if len(cells) else 0
    power = (
        "each cell is one task at one budget, "
        f"{n}{'-' + str(int(cells.max())) if len(cells) and cells.max() != n else ''} "
        f"episodes: a rate near 50% has a 95% interval of about ±{100 * _wilson_half(n):.0f} pp; read cells as "
        "a map, not as verdicts"
    )
    return {"files": [str(f) for f in files]}, "", [f for f in files if f.suffix == ".png"], power


def _pareto(store, benchmark, options, figures_dir):
    from eebench.plots.pareto import pareto_plot

    files = pareto_plot(store, benchmark, "both", options, figures_dir)
    return ({"files": [str(f) for f in files]}, "", [f for f in files if f.suffix == ".png"],
            "error bars: 95% Wilson intervals of each budget's pooled success; differences between budgets are "
            "judged paired in the summary above")


def _truncation(store, benchmark, options, figures_dir):
    from eebench.analysis.tables import truncation_markdown
    from eebench.analysis.truncation import truncation_document

    doc = truncation_document(store, benchmark, options, figures_dir)
    power = (f"exits - truncation paired on the same (task, seed): the pairs detect "
             f"{_range(r['gap_detectable'] for r in doc['rows'])} at 80% power")
    return doc, truncation_markdown(doc), [Path(f) for f in doc["files"] if f.endswith(".png")], power


def _kv(store, benchmark, options):
    from eebench.analysis.kv import kv_document
    from eebench.analysis.tables import kv_markdown

    doc = kv_document(store, benchmark, options)
    power = (f"ΔSR paired on the same (task, seed): the pairs detect {_range(r['detectable'] for r in doc['rows'])} "
             "at 80% power")
    return doc, kv_markdown(doc), [], power


def _compose(store, benchmark, options, scheme):
    from eebench.analysis import compose as co
    from eebench.analysis.commands import eval_command
    from eebench.analysis.document import plain
    from eebench.analysis.tables import compose_markdown
    from eebench.budget import Budget
    from eebench.heldout import training_sets

    found = co.compose_in_store(store, benchmark, options)
    ep, full, joint = found.scope.episodes, found.scope.full, found.composition.joint
    select = co.selector(found, found.composition.rule, "gflops")
    lacking = co.tasks_lacking(ep, full, [joint])
    if lacking:
        raise EEBenchError(f"the joint budget {Budget(*joint)} has no episodes on {len(lacking[joint])} task(s) "
                           f"(evaluate it: {eval_command(found.context, [joint], 'exits', lacking[joint])})")
    held_note = ""
    try:  # the folds' joints need episodes too; without them the table is in-sample only, and says what to run
        folds = [j for j in dict.fromkeys(select(ep[~m]) for _, _, m in training_sets(ep, scheme)) if j != joint]
        missing = co.tasks_lacking(ep, full, folds)
    except EEBenchError as err:
        scheme, missing, held_note = None, {}, f" No held-out figure: {err}."
    if missing:
        tasks = sorted(set().union(*missing.values()))
        held_note = (
            f" No held-out figure: the folds' joint budgets {', '.join(str(Budget(*b)) for b in missing)} lack "
            f"episodes (evaluate them: {eval_command(found.context, list(missing), 'exits', tasks)})."
        )
        scheme = None
    doc = plain(co.compose_document(found, ep, "gflops", options.flops, scheme, select=select))
    detectable = _pp(doc["paired"]["detectable"])
    power = f"joint - base paired on the same (task, seed): the pairs detect {detectable} at 80% power"
    return doc, compose_markdown(doc) + held_note, [], power


def _best(store, benchmark, options, scheme):
    from eebench.analysis.document import plain
    from eebench.analysis.tables import best_markdown
    from eebench.select import best_document

    doc = plain(best_document(store, benchmark, options, scheme=scheme))
    power = (
        f"per-task best - full, paired on the same (task, seed): in-sample the pairs detect "
        f"{_pp(doc['in_sample']['vs_full']['detectable'])}, held out {_pp(doc['held_out']['vs_full']['detectable'])} "
        "at 80% power; the in-sample figure is chosen on the episodes it reports"
    )
    return doc, best_markdown(doc), [], power


def _controllers(store, benchmark, options, scheme, figures_dir):
    from eebench.analysis.document import plain
    from eebench.analysis.tables import controllers_markdown
    from eebench.controllers.compare import compare
    from eebench.plots.controllers import controllers_plot

    doc = plain(compare(store, benchmark, options, 1, scheme))
    files = controllers_plot(doc, figures_dir)
    doc["figures"] = [str(f) for f in files]
    power = (f"each row - {doc['reference'] or 'the held-out best static budget'}, paired per (task, seed): the pairs "
             f"detect {_range((r.get('vs_best_static') or {}).get('detectable') for r in doc['rows'])} at 80% power")
    return doc, controllers_markdown(doc), [f for f in files if f.suffix == ".png"], power


def _realtime(store, benchmark, options, figures_dir):
    from eebench.analysis.realtime import realtime_document
    from eebench.analysis.tables import realtime_markdown

    doc = realtime_document(store, benchmark, options, figures_dir)
    detectable = [p.get("detectable") for r in doc["rows"] for p in (r["vs_sync"], r["vs_full"]) if p]
    power = ("each budget paired against itself under sync and against the full budget under the same condition, "
             f"per (task, seed): the pairs detect {_range(detectable)} at 80% power")
    return doc, realtime_markdown(doc), [Path(f) for f in doc["files"] if f.endswith(".png")], power


# ---- writing ----------------------------------------------------------------------------------

CSS = """body{font-family:system-ui,sans-serif;max-width:72rem;margin:2rem auto;padding:0 1rem;color:#222}
h1{font-size:1.6rem}h2{font-size:1.25rem;margin-top:2.2rem;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6rem 0;font-size:.85rem}td,th{border:1px solid #ccc;padding:.2rem .45rem}
th{background:#f2f2f2}code,pre{background:#f6f6f6;font-size:.82rem}pre{padding:.5rem;white-space:pre-wrap}
img{max-width:100%;border:1px solid #eee}.missing{background:#fff4e5;padding:.5rem;border-left:4px solid #e69500}
.power{font-style:italic}details{margin:.4rem 0}"""


def _md_to_html(text: str) -> str:
    """The tables and paragraphs :mod:`eebench.analysis.tables` writes, as HTML."""
    out, rows = [], []

    def flush():
        if rows:
            head, body = rows[0], rows[1:]
            out.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in body)
                       + "</table>")
            rows.clear()

    for line in text.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= {"-"} for c in cells):
                rows.append(cells)
        else:
            flush()
            if line.strip():
                out.append(f"<p>{_inline(line)}</p>")
    flush()
    return "\n".join(out)


def _inline(text: str) -> str:
    parts = html.escape(text).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


def _runs_md(runs: list[dict]) -> str:
    from eebench.analysis.tables import _table

    return _table(["run", "kind", "started (UTC)", "git revision", "policy revision", "exits hash", "eebench",
                   "machine"],
                  [[str(r["id"]), r["kind"], r["started_at"], r["git_revision"], str(r["policy_revision"]),
                    r["exits_hash"], r["eebench"], r.get("machine", "-")] for r in runs]) if runs else "(no runs)"


def write_report(report: Report, out_dir: Path, html_name: str = "report.html") -> list[Path]:
    """``report.html`` (self-contained), ``report.md`` and each part's ``<key>.json`` / ``<key>.md`` under
    ``out_dir``."""
    import shutil

    out_dir.mkdir(parents=True, exist_ok=True)
    figures = out_dir / "figures"
    written: list[Path] = []
    weights_id = report.scope["policy_id"]
    weights = "" if report.policy == weights_id else f" ({weights_id})"
    title = f"eebench report: {report.policy}{weights} on {report.benchmark}"
    scope = report.scope
    head = (f"Scope: policy `{scope['policy']}` (weights `{scope['policy_id']}`), exits `{scope['exits_id']}`, look "
            f"`{scope['render']}`, step limit {scope['step_limit']}, full budget {tuple(scope['full'])}; held out: "
            f"{scope['folds']['split']}. Power: every comparison states the smallest true difference its design "
            "detects with 80% power in a two-sided 5% paired (McNemar) test.")
    md = [f"# {title}", "", head]
    body = [f"<h1>{html.escape(title)}</h1>", f"<p>{_inline(head)}</p>"]
    for part in report.parts:
        spec = part.spec
        md += ["", f"## {spec.title}", "", f"Command: `{part.command}`", ""]
        body += [
            f'<h2 id="{spec.key}">{html.escape(spec.title)}</h2>',
            f"<p>Command: <code>{html.escape(part.command)}</code></p>",
        ]
        if part.missing:
            md += [f"**Not in the store yet**: {part.missing}"]
            body += [f'<p class="missing"><b>Not in the store yet</b>: {html.escape(part.missing)}</p>']
        else:
            if part.markdown:
                md += [part.markdown, ""]
                body.append(_md_to_html(part.markdown))
            for fig in part.figures:
                figures.mkdir(exist_ok=True)
                target = figures / fig.name
                if fig.resolve() != target.resolve():
                    shutil.copyfile(fig, target)
                md += [f"![{fig.stem}](figures/{fig.name})", ""]
                data = base64.b64encode(fig.read_bytes()).decode()
                body.append(f'<p><img alt="{html.escape(fig.stem)}" src="data:image/png;base64,{data}"></p>')
            md += [f"*Power*: {part.power}"]
            body.append(f'<p class="power">Power: {html.escape(part.power)}</p>')
            (out_dir / f"{spec.key}.json").write_text(
                relative_to_root(json.dumps(part.doc, indent=2, allow_nan=False, default=str)) + "\n"
            )
            written.append(out_dir / f"{spec.key}.json")
            if part.markdown:
                (out_dir / f"{spec.key}.md").write_text(part.markdown + "\n")
                written.append(out_dir / f"{spec.key}.md")
        runs = _runs_md(part.runs)
        md += ["", "Runs behind it:", "", runs]
        body.append(f"<details><summary>Runs behind it ({len(part.runs)})</summary>{_md_to_html(runs)}</details>")
    # paths under the working directory are written relative to it: the files are read on other machines
    body = [b if b.startswith("<p><img") else relative_to_root(b) for b in body]
    page = (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(relative_to_root(title))}'
        f'</title><link rel="icon" href="data:,"><style>{CSS}</style></head><body>\n' + "\n".join(body)
        + "\n</body></html>\n"
    )
    (out_dir / html_name).write_text(page)
    (out_dir / "report.md").write_text(relative_to_root("\n".join(md)) + "\n")
    report.files = [out_dir / html_name, out_dir / "report.md", *written]
    return report.files
