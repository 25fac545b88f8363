"""Per-chunk latency of the paper's base and joint budgets (Table "Base and joint configurations"):
fp32 and bf16, eager and ``torch.compile``, on whatever device it is given.

    $ python benchmarks/gpu_latency.py                                   # the table's policies, first CUDA GPU
    $ python benchmarks/gpu_latency.py --device cpu --policies smolvla-tiny --repeats 3 --compile-backend eager
    $ python benchmarks/gpu_latency.py --policies smolvla-libero --budgets "32,32,10;16,24,3;8,32,10"

One action chunk is one ``predict_action_chunk`` at batch 1 with the preset's inputs (random
weights: latency does not depend on their values), timed by ``eebench.profiling.latency``:
CUDA events around each call and a synchronisation after it on a GPU, ``perf_counter`` on CPU
(the same code path, so the CPU run in the test suite keeps it from rotting). ``torch.compile``
wraps the whole call; its compilation happens in the warm-up calls, never in the timed ones, and
its output is checked against the eager call's on the same noise (max |difference| in the JSON).
Every policy is built once; each dtype casts it once. Writes ``gpu_latency.{md,json}`` under
``--out`` (default results/benchmarks), with the device's name; absolute times mean something
only on a GPU with nothing else running, ratios (joint / base) on any device.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from paper_flops import JOINT  # noqa: E402  (the table's budgets, base first, with the paper's GFLOPs)

# The table's latency column (seconds per action chunk, the paper's GPU) by (policy, budget).
PAPER_LATENCY_S = {
    ("smolvla-libero", "32,32,10"): 0.798, ("smolvla-libero", "16,24,3"): 0.159,
    ("smolvla-metaworld", "16,16,10"): 0.397, ("smolvla-metaworld", "8,8,3"): 0.081,
    ("pi05-libero", "18,18,10"): 0.537, ("pi05-libero", "14,14,2"): 0.095,
    ("pi05-metaworld", "18,18,10"): 0.522, ("pi05-metaworld", "14,16,2"): 0.132,
}
# Budgets for presets outside the table (the test suite's tiny run): full first, then a joint one.
EXTRA = {"smolvla-tiny": ["8,8,10", "4,6,3"], "smolvla-testbed": ["8,8,10", "4,6,3"], "pi05-tiny": ["4,4,10", "2,2,2"]}
DTYPES = ("float32", "bfloat16")


def budgets_of(policy: str, given: list[str] | None = None) -> list[str]:
    if given:
        return given
    if policy in JOINT:
        return [vad for vad, _ in JOINT[policy]]
    if policy in EXTRA:
        return EXTRA[policy]
    raise SystemExit(f"no budgets for {policy!r}: choose from {', '.join([*JOINT, *EXTRA])}")


def device_name(device: str) -> str:
    import torch

    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return (
        f"CPU {platform.processor() or platform.machine()} ({os.cpu_count()} cores, {torch.get_num_threads()} threads)"
    )


def measure(policy: str, device: str, dtypes, compiles, backend: str, repeats: int, warmup: int,
            budgets: list[str] | None = None) -> list[dict]:
    """One row per (budget, dtype, compiled): latency summary in ms, and compiled-vs-eager agreement."""
    import torch

    from eebench.policies.exited import ExitedPolicy
    from eebench.profiling import flops, latency

    ep = ExitedPolicy.load(policy, device=device)
    preset = ep.loaded.preset
    batch = ep.sample_batch(1, lang_tokens=preset.lang_tokens if preset else None, seed=0)
    batch = {k: v.to(device) if hasattr(v, "to") else v for k, v in batch.items()}
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0)).to(device)
    rows = []
    for dtype in dtypes:
        if dtype != "float32":
            ep.adapter.cast(getattr(torch, dtype), ep.exits)
        for vad in budgets_of(policy, budgets):
            budget = ep.budget(vad)
            eager = flops.budget_call(ep, budget, batch, noise)
            with torch.no_grad():
                reference = eager().float()
            for compiled in compiles:
                call = eager
                compile_s = None
                if compiled:
                    torch._dynamo.reset()  # every budget compiles from scratch: no cache shared across rows
                    call = torch.compile(eager, backend=backend)
                    t0 = time.perf_counter()
                    with torch.no_grad():
                        out = call()  # the compilation, outside the timed calls
                    if device.startswith("cuda"):
                        torch.cuda.synchronize()
                    compile_s = time.perf_counter() - t0
                    diff = float((out.float() - reference).abs().max())
                else:
                    diff = 0.0
                lat = latency.time_call(call, repeats=repeats, warmup=warmup, device=device, by_phase=False)
                rows.append({"policy": policy, "vad": vad, "dtype": dtype, "compiled": compiled,
                             "backend": backend if compiled else None, "compile_s": compile_s,
                             "latency_ms": lat.summary(), "samples_ms": lat.samples,
                             "max_abs_diff_vs_eager": diff, "paper_s": PAPER_LATENCY_S.get((policy, vad))})
                print(f"{policy} ({vad}) {dtype}{' compiled' if compiled else ''}: "
                      f"{lat.median:.2f} ms median", file=sys.stderr, flush=True)
    del ep
    if device.startswith("cuda"):
        torch.cuda.empty_cache()
    return rows


def variant(row: dict) -> str:
    return ("fp32" if row["dtype"] == "float32" else "bf16") + (" compiled" if row["compiled"] else "")


def table(rows: list[dict]) -> list[str]:
    """One line per budget: median ms per variant, the paper's latency; then joint / base per policy."""
    variants = list(dict.fromkeys(variant(r) for r in rows))
    head = ["policy", "(V,A,D)", *(f"{v} ms" for v in variants), "paper ms"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "---:|" * (len(head) - 2)]
    by = {(r["policy"], r["vad"], variant(r)): r for r in rows}
    for policy in dict.fromkeys(r["policy"] for r in rows):
        vads = list(dict.fromkeys(r["vad"] for r in rows if r["policy"] == policy))
        for vad in vads:
            paper = PAPER_LATENCY_S.get((policy, vad))
            cells = [f"{by[policy, vad, v]['latency_ms']['median']:.2f}" for v in variants]
            lines.append(
                f"| {policy} | ({vad}) | "
                + " | ".join(cells)
                + f" | {'-' if paper is None else f'{paper * 1e3:.0f}'} |"
            )
        base, *joints = vads
        for vad in joints:
            ratios = [
                by[policy, vad, v]["latency_ms"]["median"] / by[policy, base, v]["latency_ms"]["median"]
                for v in variants
            ]
            pb, pj = PAPER_LATENCY_S.get((policy, base)), PAPER_LATENCY_S.get((policy, vad))
            paper = "-" if pb is None or pj is None else f"{pj / pb:.3f}"
            lines.append(
                f"| {policy} | ({vad}) / ({base}) | " + " | ".join(f"{x:.3f}" for x in ratios) + f" | {paper} |"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", default=",".join(JOINT), help="comma-separated presets")
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu")
    parser.add_argument("--dtypes", default="float32,bfloat16")
    parser.add_argument("--compile", default="off,on", help="off, on, or both (off,on)")
    parser.add_argument("--compile-backend", default="inductor", help="torch.compile backend (eager: tracing only)")
    parser.add_argument("--budgets", default=None,
                        help="V,A,D budgets separated by ';', the base first (default: the table's, or EXTRA's)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (CPU)")
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: no CUDA GPU is visible here; give --device cpu for the CPU run")
    dtypes = [d for d in args.dtypes.split(",") if d]
    if set(dtypes) - set(DTYPES):
        raise SystemExit(f"--dtypes: choose from {', '.join(DTYPES)}")
    compiles = [{"off": False, "on": True}[c] for c in args.compile.split(",") if c]
    policies = [p for p in args.policies.split(",") if p]
    budgets = args.budgets.split(";") if args.budgets else None
    for p in policies:
        budgets_of(p, budgets)  # every name checked before anything is built
    t0 = time.perf_counter()
    rows = [row for p in policies for row in measure(p, args.device, dtypes, compiles, args.compile_backend,
                                                     args.repeats, args.warmup, budgets)]
    from _provenance import command_line, provenance, with_provenance

    name = device_name(args.device)
    prov = provenance("benchmarks/gpu_latency.py", sys.argv[1:])
    meta = {"provenance": prov,
            "device": args.device, "device_name": name, "torch": torch.__version__, "repeats": args.repeats,
            "warmup": args.warmup, "compile_backend": args.compile_backend, "wall_s": time.perf_counter() - t0,
            "command": command_line("benchmarks/gpu_latency.py", sys.argv[1:])}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_latency.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [
        "# Per-chunk latency of the paper's base and joint budgets", "",
        f"`{meta['command']}` on **{name}**, torch {meta['torch']}: median of {args.repeats} calls after "
        f"{args.warmup} warm-up calls, batch 1, one action chunk per call; compiled with torch.compile "
        f"(backend {args.compile_backend}), compilation excluded. Ratio rows: joint / base.", "",
        *table(rows), "",
    ]
    (out / "gpu_latency.md").write_text("\n".join(with_provenance(lines, prov)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
