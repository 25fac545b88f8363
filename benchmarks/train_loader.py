"""lerobot's dataset reader against eebench's column reader (eebench.lerobot_reader), in one run:
per sample, and in ``lerobot-train`` at the testbed build's settings.

    $ python benchmarks/train_loader.py                       # the build's demos, or 2 tasks x 10 demos made here
    $ python benchmarks/train_loader.py --dataset results/testbed/full/demos --steps 100

1. Read the same samples (SmolVLA's window: ``chunk_size`` actions) through lerobot 0.6.1's own
   ``_query_hf_dataset`` and through eebench's; they must be equal, tensor for tensor.
2. Train the ``smolvla-testbed`` geometry for ``--steps`` steps (batch 64, as ``testbed build``)
   with stock ``lerobot-train`` and with ``python -m eebench.testbed.lerobot_train``, both at one
   DataLoader worker and one thread; the two checkpoints must be the same
   bytes. Two more runs train a different checkpoint by round-off (recorded, not required): one
   process at 0 workers and 2 threads, and the build's setting, two processes
   (``torch.distributed.run``) of batch 32 each at 0 workers and one thread. Seconds per step are
   wall time between lerobot's log lines after the first, so start-up is left out.
3. Distil exits (``eebench distil``'s trainer, batch 16 as ``testbed build``; the build's checkpoint
   when there is one, else the ``smolvla-testbed`` geometry) for ``--distil-steps`` steps with
   lerobot's reader, eebench's, and lerobot's again; distillation reads in its own process, so
   here reading is not hidden behind the step. Timed from the first step to the end.

Writes results/benchmarks/train_loader.{md,json}; times compare only within one run (ratios); the
load average is recorded beside them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def demos_dataset(given: str | None, tmp: Path) -> Path:
    if given:
        return Path(given)
    built = ROOT / "results" / "testbed" / "full" / "demos"
    if (built / "meta" / "info.json").exists():
        return built
    from eebench.testbed.demos import collect_demos

    out = tmp / "demos"
    collect_demos("push,drawer-close", 10, out=out, workers=2, show_progress=False)
    return out


def per_sample(root: Path, samples: int) -> dict:
    import torch
    from lerobot.datasets.dataset_reader import DatasetReader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eebench import lerobot_reader
    from eebench.policies.presets import get_preset

    chunk = get_preset("smolvla-testbed").chunk_size
    meta = json.loads((root / "meta" / "info.json").read_text())
    delta = {"action": [i / meta["fps"] for i in range(chunk)]}  # SmolVLA's action_delta_indices
    stock = DatasetReader._query_hf_dataset
    ds = LeRobotDataset(meta.get("repo_id") or "eebench/metaworld-demos", root=root, delta_timestamps=delta)
    rows = list(range(0, len(ds), max(1, len(ds) // samples)))[:samples]
    times = {}
    for name in ("lerobot", "eebench", "lerobot again"):
        DatasetReader._query_hf_dataset = lerobot_reader._query_columns if name == "eebench" else stock
        t0 = time.perf_counter()
        got = [ds[i] for i in rows]
        times[name] = (time.perf_counter() - t0) / len(rows)
        if name == "lerobot":
            want = got
        elif any(not torch.equal(a[k], b[k]) for a, b in zip(want, got) for k in a if isinstance(a[k], torch.Tensor)):
            raise SystemExit(f"{name}: samples differ from lerobot's own reader")
    DatasetReader._query_hf_dataset = stock
    lerobot_ms = (times["lerobot"] + times["lerobot again"]) / 2 * 1e3
    return {"samples": len(rows), "window": chunk, "lerobot_ms": lerobot_ms, "eebench_ms": times["eebench"] * 1e3,
            "ratio": lerobot_ms / (times["eebench"] * 1e3), "equal": True}


def train(root: Path, tmp: Path, entry: str, workers: int, threads: int, steps: int, processes: int = 1) -> dict:
    from eebench.testbed.train import STEP_LINE, lerobot_train_args, lerobot_train_command

    out = tmp / f"train-{entry}-{workers}-{threads}-{processes}"
    log_every = max(1, steps // 6)
    ours = entry == "eebench.testbed.lerobot_train"
    launch = lerobot_train_command(processes) if ours else [sys.executable, "-m", entry]
    cmd = [*launch, *lerobot_train_args(root, out, steps, 64 // processes, 5e-4, 200, 0, steps, log_every, workers,
                                        "cpu")]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": str(threads),
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0, stamps, lines = time.perf_counter(), [], []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    for line in proc.stdout:
        lines.append(line)
        if STEP_LINE.search(line):
            stamps.append(time.perf_counter() - t0)
    if proc.wait() != 0 or len(stamps) < 3:
        raise SystemExit(f"{entry} failed: {''.join(lines[-5:])}")
    weights = out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    row = {"entry": entry, "processes": processes, "workers": workers, "threads": threads, "steps": steps,
           "s_per_step": (stamps[-1] - stamps[0]) / (log_every * (len(stamps) - 1)),
           "sha256": hashlib.sha256(weights.read_bytes()).hexdigest(), "wall_s": time.perf_counter() - t0}
    shutil.rmtree(out)
    print(f"{entry} processes {processes} workers {workers} threads {threads}: {row['s_per_step']:.3f} s/step",
          file=sys.stderr, flush=True)
    return row


def distil(root: Path, tmp: Path, policy: str, reader: str, steps: int) -> dict:
    from lerobot.datasets.dataset_reader import DatasetReader

    import eebench.distil.data as data
    from eebench import lerobot_reader
    from eebench.distil.trainer import DistilConfig
    from eebench.distil.trainer import train as distil_train

    stock_query, install = DatasetReader._query_hf_dataset, data.read_queried_columns
    if reader == "lerobot":
        DatasetReader._query_hf_dataset = lerobot_reader._stock or stock_query
        data.read_queried_columns = lambda: None
    out, started = tmp / f"distil-{reader}", {}
    cfg = DistilConfig(policy=policy, dataset=str(root), out=str(out), steps=steps, batch_size=16, lr=5e-4,
                       warmup=min(50, steps // 4), val_frames=64, save_every=10**9)
    try:
        distil_train(cfg, progress=False, on_start=lambda _: started.setdefault("t", time.perf_counter()))
    finally:
        DatasetReader._query_hf_dataset, data.read_queried_columns = stock_query, install
    row = {"reader": reader, "steps": steps, "s_per_step": (time.perf_counter() - started["t"]) / steps}
    shutil.rmtree(out)
    print(f"distil, {reader}'s reader: {row['s_per_step']:.3f} s/step", file=sys.stderr, flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", help="a demos LeRobotDataset (default: the build's, else 2 tasks x 10 demos)")
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--distil-steps", type=int, default=100)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        root = demos_dataset(args.dataset, tmp)
        sample = per_sample(root, args.samples)
        load.append(os.getloadavg()[0])
        # stock twice, first and last, so that the machine's drift over the run shows
        ours = "eebench.testbed.lerobot_train"
        runs = [train(root, tmp, entry, workers, threads, args.steps, processes)
                for entry, workers, threads, processes in (
                    ("lerobot.scripts.lerobot_train", 1, 1, 1), (ours, 1, 1, 1), (ours, 0, 2, 1), (ours, 0, 1, 2),
                    ("lerobot.scripts.lerobot_train", 1, 1, 1))]
        load.append(os.getloadavg()[0])
        from _testbed import default_policy

        policy = default_policy(fallback="smolvla-testbed")
        distils = [distil(root, tmp, policy, reader, args.distil_steps) for reader in ("lerobot", "eebench", "lerobot")]
        load.append(os.getloadavg()[0])
        frames = json.loads((root / "meta" / "info.json").read_text())["total_frames"]
    stock, ours, threaded, processes, _ = runs
    if ours["sha256"] != stock["sha256"]:
        raise SystemExit("eebench's reader trained a different checkpoint than lerobot's at the same settings")
    from _provenance import portable, provenance, with_provenance

    prov = provenance("benchmarks/train_loader.py", sys.argv[1:])
    doc = {"provenance": prov,
           "dataset": portable(str(root)), "frames": frames, "per_sample": sample, "train": runs, "distil": distils,
           "distil_policy": portable(policy), "same_checkpoint": True,
           "two_threads_same_checkpoint": threaded["sha256"] == stock["sha256"],
           "two_processes_same_checkpoint": processes["sha256"] == stock["sha256"],
           "load_average": load, "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_loader.json").write_text(json.dumps(doc, indent=2) + "\n")
    md = [
        "# Training data: lerobot's reader against eebench's column reader",
        "",
        f"`python benchmarks/train_loader.py --steps {args.steps} --distil-steps {args.distil_steps}` on "
        f"{doc['dataset']} ({frames} frames), {os.cpu_count()} "
        f"CPUs, load average {', '.join(f'{x:.2f}' for x in load)} (start, after sampling, after training, "
        "after distillation).",
        "",
        f"Per sample (SmolVLA's window of {sample['window']} actions, {sample['samples']} samples, equal tensor for "
        f"tensor): lerobot {sample['lerobot_ms']:.2f} ms, eebench {sample['eebench_ms']:.2f} ms, "
        f"**{sample['ratio']:.1f}x**.",
        "",
        "| trainer | processes | DataLoader workers | threads | s/step | vs lerobot-train | checkpoint |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in runs:
        same = "the same bytes" if r["sha256"] == stock["sha256"] else "differs (round-off)"
        trainer = "lerobot-train" if r["entry"].startswith("lerobot") else "eebench.testbed.lerobot_train"
        md.append(f"| {trainer} | {r['processes']} | {r['workers']} | {r['threads']} | {r['s_per_step']:.3f} | "
                  f"{stock['s_per_step'] / r['s_per_step']:.2f}x | {same} |")
    md += ["", "(lerobot-train runs first and last; the two show how much the machine moved during the run.)"]
    md += ["", f"Batch 64 a step (32 per process with two), {args.steps} steps, the testbed geometry; s/step "
           "between lerobot's log lines after the first. Whether the reader sets the pace depends on the machine: "
           "with one worker it reads in parallel with the step, so its cost shows only when reading a batch takes "
           "longer than computing one. Two processes (`testbed build`'s setting, `torch.distributed.run`; each "
           "rank seeded apart) average their gradients: the same samples a step, another summation order."]
    teacher = "smolvla-testbed (random weights)" if policy == "smolvla-testbed" else "the testbed build's checkpoint"
    md += ["", f"Distillation ({args.distil_steps} steps, batch 16, teacher {teacher}; it reads in its own "
           "process, so reading is not hidden behind the step):", "",
           "| reader | s/step | vs lerobot's first |", "|---|---:|---:|"]
    md += [f"| {d['reader']} | {d['s_per_step']:.3f} | {distils[0]['s_per_step'] / d['s_per_step']:.2f}x |"
           for d in distils]
    (out / "train_loader.md").write_text("\n".join(with_provenance(md, prov)) + "\n")
    print((out / "train_loader.md").read_text())


if __name__ == "__main__":
    main()
