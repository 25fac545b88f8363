"""Train the testbed SmolVLA from scratch with lerobot's own trainer (``lerobot-train``).

    >>> from eebench.testbed.train import train_policy
    >>> ckpt = train_policy("results/testbed/demos", "results/testbed/train", steps=100)  # doctest: +SKIP

(Not a doctest: it needs a demos dataset and minutes of training; ``testbed build --config ci`` in
tests/test_testbed_build.py trains one.)

``lerobot-train`` runs as a subprocess with the ``smolvla-testbed`` geometry passed as ordinary
``--policy.*`` flags, exactly as a user would type them, so the model, loss, optimiser, data order
and checkpoint format are lerobot's; the process is :mod:`eebench.testbed.lerobot_train` (lerobot's
own ``main`` with its reader decoding only the columns a sample's action window asks for: the same
samples and checkpoint bit for bit, without lerobot 0.6.1's ten wasted PNG decodes per sample).
With ``processes > 1`` it runs under ``torch.distributed.run`` (lerobot's accelerate path, gloo on
CPU): each process computes ``batch_size / processes`` samples of every step on its own core and
the gradients are averaged, so the step is the same batch with another summation order.
eebench adds a progress bar (read from lerobot's log lines), resume (``--resume``: lerobot's own
sample-exact resume from the last checkpoint), and makes the final checkpoint self-contained: the
local VLM directory is copied in as ``vlm/`` and the config and tokenizer step point at it, so
``--policy <dir>`` and stock ``lerobot-eval`` load it anywhere.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from eebench.errors import EEBenchError
from eebench.policies.presets import get_preset
from eebench.policies.smolvla.build import local_vlm_dir

PRESET = "smolvla-testbed"
STEP_LINE = re.compile(r"step:(\S+) .*?loss:(\S+)")
TQDM_STEP = re.compile(r"\| *(\d+)/\d+ \[")  # lerobot-train's tqdm bar: "Training:  92%|...| 1850/2000 [10:19<..."


def _steps_from(text: str) -> int:
    """lerobot logs steps as format_big_number ('200', '1K', '6K'); parse back to an int."""
    units = {"K": 1e3, "M": 1e6, "B": 1e9}
    if text[-1] in units:
        return int(float(text[:-1]) * units[text[-1]])
    return int(float(text))


def parse_progress(line: str) -> tuple[int | None, str | None]:
    """The step and loss one chunk of lerobot-train's output reports (None where it reports none).

    The step comes from lerobot's tqdm bar when the chunk has one: its log line rounds the step
    ('step:2K' from 1500 on), which would call a 2000-step run done three quarters of the way in.

        >>> parse_progress("Training:  92%|#########2| 1850/2000 [10:19<00:57]INFO step:2K smpl:118K loss:0.123")
        (1850, '0.123')
        >>> parse_progress("INFO step:200 smpl:13K ep:182 loss:0.581"), parse_progress("Creating dataset")
        ((200, '0.581'), (None, None))
    """
    bars = TQDM_STEP.findall(line)
    match = STEP_LINE.search(line)
    step = int(bars[-1]) if bars else (_steps_from(match.group(1)) if match else None)
    return step, match.group(2) if match else None


def lerobot_train_args(dataset_root: Path, out: Path, steps: int, batch_size: int, lr: float, warmup: int,
                       seed: int, save_freq: int, log_freq: int, num_workers: int, device: str,
                       n_action_steps: int | None = None) -> list[str]:
    """The ``lerobot-train`` command line for the testbed policy on a local dataset.

    ``n_action_steps`` (default: the preset's) is kept in the checkpoint's config: the actions a
    policy executes per predicted chunk at inference (training predicts ``chunk_size`` either way).
    """
    p = get_preset(PRESET)
    s = p.vision.image_size
    info = json.loads((dataset_root / "meta" / "info.json").read_text())
    repo_id = info.get("repo_id") or "eebench/testbed-demos"
    return [
        "--policy.type=smolvla",
        f"--policy.vlm_model_name={local_vlm_dir(p)}",
        "--policy.load_vlm_weights=false",
        f"--policy.num_vlm_layers={p.num_vlm_layers}",
        f"--policy.expert_width_multiplier={p.expert_width}",
        f"--policy.chunk_size={p.chunk_size}",
        f"--policy.n_action_steps={p.n_action_steps if n_action_steps is None else n_action_steps}",
        f"--policy.num_steps={p.num_steps}",
        f"--policy.resize_imgs_with_padding=[{s},{s}]",
        # from scratch: lerobot's defaults freeze the (random) VLM and vision tower
        "--policy.freeze_vision_encoder=false",
        "--policy.train_expert_only=false",
        f"--policy.optimizer_lr={lr}",
        f"--policy.scheduler_warmup_steps={warmup}",
        f"--policy.scheduler_decay_steps={steps}",
        f"--policy.scheduler_decay_lr={lr / 10}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--output_dir={out}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--seed={seed}",
        f"--save_freq={save_freq}",
        f"--log_freq={log_freq}",
        f"--num_workers={num_workers}",
        "--env_eval_freq=0",
        "--wandb.enable=false",
    ]


def lerobot_train_command(processes: int = 1) -> list[str]:
    """The command that runs lerobot-train in ``processes`` processes (``torch.distributed.run``
    on one machine when more than one; its rendezvous binds a free local port)."""
    entry = ["-m", "eebench.testbed.lerobot_train"]
    if processes == 1:
        return [sys.executable, *entry]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}", *entry]


def last_checkpoint(out: Path) -> Path | None:
    last = out / "checkpoints" / "last"
    return last.resolve() if last.exists() else None


def train_policy(
    dataset_root: str | Path,
    out: str | Path,
    steps: int = 6000,
    batch_size: int = 64,
    lr: float = 5e-4,
    warmup: int = 200,
    seed: int = 0,
    save_freq: int = 1000,
    log_freq: int = 50,
    num_workers: int = 0,
    device: str = "cpu",
    resume: bool = False,
    threads: int | None = None,
    processes: int = 1,
    n_action_steps: int | None = None,
    show_progress: bool = True,
) -> Path:
    """Train (or resume, or reuse) the testbed policy; returns the final ``pretrained_model`` directory.
    ``batch_size`` is the step's whole batch, ``batch_size / processes`` samples per process;
    ``n_action_steps`` (default: the preset's) goes into the checkpoint's config."""
    dataset_root, out = Path(dataset_root).resolve(), Path(out).resolve()
    if processes < 1 or batch_size % processes:
        raise EEBenchError(f"training batch {batch_size} over {processes} processes: give a number of processes "
                           f"that divides the batch")
    chunk = get_preset(PRESET).chunk_size
    n_action_steps = get_preset(PRESET).n_action_steps if n_action_steps is None else n_action_steps
    if not 1 <= n_action_steps <= chunk:
        raise EEBenchError(f"--n-action-steps {n_action_steps}: give 1..{chunk} (the policy predicts {chunk} actions "
                           f"a chunk)")
    if not (dataset_root / "meta" / "info.json").exists():
        raise EEBenchError(f"no LeRobotDataset at {dataset_root}: run `eebench testbed demos` first")
    done = out / "eebench-train.json"
    want = {"steps": steps, "batch_size": batch_size, "processes": processes, "n_action_steps": n_action_steps}
    if done.exists():
        record = json.loads(done.read_text())
        if {k: record.get(k) for k in want} == want:
            return Path(record["checkpoint"])
        raise EEBenchError(f"{out} holds a policy trained with {({k: record.get(k) for k in want})}, not {want}: "
                           f"remove {out} to train again")
    if out.exists() and not resume:
        if last_checkpoint(out) is None:
            shutil.rmtree(out)  # a run killed before its first checkpoint leaves nothing to resume
        else:
            resume = True
    if resume and last_checkpoint(out) is not None:
        config_path = last_checkpoint(out) / "pretrained_model" / "train_config.json"
        saved_config = json.loads(config_path.read_text())
        saved = saved_config.get("batch_size")
        if saved != batch_size // processes:  # lerobot resumes at the saved per-process batch
            raise EEBenchError(f"{out} was trained at batch {saved} per process, not {batch_size // processes} "
                               f"({batch_size} over {processes}): resume with the batch size and processes it was "
                               f"started with, or remove {out}")
        saved_steps = saved_config.get("policy", {}).get("n_action_steps", n_action_steps)
        if saved_steps != n_action_steps:  # lerobot resumes with the saved policy config
            raise EEBenchError(f"{out} was started with n_action_steps {saved_steps}, not {n_action_steps}: resume "
                               f"with --n-action-steps {saved_steps}, or remove {out}")
        cmd = lerobot_train_command(processes) + [f"--config_path={config_path}", "--resume=true"]
    else:
        if out.exists():
            shutil.rmtree(out)
        cmd = lerobot_train_command(processes) + lerobot_train_args(
            dataset_root, out, steps, batch_size // processes, lr, warmup, seed, save_freq, log_freq, num_workers,
            device, n_action_steps)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.parent / f"{out.name}.log"
    start = time.perf_counter()
    _run_with_progress(cmd, env, steps, log_path, show_progress)
    ckpt = last_checkpoint(out)
    if ckpt is None:
        raise EEBenchError(f"lerobot-train finished without a checkpoint in {out}; see {log_path}")
    pretrained = make_self_contained(ckpt / "pretrained_model")
    seconds = round(time.perf_counter() - start, 1)
    done.write_text(json.dumps({**want, "checkpoint": str(pretrained), "seconds": seconds}))
    return pretrained


def _run_with_progress(cmd: list[str], env: dict, steps: int, log_path: Path, show_progress: bool) -> None:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [TextColumn("train"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with log_path.open("a") as log, Progress(*columns, disable=not show_progress) as progress:
        task = progress.add_task("train", total=steps, loss="-")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        for line in proc.stdout:
            log.write(line)
            step, loss = parse_progress(line)
            if step is not None:
                progress.update(task, completed=min(steps, step))
            if loss is not None:
                progress.update(task, loss=loss)
        if proc.wait() != 0:
            tail = log_path.read_text().strip().splitlines()[-1:] or ["(no output)"]
            raise EEBenchError(f"lerobot-train failed (exit {proc.returncode}): {tail[0][:200]}; full log: {log_path}")
        progress.update(task, completed=steps)


def make_self_contained(pretrained: Path) -> Path:
    """Copy the local VLM directory into the checkpoint and point config and tokenizer step at it."""
    config_path = pretrained / "config.json"
    config = json.loads(config_path.read_text())
    vlm = pretrained / "vlm"
    if not vlm.exists():
        shutil.copytree(config["vlm_model_name"], vlm)
    config["vlm_model_name"] = str(vlm)
    config_path.write_text(json.dumps(config, indent=4))
    for processor in pretrained.glob("*processor*.json"):
        spec = json.loads(processor.read_text())
        for step in spec.get("steps", []):
            if step.get("registry_name") == "tokenizer_processor" and "tokenizer_name" in step.get("config", {}):
                step["config"]["tokenizer_name"] = str(vlm)
        processor.write_text(json.dumps(spec, indent=2))
    return pretrained
