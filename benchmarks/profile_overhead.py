"""Wrapper overhead and the paper's joint budgets, on one machine in one run.

For each real-size preset (random weights, real geometry):
* stock lerobot ``policy.predict_action_chunk`` vs eebench at the full budget: latency
  (interleaved repeats, target overhead <= 2%) and FLOPs (must be identical, both conventions);
* the paper's joint budget (smolvla-metaworld (8,8,3), smolvla-libero (16,24,3)) vs the full policy.

FLOPs are counted on the meta device (equal to real compute; see tests), latency on --device.

    PYTHONPATH=. python benchmarks/profile_overhead.py --repeats 3 --warmup 1
Writes results/benchmarks/profile_overhead.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from eebench.policies.exited import ExitedPolicy  # noqa: E402
from eebench.profiling import flops  # noqa: E402
from eebench.profiling.latency import percentile  # noqa: E402
from eebench.profiling.record import machine_info  # noqa: E402

JOINT = {"smolvla-metaworld": "8,8,3", "smolvla-libero": "16,24,3"}
PAPER_GFLOPS = {"smolvla-metaworld": 318.0, "smolvla-libero": 556.6}


def inputs(ep, device):
    batch = ep.sample_batch(1, lang_tokens=ep.loaded.preset.lang_tokens, seed=0)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0)).to(device)
    return batch, noise


def count_meta(name):
    ep = ExitedPolicy.load(name, meta=True)
    batch, noise = inputs(ep, "meta")
    full, joint = ep.full_budget, ep.budget(JOINT[name])

    def stock():
        return ep.policy.predict_action_chunk(batch, noise=noise)

    out = {}
    for key, fn, steps in [
        ("stock", stock, full.D),
        ("eebench_full", flops.budget_call(ep, full, batch, noise), full.D),
        ("joint", flops.budget_call(ep, joint, batch, noise), joint.D),
    ]:
        c = flops.count_flops(fn, steps=steps, meta=True)
        out[key] = {"profiler": c.profiler.total, "complete": c.complete.total}
    return out


def stats(xs):
    return {"median": statistics.median(xs), "p10": percentile(xs, 10), "p90": percentile(xs, 90), "n": len(xs)}


def time_real(name, device, repeats, warmup):
    ep = ExitedPolicy.load(name, device=device)
    batch, noise = inputs(ep, device)
    full, joint = ep.full_budget, ep.budget(JOINT[name])
    calls = {
        "stock": lambda: ep.policy.predict_action_chunk(batch, noise=noise),
        "eebench_full": lambda: ep.predict_action_chunk(batch, full, noise=noise),
        "joint": lambda: ep.predict_action_chunk(batch, joint, noise=noise),
    }
    cuda = device.startswith("cuda")
    samples = {k: [] for k in calls}
    with torch.no_grad():
        with torch.no_grad():
            a = calls["stock"]()
            b = calls["eebench_full"]()
        same_output = bool(torch.equal(a, b))
        for _ in range(warmup):
            for fn in calls.values():
                fn()
        for _ in range(repeats):  # interleaved, so drift hits every variant alike
            for key, fn in calls.items():
                if cuda:
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                fn()
                if cuda:
                    torch.cuda.synchronize()
                samples[key].append((time.perf_counter() - t0) * 1e3)
    return {k: stats(v) for k, v in samples.items()}, same_output


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--presets", nargs="*", default=list(JOINT))
    ap.add_argument("--out", default="results/benchmarks/profile_overhead")
    args = ap.parse_args()

    machine = machine_info(args.device)
    rows = []
    for name in args.presets:
        t0 = time.time()
        f = count_meta(name)
        t1 = time.time()
        lat, same = time_real(name, args.device, args.repeats, args.warmup)
        rows.append({"preset": name, "joint": JOINT[name], "flops": f, "latency_ms": lat, "same_output": same,
                     "count_s": t1 - t0, "time_s": time.time() - t1})
        print(json.dumps(rows[-1]), flush=True)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from _provenance import provenance, with_provenance

    prov = provenance("benchmarks/profile_overhead.py", sys.argv[1:])
    result = {"provenance": prov,
              "machine": machine, "device": args.device, "repeats": args.repeats, "warmup": args.warmup,
              "torch": torch.__version__, "rows": rows}
    out.with_suffix(".json").write_text(json.dumps(result, indent=2))

    g = 1e-9
    lines = [
        "# eebench profile: wrapper overhead and joint budgets",
        "",
        f"Machine: {machine['host']} ({machine['processor']}, {machine['cpu_count']} CPUs, torch threads "
        f"{machine['torch_threads']}, GPU {machine['gpu'] or 'none'}); device {args.device}; fp32; batch 1; "
        f"torch {torch.__version__}; {args.repeats} timed repeats after {args.warmup} warm-up, interleaved; "
        f"{platform.platform()}.",
        "FLOPs counted on the meta device (equal to real compute). Random weights, real geometry.",
        "",
        "## Wrapper overhead (full budget)",
        "",
        "| preset | stock GFLOPs (profiler / complete) | eebench GFLOPs (profiler / complete) | identical | "
        "stock ms median [p10-p90] | eebench ms median [p10-p90] | overhead | same actions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s, e, ls, le = (
            r["flops"]["stock"],
            r["flops"]["eebench_full"],
            r["latency_ms"]["stock"],
            r["latency_ms"]["eebench_full"],
        )
        lines.append(
            f"| {r['preset']} | {s['profiler'] * g:.2f} / {s['complete'] * g:.2f} | {e['profiler'] * g:.2f} / "
            f"{e['complete'] * g:.2f} | {'yes' if s == e else 'NO'} | {ls['median']:.0f} "
            f"[{ls['p10']:.0f}-{ls['p90']:.0f}] | "
            f"{le['median']:.0f} [{le['p10']:.0f}-{le['p90']:.0f}] | {100 * (le['median'] / ls['median'] - 1):+.1f}% | "
            f"{'yes' if r['same_output'] else 'no'} |"
        )
    lines += [
        "",
        "## Joint budget vs full policy",
        "",
        "| preset | budget | GFLOPs profiler (paper full) | GFLOPs complete | FLOPs ratio | ms median [p10-p90] | "
        "latency ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e, j, le, lj = (
            r["flops"]["eebench_full"],
            r["flops"]["joint"],
            r["latency_ms"]["eebench_full"],
            r["latency_ms"]["joint"],
        )
        lines.append(
            f"| {r['preset']} | full | {e['profiler'] * g:.2f} ({PAPER_GFLOPS[r['preset']]}) | "
            f"{e['complete'] * g:.2f} | 1.000 | "
            f"{le['median']:.0f} [{le['p10']:.0f}-{le['p90']:.0f}] | 1.000 |"
        )
        lines.append(
            f"| {r['preset']} | ({r['joint']}) | {j['profiler'] * g:.2f} | {j['complete'] * g:.2f} | "
            f"{j['profiler'] / e['profiler']:.3f} | {lj['median']:.0f} [{lj['p10']:.0f}-{lj['p90']:.0f}] | "
            f"{lj['median'] / le['median']:.3f} |"
        )
    lines.append("")
    out.with_suffix(".md").write_text("\n".join(with_provenance(lines, prov)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
