"""Episode throughput of ``--execution async`` and ``rtc`` against ``sync``, as ratios from one run.

The same episodes (tasks, seeds, step limit, look, budgets) run three times in this one process,
one torch thread (what a testbed build's worker has), each one ``eebench eval`` call into a fresh
store: ``sync``, ``async`` and ``rtc`` at one latency model (``--latency``, default ``ms:80``: 7
control steps late at Meta-World's 80 Hz). The simulator is frozen during inference under every
mode, so a mode's cost is its own work: ``async`` runs the same number of chunks as ``sync`` when
no chunk is stale (``d <= s``), ``rtc`` adds the guidance (one autograd step per velocity, no
backward pass through the network) and cannot share a chunk's first velocity. A warm-up call of
each mode builds the envs and imports first. Each wall time includes loading the policy (a few
seconds, the same for every mode).

    $ MUJOCO_GL=egl python benchmarks/realtime_throughput.py          # testbed checkpoint, testbed size
    $ MUJOCO_GL=egl python benchmarks/realtime_throughput.py --policy smolvla-tiny --tasks reach-v3 \\
          --episodes 2 --max-steps 20 --latency ms:40

Default: the testbed build's checkpoint (else smolvla-tiny) at its full budget on two of its tasks,
10 episodes each, 300 steps. Writes results/benchmarks/realtime_throughput.{json,md}.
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

from _testbed import default_policy  # noqa: E402

MODES = ("sync", "async", "rtc")


def _run(args, mode: str, results: Path, episodes: int | None = None, max_steps: int | None = None):
    from eebench.evaluate import evaluate
    from eebench.request import EvalRequest
    from eebench.store import ResultsStore

    req = EvalRequest(policy=args.policy, tasks=args.tasks, vads=list(args.vad or []),
                      episodes=episodes or args.episodes, max_steps=max_steps or args.max_steps, render="fast",
                      image_size=args.image_size,
                      results=str(results), execution=mode, latency=None if mode == "sync" else args.latency)
    t0 = time.perf_counter()
    evaluate(req, show_progress=False)
    wall = time.perf_counter() - t0
    with ResultsStore.open(results, create=False) as store:
        rows = store.episodes(execution=mode)
    return wall, rows


def main() -> None:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=default_policy())
    ap.add_argument("--tasks", default="push-v3,drawer-close-v3")
    ap.add_argument("--vad", action="append", help="Budget V,A,D (repeatable); default the full budget.")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--latency", default="ms:80")
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--note", default="", help="How busy the machine was (kept in the output).")
    args = ap.parse_args()
    torch.set_num_threads(1)
    walls, stored = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in MODES:  # warm-up: envs built, every path imported and run once
            _run(args, mode, Path(tmp) / f"warm-{mode}.sqlite", episodes=1, max_steps=20)
        for mode in MODES:
            walls[mode], stored[mode] = _run(args, mode, Path(tmp) / f"{mode}.sqlite")
    n = len(stored["sync"])
    rows = []
    for mode in MODES:
        df = stored[mode]
        delays = [d for text in df["chunk_delays"].dropna() for d in json.loads(text)[1:]]
        rows.append({"mode": mode, "episodes": len(df), "steps": int(df["steps"].sum()),
                     "wall_s": round(walls[mode], 2), "episodes_per_min": round(60 * len(df) / walls[mode], 2),
                     "throughput_vs_sync": round(walls["sync"] / walls[mode], 3),
                     "success_rate": float(df["success"].mean()),
                     "median_delay": sorted(delays)[len(delays) // 2] if delays else 0})
    doc = {"policy": args.policy, "tasks": args.tasks, "budgets": args.vad or ["full"], "episodes": args.episodes,
           "max_steps": args.max_steps, "look": f"fast@{args.image_size}", "latency": args.latency, "torch_threads": 1,
           "cpus": os.cpu_count(), "note": args.note, "rows": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "realtime_throughput.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = [
        "# Episode throughput of async and rtc against sync",
        "",
        f"`python benchmarks/realtime_throughput.py`: policy `{Path(args.policy).name}`, tasks {args.tasks}, "
        f"{args.episodes} episodes per task, at most {args.max_steps} steps, look fast@{args.image_size}, "
        f"latency {args.latency}, one process, 1 torch thread, {os.cpu_count()} CPUs"
        f"{'; ' + args.note if args.note else ''}; {n} episodes per mode.",
        "",
        "| mode | episodes | steps | wall s | episodes/min | throughput / sync | success | median d |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['mode']} | {r['episodes']} | {r['steps']} | {r['wall_s']} | {r['episodes_per_min']} | "
                     f"{r['throughput_vs_sync']:.2f}x | {100 * r['success_rate']:.0f}% | {r['median_delay']} |")
    lines += ["", "Throughput / sync: sync's wall time over the mode's, for the same episodes (an episode that "
              "ends at its first success takes fewer steps: the steps column says how much work each mode did).", ""]
    (out / "realtime_throughput.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
