"""The paper's FLOP figures against ours: Table "Base and joint configurations" and Table "KV cache
synthesis ablation", counted on the meta device (no compute, no memory; equal to real compute).

Every budget is one action-generation call at batch 1 (random weights, real geometry, the presets'
inputs), counted in three conventions by ``eebench.profiling.record.profile_budgets``:
``profiler`` (torch.profiler with_flops, the paper's tool), ``complete`` (FlopCounterMode with
SDPA counted) and ``fvcore`` (one FLOP per multiply-add). KV synthesis off = layers V < i <= A
run in full after the VLM exit.

    PYTHONPATH=. nice -n 19 python benchmarks/paper_flops.py
Writes results/benchmarks/paper_flops.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from eebench.profiling.record import machine_info, profile_budgets  # noqa: E402

# Table "Base and joint configurations": policy -> [(budget, paper GFLOPs)], base first
JOINT = {
    "smolvla-metaworld": [("16,16,10", 318.0), ("8,8,3", 173.0)],
    "smolvla-libero": [("32,32,10", 556.6), ("16,24,3", 406.3)],
    "pi05-libero": [("18,18,10", 5000.2), ("14,14,2", 3541.0)],
    "pi05-metaworld": [("18,18,10", 5000.2), ("14,16,2", 3733.2)],
}
# Table "KV cache synthesis ablation" (LIBERO): policy -> (A, D, {V: (VLM w/o, VLM w/, VLA w/o, VLA w/)})
ABLATION = {
    "smolvla-libero": (32, 10, {8: (86.3, 21.6, 559, 495), 16: (86.3, 43.1, 559, 516), 24: (86.3, 64.7, 559, 538)}),
    "pi05-libero": (18, 10, {6: (3939, 1094, 5213, 2368), 9: (3939, 1970, 5213, 3244), 12: (3939, 2845, 5213, 4119),
                             14: (3939, 3283, 5213, 4557), 16: (3939, 3648, 5213, 4894)}),
}


def _key(vad) -> str:
    return ",".join(str(x) for x in vad)


def run(policies) -> dict:
    """{policy: {"kv": {vad: record dict}, "no_kv": {vad: record dict}}}, each policy loaded once per setting."""
    out: dict = {}
    for policy in policies:
        vads = [v for v, _ in JOINT.get(policy, [])]
        abl = ABLATION.get(policy)
        if abl:
            a, d, rows = abl
            vads += [f"{v},{a},{d}" for v in rows]
        out[policy] = {}
        for setting, kv in (("kv", True), ("no_kv", False)):
            if setting == "no_kv" and not abl:
                continue
            t0 = time.perf_counter()
            wanted = vads if kv else [f"{v},{abl[0]},{abl[1]}" for v in abl[2]]
            recs = profile_budgets(policy, vads=wanted, device="meta", mode="exits" if kv else "no-kv-synthesis")
            out[policy][setting] = {_key(r.vad): r.to_dict() for r in recs}
            print(
                f"{policy} kv_synthesis={kv}: {len(recs)} budgets in {time.perf_counter() - t0:.0f} s", file=sys.stderr
            )
    return out


def _fvcore(rec) -> str:
    return "-" if rec.get("gflops_fvcore") is None else f"{rec['gflops_fvcore']:.1f}"


def _g(rec, conv, *path):
    x = rec["gflops_breakdown"][conv]
    for p in path:
        x = x[p]
    return x


def joint_table(data) -> list[str]:
    lines = [
        "| policy | (V,A,D) | ours, profiler convention | ours, complete | ours, fvcore | paper | ours / paper | "
        "ratio to full: ours profiler / complete / paper |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for policy, rows in JOINT.items():
        if policy not in data:
            continue
        recs = data[policy]["kv"]
        full_vad, full_paper = rows[0]
        full = recs[full_vad]
        for vad, paper in rows:
            r = recs[vad]
            lines.append(
                f"| {policy} | ({vad}) | {r['gflops_profiler']:.1f} | {r['gflops_full']:.1f} | "
                f"{_fvcore(r)} | {paper:.1f} | "
                f"{r['gflops_profiler'] / paper:.3f} | {r['gflops_profiler'] / full['gflops_profiler']:.3f} / "
                f"{r['gflops_full'] / full['gflops_full']:.3f} / {paper / full_paper:.3f} |"
            )
    return lines


def breakdown_table(data) -> list[str]:
    lines = [
        "| policy | (V,A,D) | convention | vision | backbone layers | VLM exit | KV synthesis | denoising (expert / "
        "exit / action io) | other | total |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for policy, rows in JOINT.items():
        if policy not in data:
            continue
        for vad, _ in rows:
            r = data[policy]["kv"][vad]
            for conv in ("profiler", "full", "fvcore"):
                if conv not in r["gflops_breakdown"]:  # a record counted before fvcore was (a --from-json render)
                    continue
                g = r["gflops_breakdown"][conv]
                dn = g["denoising"]
                lines.append(
                    f"| {policy} | ({vad}) | {'complete' if conv == 'full' else conv} | {g['vision']:.1f} | "
                    f"{g['backbone_layers']:.1f} | {g['vlm_exit']:.1f} | {g['kv_synthesis']:.1f} | {dn['total']:.1f} "
                    f"({dn['expert_layers']:.1f} / {dn['expert_exit']:.1f} / {dn['action_io']:.2f}) | "
                    f"{g['other']:.3f} | {g['total']:.1f} |"
                )
    return lines


def ablation_table(data, conv: str) -> list[str]:
    lines = [
        "| policy | V (A, D) | backbone layers w/o | w/ | paper VLM w/o | w/ | VLM exit | KV synthesis | VLA w/o | w/ "
        "| paper VLA w/o | w/ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for policy, (a, d, rows) in ABLATION.items():
        if policy not in data:
            continue
        for v, (p_vlm_wo, p_vlm_w, p_vla_wo, p_vla_w) in rows.items():
            vad = f"{v},{a},{d}"
            w, wo = data[policy]["kv"][vad], data[policy]["no_kv"][vad]
            tot = "gflops_profiler" if conv == "profiler" else "gflops_full"
            lines.append(
                f"| {policy} | {v} ({a}, {d}) | {_g(wo, conv, 'backbone_layers'):.1f} | "
                f"{_g(w, conv, 'backbone_layers'):.1f} | "
                f"{p_vlm_wo} | {p_vlm_w} | {_g(w, conv, 'vlm_exit'):.1f} | {_g(w, conv, 'kv_synthesis'):.2f} | "
                f"{wo[tot]:.1f} | {w[tot]:.1f} | {p_vla_wo} | {p_vla_w} |"
            )
    return lines


def markdown(data, command: str, seconds: float) -> str:
    any_rec = next(iter(next(iter(data.values()))["kv"].values()))
    m = any_rec["machine"]
    head = [
        "# The paper's FLOPs against eebench's count",
        "",
        f"Made by `{command}` in {seconds:.0f} s (eebench {any_rec['eebench_version']}, torch "
        f"{any_rec['torch_version']}, "
        f"{m['platform']}). Meta device: no compute; counts equal real compute (tests/test_profile_flops.py). "
        "Batch 1, one action-generation call, random weights at real geometry, the presets' inputs "
        "(smolvla-metaworld: 1 camera at 480 px, 48 prompt tokens; smolvla-libero: 2 cameras at 256 px, 13 tokens; "
        "pi0.5: 2 cameras (Meta-World: 1) + empty slots to 3 at 224 px, 200 prompt tokens). GFLOPs = 1e9 FLOPs.",
        "",
        "*Profiler convention* = the paper's tool, `torch.profiler(with_flops=True)` summed over operators: counts "
        "mm/addmm/bmm/baddbmm/mul/add (so eager text/expert attention, RMSNorm multiplies, residual adds), 0 for SDPA "
        "(SigLIP attention) and for the patch conv2d. *Complete* = `FlopCounterMode` with SDPA counted: matmuls, "
        "convolutions and attention, no element-wise arithmetic. *fvcore* = `fvcore.nn.FlopCountAnalysis` "
        "(eebench.profiling.modules): one FLOP per multiply-add, matmuls and norms, 0 for SDPA and the patch conv. "
        "How the three relate, operator by operator: results/benchmarks/flop_conventions.md.",
        "",
        "## Base and joint configurations",
        "",
    ]
    body = (
        joint_table(data)
        + ["", "Breakdown of the same calls (GFLOPs; denoising is all D steps):", ""]
        + breakdown_table(data)
    )
    body += ["", "## KV cache synthesis ablation (LIBERO)", "",
             "\"backbone layers\" = the backbone decoder layers that run (1..V with synthesis; 1..A without), "
             "the VLM exit (ET_V) and the synthesis (RMSNorm + k/v projections + RoPE of layers V < i <= A) "
             "separately; "
             "VLA = the whole call. Ours with (w/) and without (w/o) synthesis, beside the paper's.", "",
             "Profiler convention (the paper's):", ""] + ablation_table(data, "profiler")
    body += ["", "Complete count:", ""] + ablation_table(data, "full")
    return "\n".join(head + body) + "\n"


def main(argv=None) -> None:
    from _provenance import provenance, with_provenance

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", nargs="*", default=list(JOINT))
    ap.add_argument("--out", default="results/benchmarks/paper_flops")
    ap.add_argument(
        "--from-json", action="store_true", help="re-render the markdown from the existing .json (no counting)"
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.from_json:
        saved = json.loads(out.with_suffix(".json").read_text())
        md = markdown(saved["records"], saved["command"], saved["seconds"])
        if "provenance" in saved:
            md = "\n".join(with_provenance(md.split("\n"), saved["provenance"]))
        notes = Path(__file__).with_name("paper_flops_notes.md")
        if notes.exists():
            md += "\n" + notes.read_text()
        out.with_suffix(".md").write_text(md)
        print(md)
        return
    torch.set_num_threads(1)
    command = "PYTHONPATH=. nice -n 19 python benchmarks/paper_flops.py" + (
        "" if args.policies == list(JOINT) else " --policies " + " ".join(args.policies))
    t0 = time.perf_counter()
    data = run(args.policies)
    seconds = time.perf_counter() - t0
    out.parent.mkdir(parents=True, exist_ok=True)
    prov = provenance("benchmarks/paper_flops.py", sys.argv[1:] if argv is None else argv)
    md = "\n".join(with_provenance(markdown(data, command, seconds).split("\n"), prov))
    notes = Path(__file__).with_name("paper_flops_notes.md")
    if notes.exists():
        md += "\n" + notes.read_text()
    out.with_suffix(".md").write_text(md)
    out.with_suffix(".json").write_text(json.dumps(
        {"provenance": prov, "command": command, "seconds": seconds, "machine": machine_info("meta"),
         "paper_joint": JOINT,
         "paper_kv_ablation": {p: {"A": a, "D": d, "rows": {str(v): dict(zip(("vlm_wo", "vlm_w", "vla_wo", "vla_w"), r))
                                                             for v, r in rows.items()}}
                               for p, (a, d, rows) in ABLATION.items()},
         "records": data}, indent=1))
    print(md)


if __name__ == "__main__":
    main()
