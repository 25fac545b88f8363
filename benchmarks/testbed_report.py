"""Write the testbed's measured tables (success per task and budget, time per stage) as markdown.

    $ python benchmarks/testbed_report.py                      # after `eebench testbed build`
    $ python benchmarks/testbed_report.py --config ci --results /tmp/store.sqlite

Reads only ``results/testbed/<config>/build.json``, the results store and the report stage's
tables (``results/testbed/<config>/report/*.md``: ``ablation truncation``, ``ablation kv``,
``compose``, ``best --held-out``, ``controllers``); writes ``results/testbed_<config>.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

from eebench.budget import Budget
from eebench.store import ResultsStore
from eebench.summary import budget_label, load_scope, order_budgets, wilson_interval


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="full")
    parser.add_argument("--root", default="results/testbed")
    parser.add_argument("--results", default=None)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()

    manifest = json.loads((Path(args.root) / args.config / "build.json").read_text())
    store = ResultsStore.open(args.results, create=False)
    eval_out = manifest["stages"]["eval"]["output"]
    scope = load_scope(store, "metaworld", manifest["checkpoint"], eval_out["exits_id"], eval_out["render"], None)
    episodes = scope.episodes
    full = scope.full
    budgets = order_budgets(
        sorted({tuple(int(x) for x in b) for b in episodes[["V", "A", "D"]].itertuples(index=False)}), full
    )
    groups = {t: g for t, g in zip(episodes["task"], episodes["group"])}
    order = {"easy": 0, "medium": 1, "hard": 2, "very_hard": 3}
    tasks = sorted(groups, key=lambda t: (order.get(groups[t], 9), t))

    lines = [f"# Testbed `{args.config}`: success per task and budget", ""]
    cfg = manifest["config"]
    seed = cfg.get("seed", 1000)
    lines.append(
        f"Policy `smolvla-testbed` trained from scratch ({cfg['train_steps']} steps, batch {cfg['train_batch']}) on "
        f"{cfg['demos_per_task']} scripted-expert demos per task (seeds 0-{cfg['demos_per_task'] - 1}), exits "
        "distilled "
        f"{cfg['distil_steps']} steps; evaluated on held-out seeds {seed}-{seed + cfg['eval_episodes'] - 1} "
        f"({cfg['eval_episodes']} episodes per task and budget, at most {cfg['eval_max_steps']} steps, look "
        f"{eval_out['render']}). Machine: {platform.machine()}, 2 CPU cores. Made by `eebench testbed build"
        f"{'' if args.config == 'full' else ' --config ' + args.config}` then `python benchmarks/testbed_report.py`."
    )
    lines.append("")
    header = "| budget | mean | " + " | ".join(f"{t.removesuffix('-v3')} ({groups[t]})" for t in tasks) + " |"
    lines += [header, "|" + "---|" * (len(tasks) + 2)]
    best = {}
    for b in budgets:
        rows = episodes[(episodes["V"] == b[0]) & (episodes["A"] == b[1]) & (episodes["D"] == b[2])]
        per_task = rows.groupby("task")["success"].mean()
        for t, rate in per_task.items():
            if rate > best.get(t, (-1, None))[0]:
                best[t] = (rate, b)
        mean = rows["success"].mean()
        lo, hi = wilson_interval(int(rows["success"].sum()), len(rows))
        cells = [f"{100 * per_task.get(t, float('nan')):.0f}" for t in tasks]
        label = budget_label(b, full)
        name = label if label.startswith("(") else f"{label} {Budget(*b)}"
        lines.append(f"| {name} | {100 * mean:.1f} [{100 * lo:.0f}-{100 * hi:.0f}] | "
                     + " | ".join(cells) + " |")
    lines.append("")
    full_rows = episodes[(episodes["V"] == full[0]) & (episodes["A"] == full[1]) & (episodes["D"] == full[2])]
    full_rate = full_rows.groupby("task")["success"].mean()
    oracle = sum(best[t][0] for t in tasks) / len(tasks)
    beaten = [t for t in tasks if best[t][0] > full_rate[t]]
    rates = episodes.groupby(["task", "V", "A", "D"])["success"].mean()
    # every budget but the full one runs fewer layers or steps, so any other budget is cheaper
    tied = [t for t in tasks if t not in beaten and any(
        rates[(t, *b)] == full_rate[t] for b in budgets if b != full and (t, *b) in rates.index)]
    lines.append(
        f"Full budget {Budget(*full)}: {100 * full_rows['success'].mean():.1f}% mean success. Each task at its own "
        f"best budget (the paper's oracle): {100 * oracle:.1f}%. Another budget beats the full one on "
        f"{len(beaten)}/{len(tasks)} tasks ({', '.join(t.removesuffix('-v3') for t in beaten) or 'none'}) and a "
        f"cheaper budget equals it on {len(tied)} more. Success in %, mean with its 95% Wilson interval. The "
        "oracle is in-sample (chosen and reported on the same episodes); its held-out figure is below."
    )
    lines += analysis_sections(Path(args.root) / args.config / "report", manifest)
    lines += ["", "### Time per stage", "", "| stage | seconds |", "|---|---|"]
    seconds = {}
    for name, stage in manifest["stages"].items():
        # a stage that found its work done takes ~0 s; report the call that did the work
        seconds[name] = max(stage.get("calls_s", [stage["seconds"]]))
    demos_meta = Path(manifest["stages"]["demos"]["output"]) / "eebench.json"
    if demos_meta.exists():  # the demos' own record of how long collecting and writing took
        meta = json.loads(demos_meta.read_text())
        seconds["demos"] = max(seconds["demos"], meta.get("collect_s", 0) + meta.get("write_s", 0))
    for name, value in seconds.items():
        lines.append(f"| {name} | {value:.0f} |")
    lines += [f"| total | {sum(seconds.values()):.0f} ({sum(seconds.values()) / 60:.1f} min) |", ""]
    out = Path(args.out or f"results/testbed_{args.config}.md")
    out.write_text("\n".join(lines) + "\n")
    print(out.read_text())


# The report stage's tables (eebench/analysis/tables.py), in the paper's order, and the command behind each.
SECTIONS = (
    ("truncation", "Early exits vs layer truncation (RQ3)", "eebench ablation truncation metaworld"),
    ("ablation_kv", "KV-cache synthesis ablation", "eebench ablation kv metaworld"),
    ("compose", "Base and joint budget (RQ1)", "eebench compose metaworld"),
    ("best_held_out", "Each task at its own best budget, in-sample and held-out (RQ2)",
     "eebench best metaworld --held-out"),
    ("controllers", "Compute controllers against static budgets and selections", "eebench controllers metaworld"),
)


def analysis_sections(reports: Path, manifest: dict) -> list[str]:
    """One section per analysis table the build's report stage wrote (none if it did not run)."""
    lines = []
    for name, title, command in SECTIONS:
        table = reports / f"{name}.md"
        if not table.exists():
            continue
        lines += ["", f"### {title}", "", f"`{command}` (its JSON: `{reports / (name + '.json')}`):", "",
                  table.read_text().rstrip()]
        if name == "truncation":
            lines += [""] + [f"![exits vs truncation]({f})" for f in manifest.get("plots", []) if "truncation_" in f]
        if name == "controllers":
            lines += [""] + [f"![controllers]({f})" for f in manifest.get("plots", []) if "controllers_" in f]
    return lines


if __name__ == "__main__":
    main()
