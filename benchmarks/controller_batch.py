"""Controllers' episodes per minute at batch 1 against batched (``eval --controller --batch-size``),
in one run, with every episode's row checked equal.

Each controller runs the same episodes (tasks, seeds, step limit, look) twice in this one process,
one torch thread (what a testbed build's worker has): one episode at a time, and ``--batch-size B``
episodes of a task stepped together, each choosing its own budgets, their runs batched
(:mod:`eebench.controllers.lockstep`). Each wall time is one ``eval --controller`` call, loading
the policy included (a few seconds, the same at both sizes; the envs are built by a warm-up). The
ratio of the wall times is what batching buys; how many
episodes keep their success, steps and budgets per chunk is reported beside it (a batched matmul's
round-off can move a long episode onto another trajectory, a static budget's too: ``static:V,A,D``
runs one through the same path for reference).

    $ MUJOCO_GL=egl python benchmarks/controller_batch.py          # the testbed's checkpoint and controllers
    $ MUJOCO_GL=egl python benchmarks/controller_batch.py --policy smolvla-tiny --tasks reach-v3 \\
          --controllers adaptive-steps --episodes 4 --max-steps 20 --batch 4

Default: the testbed build's checkpoint and exits, its full budget and its controllers at the 0.5 target cost
(``results/testbed/full/calibration.json``), on two of its tasks. Writes
results/benchmarks/controller_batch.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))



def _testbed() -> tuple[str | None, str | None, list[str]]:
    """The testbed build's checkpoint, exits and its controllers calibrated for a mean cost of 0.5."""
    root = Path("results/testbed/full")
    manifest, calibration = root / "build.json", root / "calibration.json"
    if not manifest.exists() or not calibration.exists():
        return None, None, []
    build = json.loads(manifest.read_text())
    specs = [d["spec"] for docs in json.loads(calibration.read_text()).values() for d in docs
             if d.get("target_cost") == 0.5]
    return build.get("checkpoint"), build.get("exits"), ["static:8,8,10", *specs]


def _run(args, spec: str, batch: int, results: Path, episodes: int | None = None,
         max_steps: int | None = None) -> tuple[float, object]:
    from eebench.controllers.eval import evaluate_controller
    from eebench.request import EvalRequest
    from eebench.store import ResultsStore

    req = EvalRequest(policy=args.policy, exits=args.exits, tasks=args.tasks, controller=spec,
                      episodes=episodes or args.episodes, max_steps=max_steps or args.max_steps, render="fast",
                      image_size=args.image_size, batch_size=batch, results=str(results))
    t0 = time.perf_counter()
    out = evaluate_controller(req, show_progress=False)
    wall = time.perf_counter() - t0
    with ResultsStore.open(results, create=False) as store:
        rows = store.episodes(controller=out["controller"])
    return wall, rows.sort_values(["task", "seed"]).reset_index(drop=True)


def main() -> None:
    import torch

    checkpoint, exits, specs = _testbed()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=checkpoint or "smolvla-tiny")
    ap.add_argument("--exits", default=exits if checkpoint else None)
    ap.add_argument("--controllers", default=";".join(specs) or "adaptive-steps;consistency-exit:rule=probe",
                    help="Controller specs, separated by ';'.")
    ap.add_argument("--tasks", default="push-v3,drawer-close-v3")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--note", default="", help="How busy the machine was (kept in the output).")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from eebench.controllers import parse_controller
    from eebench.controllers.base import short_name

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in args.controllers.split(";"):
            # warm-up: every batch slot's env built (a process keeps them), both paths run once
            _run(args, spec, args.batch, Path(tmp) / f"warm{len(rows)}.sqlite", episodes=args.batch, max_steps=5)
            walls, stored = {}, {}
            for batch in (1, args.batch):
                walls[batch], stored[batch] = _run(args, spec, batch, Path(tmp) / f"{len(rows)}-{batch}.sqlite")
            one, many = stored[1], stored[args.batch]
            if list(one["seed"]) != list(many["seed"]) or list(one["task"]) != list(many["task"]):
                raise SystemExit(f"{spec}: batch {args.batch} ran other episodes than batch 1")
            n = len(one)
            same = {c: int(sum(a == b for a, b in zip(one[c], many[c]))) for c in ("success", "steps", "chunk_budgets")}
            rows.append({"controller": spec, "label": short_name(parse_controller(spec).spec), "episodes": n,
                         "steps": int(one["steps"].sum()),
                         "wall_s": {str(b): round(w, 2) for b, w in walls.items()},
                         "episodes_per_min": {str(b): round(60 * n / w, 2) for b, w in walls.items()},
                         "speedup": round(walls[1] / walls[args.batch], 2),
                         "success_rate": {str(b): float(stored[b]["success"].mean()) for b in stored},
                         "same": same})
    from _provenance import portable, provenance, with_provenance

    prov = provenance("benchmarks/controller_batch.py", sys.argv[1:])
    doc = {"provenance": prov, "policy": portable(args.policy), "exits": portable(args.exits), "tasks": args.tasks,
           "episodes": args.episodes, "max_steps": args.max_steps, "look": f"fast@{args.image_size}",
           "batch": args.batch, "torch_threads": 1, "cpus": os.cpu_count(), "note": args.note, "rows": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "controller_batch.json").write_text(json.dumps(doc, indent=2) + "\n")
    b = args.batch
    lines = [
        "# Controllers at batch 1 and batched",
        "",
        f"`python benchmarks/controller_batch.py`: policy `{doc['policy']}`, tasks {args.tasks}, "
        f"{args.episodes} episodes per task, at most {args.max_steps} steps, look fast@{args.image_size}, "
        f"one process, 1 torch thread, {os.cpu_count()} CPUs{'; ' + args.note if args.note else ''}.",
        "",
        f"| controller | episodes | batch 1 s | batch {b} s | episodes/min 1 | episodes/min {b} | speedup "
        f"| success 1 / {b} | same success, steps, budgets |",
        "|---|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in rows:
        w, e, rate, same = r["wall_s"], r["episodes_per_min"], r["success_rate"], r["same"]
        lines.append(f"| {r['label']} | {r['episodes']} | {w['1']} | {w[str(b)]} | {e['1']} | {e[str(b)]} | "
                     f"{r['speedup']:.2f}x | {100 * rate['1']:.0f}% / {100 * rate[str(b)]:.0f}% | "
                     f"{same['success']}, {same['steps']}, {same['chunk_budgets']} of {r['episodes']} |")
    lines += ["", "Same: episodes whose success, step count or budgets per chunk agree at both sizes. An "
              "episode's decisions are the same on the same inputs (tests), but a batched matmul's round-off "
              "(~1e-7 per action) moves a long contact-rich episode onto another trajectory; a static budget's "
              "episodes (`static:`) do the same.", "",
              "Full specs: " + "; ".join(f"`{r['controller']}`" for r in rows), ""]
    (out / "controller_batch.md").write_text("\n".join(with_provenance(lines, prov)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
