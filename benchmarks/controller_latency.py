"""Per-chunk CPU latency of adaptive-steps with and without shared computation, against static budgets.

On a real-size preset (random weights, real geometry; default smolvla-metaworld), one action
chunk (one observation, one noise draw), in one run with interleaved repeats:

* static (V, A, 2) and static (V, A, 10) (the full budget): one ``predict_action_chunk`` each;
* adaptive-steps (ladder 1-2-10) on a chunk it accepts at D = 2 and on one it takes to D = 10
  (threshold 1e9 and 0: the two ends of what a threshold can do), each with its runs shared
  (``ExitedPolicy.chunk``, what ``eval --controller`` runs) and naive (every run a fresh
  ``predict_action_chunk``, what controllers ran before);
* adaptive-steps ``rule=look-ahead`` shared, at the same two ends.

Reported as ratios to static D = 10 from the same run; absolute CPU times are this machine's only.
Every chunk is also checked bit for bit: shared == naive actions.

    PYTHONPATH=. python benchmarks/controller_latency.py --repeats 3
Writes results/benchmarks/controller_latency.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from eebench.controllers import parse_controller  # noqa: E402
from eebench.policies.exited import ExitedPolicy  # noqa: E402
from eebench.profiling.latency import percentile  # noqa: E402
from eebench.profiling.record import machine_info  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="smolvla-metaworld")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--note", default="", help="How busy the machine was (kept in the output).")
    args = ap.parse_args()

    ep = ExitedPolicy.load(args.preset)
    batch = ep.sample_batch(1, lang_tokens=ep.loaded.preset.lang_tokens, seed=0)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
    full = ep.full_budget
    d2 = ep.budget(f"{full.V},{full.A},2")

    def static(budget):
        return lambda: ep.predict_action_chunk(batch, budget, noise=noise)

    def controlled(spec: str, shared: bool):
        controller = parse_controller(spec).bind(ep)

        def call():
            if shared:
                with ep.chunk(batch, noise) as c:
                    return controller.act(None, c.run)
            return controller.act(None, lambda b: ep.predict_action_chunk(batch, b, noise=noise))

        return call

    cases = {
        "static D=2": static(d2),
        "static D=10 (full)": static(full),
        "adaptive-steps at D=2, shared": controlled("adaptive-steps:threshold=1e9", True),
        "adaptive-steps at D=2, naive": controlled("adaptive-steps:threshold=1e9", False),
        "adaptive-steps at D=10, shared": controlled("adaptive-steps:threshold=0", True),
        "adaptive-steps at D=10, naive": controlled("adaptive-steps:threshold=0", False),
        "look-ahead at D=1, shared": controlled("adaptive-steps:threshold=1e9,rule=look-ahead", True),
        "look-ahead at D=10, shared": controlled("adaptive-steps:threshold=0,rule=look-ahead", True),
    }
    with torch.no_grad():
        for name in ("at D=2", "at D=10"):  # shared and naive execute the same actions
            (a, b1), (n, b2) = cases[f"adaptive-steps {name}, shared"](), cases[f"adaptive-steps {name}, naive"]()
            assert b1 == b2 and torch.equal(a, n), name
        for _ in range(args.warmup):
            for fn in cases.values():
                fn()
        times = {k: [] for k in cases}
        for _ in range(args.repeats):  # interleaved: a busy spell hits every case alike
            for k, fn in cases.items():
                t0 = time.perf_counter()
                fn()
                times[k].append((time.perf_counter() - t0) * 1e3)
    ref = statistics.median(times["static D=10 (full)"])
    rows = [{"case": k, "median_ms": statistics.median(v), "p10_ms": percentile(v, 10), "p90_ms": percentile(v, 90),
             "ratio_to_full": statistics.median(v) / ref, "n": len(v)} for k, v in times.items()]
    from _provenance import provenance, with_provenance

    prov = provenance("benchmarks/controller_latency.py", sys.argv[1:])
    doc = {"provenance": prov, "preset": args.preset, "full_budget": full.as_list(), "repeats": args.repeats,
           "warmup": args.warmup, "threads": torch.get_num_threads(), "machine": machine_info("cpu"), "note": args.note,
           "rows": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "controller_latency.json").write_text(json.dumps(doc, indent=2))
    lines = [
        f"# Per-chunk CPU latency: adaptive-steps shared vs naive ({args.preset})",
        "",
        f"`PYTHONPATH=. python benchmarks/controller_latency.py --repeats {args.repeats}`; one run, "
        f"{args.repeats} interleaved repeats after {args.warmup} warm-up, {torch.get_num_threads()} torch threads. "
        f"Ratios are to static D=10 (the full budget {tuple(full.as_list())}) measured in the same run.",
        "",
    ]
    if args.note:
        lines += [f"Machine: {args.note}", ""]
    lines += ["| case | median ms | p10-p90 ms | ratio to full |", "|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['median_ms']:.0f} | {r['p10_ms']:.0f}-{r['p90_ms']:.0f} | {r['ratio_to_full']:.2f} |"
              for r in rows]
    (out / "controller_latency.md").write_text("\n".join(with_provenance(lines, prov)) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
