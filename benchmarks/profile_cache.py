"""The first and the repeated answer of ``eebench profile --device meta`` and ``eebench info`` (the FLOP-count
cache, eebench.profiling.cache), timed in one run as a user runs them: each command in a fresh process.

    $ python benchmarks/profile_cache.py                                  # smolvla-libero, the paper's joint budget
    $ python benchmarks/profile_cache.py --policy smolvla-tiny --vad 4,6,3

Each sequence starts from an empty ``$EEBENCH_HOME`` (a temporary directory): ``info`` twice;
then ``profile`` (the first count), the same ``profile`` again (from the cache), and once more with
``--no-cache`` (counted again). The repeated profile must return the same FLOPs as the first.
Writes results/benchmarks/profile_cache.{md,json}; the load average is recorded beside the
times, which are only comparable within one run (ratios).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def timed(args: list[str], home: str, results: str) -> tuple[float, str]:
    env = {**os.environ, "EEBENCH_HOME": home, "HF_HUB_OFFLINE": "1",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "eebench", *args, *(["--results", results] if args[0] == "profile" else [])],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
    )
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"eebench {' '.join(args)} failed: {out.stderr.strip()[-2000:]}")
    return wall, out.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="smolvla-libero")
    parser.add_argument("--vad", default="16,24,3")
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args()
    profile = ["profile", "--policy", args.policy, "--vad", args.vad, "--device", "meta", "--json"]
    info = ["info", "--policy", args.policy, "--json"]
    rows, load = [], [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        results = str(Path(tmp) / "profiles.sqlite")
        for name, sequence in (("info", [("first", info), ("repeated", info)]),
                               ("profile", [("first", profile), ("repeated", profile),
                                            ("--no-cache", [*profile, "--no-cache"])])):
            home = tempfile.mkdtemp(dir=tmp, prefix=f"{name}-home-")
            for when, command in sequence:
                wall, stdout = timed(command, home, results)
                doc = json.loads(stdout)
                recs = doc.get("records")
                rows.append({"command": name, "when": when, "wall_s": wall, "args": command,
                             "flops": [r["flops_profiler"] for r in recs] if recs else None,
                             "flops_from": [r["flops_from"] for r in recs] if recs else None})
                load.append(os.getloadavg()[0])
                print(f"{name} {when}: {wall:.1f} s", file=sys.stderr, flush=True)
    by = {(r["command"], r["when"]): r for r in rows}
    first, again, fresh = by["profile", "first"], by["profile", "repeated"], by["profile", "--no-cache"]
    if (
        again["flops"] != first["flops"]
        or set(again["flops_from"]) != {"cache"}
        or set(fresh["flops_from"]) != {"counted"}
    ):
        raise SystemExit(f"the cache did not answer with the first count's FLOPs: {first} / {again} / {fresh}")
    ratios = {
        "profile": first["wall_s"] / again["wall_s"],
        "info": by["info", "first"]["wall_s"] / by["info", "repeated"]["wall_s"],
    }
    from _provenance import provenance, with_provenance

    prov = provenance("benchmarks/profile_cache.py", sys.argv[1:])
    meta = {"provenance": prov,
            "policy": args.policy, "vad": args.vad, "cpus": os.cpu_count(), "machine": platform.machine(),
            "load_average_1min": load, "command": " ".join(["python", "benchmarks/profile_cache.py", *sys.argv[1:]])}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "profile_cache.json").write_text(json.dumps({"meta": meta, "rows": rows, "ratios": ratios}, indent=2))
    lines = [
        "# The first and the repeated answer of profile and info (FLOP-count cache)",
        "",
        f"`{meta['command']}`: `{' '.join(profile)}` and `{' '.join(info)}`, each run as a fresh process from an "
        f"empty $EEBENCH_HOME, {meta['cpus']} CPUs, 1-minute load average {min(load):.1f} to {max(load):.1f} "
        "during the run (other jobs shared the machine: compare ratios, not seconds).",
        "",
        "| command | run | wall s | FLOPs from |",
        "|---|---|---:|---|",
        *[
            f"| {r['command']} | {r['when']} | {r['wall_s']:.1f} | "
            f"{', '.join(sorted(set(r['flops_from']))) if r['flops_from'] else '-'} |"
            for r in rows
        ],
        "",
        f"Repeated profile: {ratios['profile']:.1f}x faster than the first count, the same FLOPs; repeated info: "
        f"{ratios['info']:.1f}x faster than the first.",
        "",
    ]
    (out / "profile_cache.md").write_text("\n".join(with_provenance(lines, prov)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
