"""How eebench's three FLOP conventions relate, per family, phase and operator: the profiler
convention (the paper's, ``torch.profiler``), the complete count (``FlopCounterMode``) and fvcore's
(``fvcore.nn.FlopCountAnalysis``, one FLOP per multiply-add), each counted on the same call.

Every policy is counted at its full budget, batch 1, on the meta device (real geometry, no
compute), with the presets' inputs: SmolVLA at Meta-World and LIBERO geometry, pi0.5 and pi0.

    PYTHONPATH=. nice -n 19 python benchmarks/flop_conventions.py
Writes results/benchmarks/flop_conventions.{md,json} (``--from-json`` re-renders the markdown alone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

POLICIES = ("smolvla-metaworld", "smolvla-libero", "pi05-libero", "pi0-libero")
CONVENTIONS = ("profiler", "complete", "fvcore")
PHASES = ("vision", "backbone_layers", "vlm_exit", "kv_synthesis", "expert_layers", "expert_exit", "action_io",
          "other")
# operator kinds, by the words their names hold (first match wins), in every convention's own names
KINDS = (
    ("attention", ("attention",)),
    ("matmul", ("mm", "matmul", "linear", "einsum")),
    ("convolution", ("conv",)),
    ("normalisation", ("norm",)),
    ("element-wise", ("mul", "add", "sub", "div")),
)
# why a kind counts differently, as each convention's rules say (checked against the counts below)
WHY = {
    "matmul": "a multiply-add is 2 FLOPs in the profiler and complete counts, 1 in fvcore's; complete also "
              "counts SDPA's matmuls (on meta SDPA runs as its math decomposition), which the profiler and fvcore "
              "count 0 (fvcore lists aten::scaled_dot_product_attention as unsupported); and fvcore's torch.jit "
              "trace drops work whose result nothing reads (dead-code elimination): pi0 and pi0.5 run the last "
              "backbone layer's attention output and MLP over the prefix, which nothing reads, so fvcore is under "
              "half the profiler count there (tests/test_profile_fvcore.py); lerobot's SmolVLA skips that work",
    "attention": "SDPA counted as one operator (complete, on CPU/GPU); the profiler and fvcore count 0",
    "convolution": "the patch embedding: complete counts it; the profiler counts 0 with string padding; fvcore "
                   "has no formula for aten::_convolution_mode (unsupported, 0)",
    "normalisation": "fvcore counts LayerNorm (5 FLOPs per element); RMSNorm is element-wise arithmetic",
    "element-wise": "only the profiler counts aten::mul and aten::add (RMSNorm, RoPE, residuals, Euler steps)",
}


def kind(op: str) -> str:
    name = op.replace("aten::", "").replace("aten.", "")
    for label, words in KINDS:
        if any(w in name for w in words):
            return label
    return "other"


def count(policy: str) -> dict:
    """The three conventions of one call at the full budget: totals, per phase and per operator kind (FLOPs)."""
    import torch

    from eebench.policies.exited import ExitedPolicy
    from eebench.profiling import flops
    from eebench.profiling.modules import count_modules

    ep = ExitedPolicy.load(policy, meta=True)
    budget = ep.full_budget
    batch = ep.sample_batch(1, lang_tokens=ep.default_lang_tokens, seed=0)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0)).to("meta")
    two = flops.count_budget(ep, budget, batch, noise)
    mods = count_modules(ep, budget, batch, noise)
    found = {"profiler": two.profiler, "complete": two.complete, "fvcore": mods.breakdown}
    out = {"budget": budget.as_list(), "family": ep.loaded.family, "conventions": {}}
    for conv, b in found.items():
        kinds: dict[str, int] = {}
        for op, n in b.by_op.items():
            kinds[kind(op)] = kinds.get(kind(op), 0) + n
        out["conventions"][conv] = {"total": b.total, "phases": {p: getattr(b, p) for p in PHASES},
                                    "kinds": kinds, "by_op": dict(b.by_op)}
    out["fvcore_unsupported"] = mods.unsupported
    return out


def _g(n: int) -> str:
    return f"{n * 1e-9:.1f}"


def markdown(data: dict, prov: dict, seconds: float, versions: str) -> str:
    from _provenance import made_by

    lines = [
        "# FLOP conventions: profiler, complete and fvcore on the same call",
        "",
        f"{made_by(prov)} Counting took {seconds:.0f} s ({versions}). Each policy at its full budget, batch 1, "
        "one action-generation call on the meta device (real geometry, random weights, the presets' inputs). "
        "GFLOPs = 1e9 FLOPs.",
        "",
        "- *profiler*: `torch.profiler(with_flops=True)` summed over operators, the paper's convention.",
        "- *complete*: `torch.utils.flop_counter.FlopCounterMode`, SDPA counted on CPU as on GPU.",
        "- *fvcore*: `fvcore.nn.FlopCountAnalysis` over a `torch.jit` trace; one fused multiply-add is one FLOP, "
        "as in papers that cite fvcore.",
        "",
        "## Totals",
        "",
        "| policy | (V,A,D) | profiler | complete | fvcore | fvcore / complete | fvcore / profiler |",
        "|---|---|---|---|---|---|---|",
    ]
    for policy, d in data.items():
        c = {k: v["total"] for k, v in d["conventions"].items()}
        lines.append(f"| {policy} | ({','.join(map(str, d['budget']))}) | {_g(c['profiler'])} | {_g(c['complete'])} | "
                     f"{_g(c['fvcore'])} | {c['fvcore'] / c['complete']:.3f} | {c['fvcore'] / c['profiler']:.3f} |")
    lines += ["", "## Per phase (GFLOPs: profiler / complete / fvcore)", "",
              "| policy | " + " | ".join(p.replace("_", " ") for p in PHASES) + " |",
              "|---|" + "---|" * len(PHASES)]
    for policy, d in data.items():
        cells = [" / ".join(_g(d["conventions"][c]["phases"][p]) for c in CONVENTIONS) for p in PHASES]
        lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    lines += ["", "## Per operator kind (GFLOPs: profiler / complete / fvcore), and why they differ", "",
              "| policy | kind | profiler | complete | fvcore | why |", "|---|---|---|---|---|---|"]
    for policy, d in data.items():
        labels = sorted({k for c in CONVENTIONS for k in d["conventions"][c]["kinds"]})
        for label in labels:
            n = [d["conventions"][c]["kinds"].get(label, 0) for c in CONVENTIONS]
            lines.append(f"| {policy} | {label} | {' | '.join(_g(x) for x in n)} | {WHY.get(label, '')} |")
    lines += ["", "## What fvcore counts as 0 (unsupported operators, occurrences in the call)", ""]
    for policy, d in data.items():
        compute = [op for op in sorted(d["fvcore_unsupported"]) if kind(op) not in ("element-wise", "other")]
        ops = ", ".join(f"`{op}` x{d['fvcore_unsupported'][op]}" for op in compute)
        lines.append(f"- {policy}: {ops or 'no matmul, attention, convolution or norm'}; plus "
                     f"{len(d['fvcore_unsupported']) - len(compute)} element-wise or data operator kinds.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", nargs="*", default=list(POLICIES))
    ap.add_argument("--out", default="results/benchmarks/flop_conventions")
    ap.add_argument("--from-json", action="store_true",
                    help="re-render the markdown from the existing .json (no counting)")
    args = ap.parse_args(argv)
    if args.from_json:
        saved = json.loads(Path(args.out).with_suffix(".json").read_text())
        md = markdown(saved["records"], saved["provenance"], saved["seconds"], saved["versions"])
        Path(args.out).with_suffix(".md").write_text(md)
        print(md)
        return
    import torch
    from _provenance import provenance

    torch.set_num_threads(1)
    prov = provenance("benchmarks/flop_conventions.py", sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    data = {}
    for policy in args.policies:
        t = time.perf_counter()
        data[policy] = count(policy)
        print(f"{policy}: counted in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    seconds = time.perf_counter() - t0
    from importlib.metadata import version

    versions = f"torch {torch.__version__}, fvcore {version('fvcore')}, transformers {version('transformers')}"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"provenance": prov, "seconds": seconds, "versions": versions,
                                                    "records": data}, indent=1))
    md = markdown(data, prov, seconds, versions)
    out.with_suffix(".md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
