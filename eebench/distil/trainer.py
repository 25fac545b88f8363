"""Distillation of the Exit Transformers against the frozen policy (paper, Method, "Training").

    >>> from eebench.distil.trainer import DistilConfig, train
    >>> config = DistilConfig(policy="smolvla-tiny", dataset="/data/my_lerobot_dataset", out="runs/d1")
    >>> report = train(config)  # doctest: +SKIP

(Not a doctest: it needs a LeRobotDataset and minutes of training; tests/test_distil.py trains on a local one.)

Per step: a batch of frames (``StepSampler``: a pure function of seed and step) through the policy's
own preprocessor; eps and tau from the lerobot model's ``sample_noise`` / ``sample_time`` (global RNG
seeded from (seed, step)); one ``adapter.distil_forward`` (teacher at full depth plus every exit,
each exit from the detached teacher state); loss = mean of the VLM exits' L_V + mean of the expert
exits' L_A (``eebench.distil.losses``); AdamW on the exits only, lerobot's SmolVLA optimizer settings
(betas, eps, weight decay, grad-clip norm from the policy config).

Schedule: linear warm-up to the peak LR, then cosine decay to ``decay_lr`` (2.5e-6) at the last step.
The paper's LR and warm-up (1e-4, 1000) are exactly lerobot's SmolVLA training preset, whose
scheduler is this cosine decay with warm-up (to 2.5e-6); we keep it, with the decay spanning the
run's own steps (lerobot's class rescales warm-up on short runs, which would break ``--warmup``).

Out directory: ``distil_config.json``; ``log.jsonl`` (one JSON object per logged step, and the
validations); ``checkpoints/<step>/`` = ``exits.safetensors`` + ``exits.json`` (``save_exits``) +
``training_state.safetensors`` + ``training_state.json`` (optimizer, scheduler, torch/numpy/python RNG
states, step, sampler position: :mod:`eebench.distil.resume_state`, no pickle);
``checkpoints/last`` -> the latest; ``report.json`` at the end. The frozen policy is never saved.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from eebench.errors import EEBenchError

# Defaults where the preset names none (its ``distil`` field: the paper's Table "Training hyperparameters").
DEFAULT_STEPS = 25600
DEFAULT_WARMUP = 1000
DEFAULT_LR = 1e-4
DEFAULT_BATCH = 8
DECAY_LR = 2.5e-6  # lerobot SmolVLA's scheduler_decay_lr
VAL_SEED = 12345

CONFIG_FILE = "distil_config.json"
LOG_FILE = "log.jsonl"
REPORT_FILE = "report.json"
INITIAL_VAL_FILE = "val_initial.json"

# How a run goes, not what it computes: on a resume each is the run's own unless the command line
# gives another (applied with a note, and saved as the run's from then on). Everything else must
# match the saved run.
RESUME_MUTABLE = {"device", "log_every", "save_every", "num_workers"}


@dataclass
class DistilConfig:
    policy: str
    dataset: str
    out: str
    vlm_exits: list[int] | None = None  # None: the preset's exits
    expert_exits: list[int] | None = None
    steps: int | None = None  # None: the preset's distil steps, or DEFAULT_STEPS
    batch_size: int = DEFAULT_BATCH
    lr: float = DEFAULT_LR
    warmup: int | None = None
    decay_lr: float = DECAY_LR
    seed: int = 0
    val_frames: int = 256
    log_every: int = 10
    save_every: int = 1000
    device: str = "cpu"
    dtype: str = "float32"
    num_workers: int = 0
    extra: dict = field(default_factory=dict)

    def resolved(self) -> DistilConfig:
        from eebench.policies.presets import PRESETS

        d = PRESETS[self.policy].distil if self.policy in PRESETS else {}
        steps = self.steps if self.steps is not None else d.get("steps", DEFAULT_STEPS)
        warmup = self.warmup if self.warmup is not None else d.get("warmup", DEFAULT_WARMUP)
        problems = [
            f"{flag} {value}: give {what}"
            for flag, value, bad, what in (
                ("--steps", steps, steps < 1, "at least 1"),
                ("--batch-size", self.batch_size, self.batch_size < 1, "at least 1"),
                ("--warmup", warmup, warmup < 0, "0 or more"),
                ("--lr", self.lr, not self.lr > 0, "a rate above 0"),
                ("--save-every", self.save_every, self.save_every < 1, "at least 1"),
                ("--log-every", self.log_every, self.log_every < 1, "at least 1"),
                ("--val-frames", self.val_frames, self.val_frames < 0, "0 or more"),
            )
            if bad
        ]
        if problems:
            raise EEBenchError("; ".join(problems))
        if self.dtype not in ("float32", "bfloat16"):
            raise EEBenchError(f"--dtype {self.dtype!r}: choose float32 or bfloat16")
        return DistilConfig(**{**asdict(self), "steps": steps, "warmup": warmup})

    @classmethod
    def from_dict(cls, d: dict) -> DistilConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def lr_lambda(steps: int, warmup: int, peak: float, decay_lr: float):
    """Multiplier of the peak LR at optimizer step ``s`` (0-based): linear warm-up, then cosine to decay_lr."""
    alpha = decay_lr / peak

    def f(s: int) -> float:
        if s < warmup:
            return (s + 1) / (warmup + 1)
        span = max(1, steps - warmup)
        progress = min(1.0, (s - warmup) / span)
        return alpha + (1 - alpha) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


def step_seed(seed: int, step: int) -> int:
    return (seed * 1_000_003 + step * 7_919 + 17) % (2**63 - 1)


# --- one distillation step ------------------------------------------------------------------------


def exit_losses(ep, out, batch) -> tuple[object, dict]:
    """Total loss (mean L_V + mean L_A) and per-exit terms {"vlm": {V: {...}}, "expert": {A: {...}}}."""
    from eebench.distil.losses import axis_mean, expert_exit_loss, vlm_exit_loss

    adim = ep.policy.config.action_feature.shape[0]
    pad = batch.get("action_is_pad")
    terms: dict = {"vlm": {}, "expert": {}}
    vlm, expert = [], []
    for v in ep.vlm_exits:
        loss, parts = vlm_exit_loss(out.v_vlm[v], out.v_teacher, out.p_vlm[v], out.p_last, out.prefix_mask, adim, pad)
        vlm.append(loss)
        terms["vlm"][v] = {"loss": loss, **parts}
    for a in ep.expert_exits:
        loss, parts = expert_exit_loss(out.v_expert[a], out.u_target, out.v_teacher, adim, pad)
        expert.append(loss)
        terms["expert"][a] = {"loss": loss, **parts}
    return axis_mean(vlm) + axis_mean(expert), terms


def flow_inputs(ep, batch):
    """(actions padded as the model takes them, eps, tau) from lerobot's own samplers."""
    policy = ep.policy
    actions = policy.prepare_action(batch)
    model = policy.model
    noise = model.sample_noise(actions.shape, actions.device)
    tau = model.sample_time(actions.shape[0], actions.device)
    return actions, noise, tau


def autocast(cfg: DistilConfig, device):
    import torch

    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cfg.dtype == "bfloat16")


# --- validation -----------------------------------------------------------------------------------


def validate(ep, dataset, frames: list[int], cfg: DistilConfig, truncate_baseline: bool = True) -> dict:
    """Held-out velocity MSE against the teacher, per exit, for the exits and for layer truncation.

    Fixed frames, and per chunk of frames a fixed (eps, tau) (seeded; the global RNG is left alone).
    """
    import torch

    from eebench.distil.data import collate
    from eebench.distil.losses import masked_mse

    device = next(ep.policy.parameters()).device
    adim = ep.policy.config.action_feature.shape[0]
    keys = [("vlm", v) for v in ep.vlm_exits] + [("expert", a) for a in ep.expert_exits]
    sums = {k: {"mse_exit": 0.0, "mse_truncation": 0.0} for k in keys}
    total = 0
    chunk = max(1, cfg.batch_size)
    was_training = ep.exits.training
    ep.exits.eval()
    with torch.no_grad():
        for n, start in enumerate(range(0, len(frames), chunk)):
            idx = frames[start : start + chunk]
            batch = ep.loaded.preprocessor(collate(dataset, idx))
            with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                torch.manual_seed(step_seed(VAL_SEED + cfg.seed, n))
                actions, noise, tau = flow_inputs(ep, batch)
            pad = batch.get("action_is_pad")
            runs = [("mse_exit", False)] + ([("mse_truncation", True)] if truncate_baseline else [])
            for name, truncate in runs:
                with autocast(cfg, device):
                    out = ep.adapter.distil_forward(batch, ep.exits, noise, tau, actions, truncate=truncate)
                for axis, depth in keys:
                    v = out.v_vlm[depth] if axis == "vlm" else out.v_expert[depth]
                    sums[(axis, depth)][name] += float(masked_mse(v, out.v_teacher, adim, pad)) * len(idx)
            total += len(idx)
    ep.exits.train(was_training)
    rows = []
    for (axis, depth), s in sums.items():
        row = {"axis": axis, "depth": depth, "mse_exit": s["mse_exit"] / max(1, total)}
        if truncate_baseline:
            row["mse_truncation"] = s["mse_truncation"] / max(1, total)
        rows.append(row)
    return {"frames": total, "exits": rows}


# --- checkpoints ----------------------------------------------------------------------------------


def checkpoints_dir(out: Path) -> Path:
    return out / "checkpoints"


def last_checkpoint(out: Path) -> Path | None:
    last = checkpoints_dir(out) / "last"
    return last.resolve() if last.exists() else None


def _rng_states() -> dict:
    import numpy as np
    import torch

    states = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def _set_rng_states(states: dict) -> None:
    import numpy as np
    import torch

    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(out: Path, ep, step: int, optimizer, scheduler, sampler, cfg: DistilConfig, base_hash: str) -> Path:
    """Exits + training state into checkpoints/<step>/, then repoint checkpoints/last (atomic rename)."""
    from eebench.distil.resume_state import save_state

    d = checkpoints_dir(out) / f"{step:06d}"
    ep.save_exits(d, extra={"distil": {"step": step, "policy": cfg.policy, "dataset": cfg.dataset}})
    state = {
        "step": step,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": _rng_states(),
        "sampler": sampler.position(step),
        "config": asdict(cfg),
        "base_weights_hash": base_hash,
    }
    save_state(d, state)
    link = checkpoints_dir(out) / "last"
    tmp_link = checkpoints_dir(out) / ".last.tmp"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(d.name)
    os.replace(tmp_link, link)
    return d


def _read_config(path: Path) -> DistilConfig:
    """The run's saved ``distil_config.json``; one line if it is not a config eebench distil wrote."""
    from eebench.errors import load_json

    try:
        doc = load_json(path.read_text(), str(path))
        if not isinstance(doc, dict):
            raise ValueError(f"a JSON {type(doc).__name__}, not an object")
        return DistilConfig.from_dict(doc)
    except (OSError, ValueError, TypeError) as err:
        raise EEBenchError(
            f"{path} is not an eebench distil config ({str(err).splitlines()[0][:200]}): "
            "start a new run with another --out"
        ) from None


def _read_state(ckpt: Path) -> dict:
    """Checkpoint ``ckpt``'s training state, read (on the CPU) before any model is built; a state
    file that is not one eebench distil wrote is refused in one line (nothing is unpickled)."""
    from eebench.distil.resume_state import JSON_FILE, load_state

    state = load_state(ckpt)
    kinds = {"step": int, "base_weights_hash": str, "optimizer": dict, "scheduler": dict, "rng": dict}
    wrong = [k for k, kind in kinds.items() if not isinstance(state.get(k), kind) or isinstance(state.get(k), bool)]
    if wrong:
        raise EEBenchError(
            f"{ckpt / JSON_FILE} lacks a valid {', '.join(wrong)}: it is not an eebench distil state "
            "(start a new run with another --out)"
        )
    return state


def _restore(ckpt: Path, state: dict, base_hash: str, optimizer, scheduler) -> int:
    """Load a state :func:`_read_state` read into the optimizer, scheduler and RNGs; its step."""
    from eebench.distil.resume_state import JSON_FILE

    fix = "start a new run with another --out"
    if state["base_weights_hash"] != base_hash:
        raise EEBenchError(
            f"the policy's weights changed since {ckpt} was written ({state['base_weights_hash']} -> {base_hash}): "
            "resume with the weights the run started from, or start a new run with another --out"
        )
    try:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        _set_rng_states(state["rng"])
        for group in optimizer.param_groups:
            for param in group["params"]:
                for name, value in optimizer.state.get(param, {}).items():
                    if name.startswith("exp_avg") and tuple(value.shape) != tuple(param.shape):
                        shapes = f"{tuple(value.shape)} for a parameter of {tuple(param.shape)}"
                        raise ValueError(f"{name} of shape {shapes}")
    except (KeyError, ValueError, TypeError, RuntimeError, IndexError) as err:
        reason = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        raise EEBenchError(f"{ckpt / JSON_FILE} does not fit this run's exits ({reason}): {fix}") from None
    return state["step"]


def _check_resume(saved: DistilConfig, given: DistilConfig | None) -> tuple[DistilConfig, list[str]]:
    """The saved run's config with ``given``'s settings (None: not given) where they may differ;
    returns it and the notes saying which settings changed. A differing setting that changes the
    result is refused in one line."""
    if given is None:
        return saved, []
    diffs, notes, changes = [], [], {}
    for f in fields(DistilConfig):
        if f.name in ("out", "extra"):
            continue
        a, b = getattr(saved, f.name), getattr(given, f.name)
        if b is None or a == b:
            continue
        flag = "--" + f.name.replace("_", "-").replace("num-workers", "workers")
        if f.name in RESUME_MUTABLE:
            changes[f.name] = b
            notes.append(f"{flag} {b} replaces the run's {a}")
        else:
            diffs.append(f"{flag} {b!r} (the run's: {a!r})")
    if diffs:
        raise EEBenchError(
            f"{given.out} holds a distillation run with other settings: {', '.join(diffs)} "
            "(drop them to continue it, or give another --out)"
        )
    return DistilConfig.from_dict({**asdict(saved), **changes, "out": given.out}), notes


# --- the loop -------------------------------------------------------------------------------------


def _fmt_losses(terms: dict) -> str:
    parts = [f"V{d}={t:.4f}" for d, t in terms.get("vlm", {}).items()]
    parts += [f"A{d}={t:.4f}" for d, t in terms.get("expert", {}).items()]
    return " ".join(parts)


def train(cfg: DistilConfig, resume: bool = False, console=None, progress: bool | None = None, on_start=None) -> dict:
    """Distil the exits of ``cfg.policy`` on ``cfg.dataset``; return the report (also ``<out>/report.json``).
    ``on_start(cfg)`` is called once the policy and data are loaded, before the first step."""
    import torch

    from eebench.distil.data import StepSampler, loader, open_dataset, split_frames
    from eebench.policies.exited import ExitedPolicy

    out = Path(cfg.out)
    cfg_path = out / CONFIG_FILE
    if resume and (not cfg_path.exists() or last_checkpoint(out) is None):
        raise EEBenchError(
            f"nothing to resume in {out}: no {CONFIG_FILE} and checkpoints/last (start without --resume)"
        )
    if not resume and cfg_path.exists() and last_checkpoint(out) is not None:
        resume = True  # the same command again continues the run it started, as eval and sweep do
        cfg = cfg.resolved()
    if resume:
        cfg, notes = _check_resume(_read_config(cfg_path), cfg)
        for note in notes:
            print(f"eebench: note: {note} (saved as the run's setting)", file=sys.stderr)
        if notes:
            cfg_path.write_text(json.dumps(asdict(cfg), indent=2))
    else:
        cfg = cfg.resolved()

    saved_state = _read_state(last_checkpoint(out)) if resume else None
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise EEBenchError(f"--device {cfg.device}: CUDA is not available on this machine (use --device cpu)")
    ep = ExitedPolicy.load(cfg.policy, device=cfg.device, vlm_exits=cfg.vlm_exits, expert_exits=cfg.expert_exits)
    if not ep.vlm_exits and not ep.expert_exits:
        raise EEBenchError("no exits to distil: give --vlm-exits and/or --expert-exits")
    cfg.vlm_exits, cfg.expert_exits = ep.vlm_exits, ep.expert_exits
    base_hash = ep.loaded.weights_hash()
    config = ep.policy.config
    dataset = open_dataset(cfg.dataset, config)
    split = split_frames(dataset, cfg.val_frames)
    sampler = StepSampler(split.train, cfg.batch_size, cfg.seed)

    params = ep.trainable_parameters()
    optimizer = torch.optim.AdamW(
        params,
        lr=cfg.lr,
        betas=tuple(config.optimizer_betas),
        eps=config.optimizer_eps,
        weight_decay=config.optimizer_weight_decay,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg.steps, cfg.warmup, cfg.lr, cfg.decay_lr))
    clip = getattr(config, "optimizer_grad_clip_norm", None)

    out.mkdir(parents=True, exist_ok=True)
    log = (out / LOG_FILE).open("a")

    def write_log(record: dict) -> None:
        log.write(json.dumps(record) + "\n")
        log.flush()

    start = 0
    if resume:
        ckpt = last_checkpoint(out)
        ep.load_exits(ckpt)
        start = _restore(ckpt, saved_state, base_hash, optimizer, scheduler)
        write_log({"event": "resume", "step": start, "checkpoint": ckpt.name})
    else:
        (out / CONFIG_FILE).write_text(json.dumps(asdict(cfg), indent=2))
        if split.val:
            initial = validate(ep, dataset, split.val, cfg, truncate_baseline=False)
            (out / INITIAL_VAL_FILE).write_text(json.dumps(initial, indent=2))
            write_log({"event": "val", "step": 0, **initial})

    if on_start is not None:
        on_start(cfg)
    ep.exits.train()
    show = progress if progress is not None else (console is not None and console.is_terminal)
    bar, task = _progress(console, show, cfg, start)
    done_here, t0 = 0, time.perf_counter()
    window: dict = {}
    last_logged: dict = {}
    step = start
    try:
        for raw in loader(dataset, sampler, start, cfg.steps, cfg.num_workers):
            batch = ep.loaded.preprocessor(raw)
            torch.manual_seed(step_seed(cfg.seed, step))
            actions, noise, tau = flow_inputs(ep, batch)
            with autocast(cfg, device):
                out_fwd = ep.adapter.distil_forward(batch, ep.exits, noise, tau, actions)
                loss, terms = exit_losses(ep, out_fwd, batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if clip:
                torch.nn.utils.clip_grad_norm_(params, clip)
            optimizer.step()
            scheduler.step()
            step += 1
            done_here += 1
            for axis in ("vlm", "expert"):
                for depth, t in terms[axis].items():
                    for name, value in t.items():
                        key = (axis, depth, name)
                        window[key] = window.get(key, 0.0) + value.detach()
            window["n"] = window.get("n", 0) + 1
            window["total"] = window.get("total", 0.0) + loss.detach()
            if step % cfg.log_every == 0 or step == cfg.steps:
                elapsed = time.perf_counter() - t0
                record = _window_record(
                    window, step, scheduler.get_last_lr()[0], done_here / max(elapsed, 1e-9), cfg.batch_size
                )
                write_log(record)
                last_logged = record
                window = {}
                if bar is not None:
                    bar.update(
                        task,
                        completed=step,
                        losses=_fmt_losses(
                            {a: {d: t["loss"] for d, t in record[a].items()} for a in ("vlm", "expert")}
                        ),
                        rate=f"{record['steps_per_s']:.2f} it/s",
                    )
                elif console is not None:
                    console.print(
                        f"step {step}/{cfg.steps} loss {record['loss']:.4f} "
                        f"{_fmt_losses({a: {d: t['loss'] for d, t in record[a].items()} for a in ('vlm', 'expert')})} "
                        f"({record['steps_per_s']:.2f} steps/s)"
                    )
            elif bar is not None:
                bar.update(task, completed=step)
            if step % cfg.save_every == 0 or step == cfg.steps:
                save_checkpoint(out, ep, step, optimizer, scheduler, sampler, cfg, base_hash)
    finally:
        if bar is not None:
            bar.stop()
        log.close()
    wall = time.perf_counter() - t0

    after = ep.loaded.weights_hash()
    if after != base_hash:
        raise RuntimeError(f"bug: the frozen policy changed during distillation ({base_hash} -> {after})")

    val = validate(ep, dataset, split.val, cfg) if split.val else {"frames": 0, "exits": []}
    initial_path = out / INITIAL_VAL_FILE
    if initial_path.exists():
        initial = {(r["axis"], r["depth"]): r["mse_exit"] for r in json.loads(initial_path.read_text())["exits"]}
        for row in val["exits"]:
            row["mse_untrained"] = initial.get((row["axis"], row["depth"]))
    with (out / LOG_FILE).open("a") as f:
        f.write(json.dumps({"event": "val", "step": step, **val}) + "\n")

    report = {
        "kind": "distil",
        "policy": cfg.policy,
        "dataset": cfg.dataset,
        "out": str(out),
        "step": step,
        "config": asdict(cfg),
        "exits_hash": ep.exits.content_hash(),
        "base_weights_hash": base_hash,
        "base_weights_hash_after": after,
        "frozen_unchanged": after == base_hash,
        "train": {
            "frames": len(split.train),
            "last_losses": last_logged,
            "steps_this_session": done_here,
            "wall_s": wall,
            "steps_per_s": done_here / wall if wall > 0 and done_here else None,
        },
        "val": {**val, "episodes": split.val_episodes},
    }
    (out / REPORT_FILE).write_text(json.dumps(report, indent=2))
    return report


def _window_record(window: dict, step: int, lr: float, steps_per_s: float, batch_size: int) -> dict:
    n = window.get("n", 1)
    record: dict = {"step": step, "lr": lr, "loss": float(window["total"]) / n, "vlm": {}, "expert": {}}
    for key, value in window.items():
        if isinstance(key, tuple):
            axis, depth, name = key
            record[axis].setdefault(str(depth), {})[name] = float(value) / n
    record["steps_per_s"] = steps_per_s
    record["samples_per_s"] = steps_per_s * batch_size
    return record


def _progress(console, show: bool, cfg: DistilConfig, start: int):
    if not show:
        return None, None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("distil"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[rate]}"),
        TextColumn("{task.fields[losses]}"),
        console=console,
        transient=False,
    )
    bar.start()
    task = bar.add_task("distil", total=cfg.steps, completed=start, losses="", rate="")
    return bar, task


# --- report ---------------------------------------------------------------------------------------


def read_report(directory: str | Path) -> dict:
    path = Path(directory) / REPORT_FILE
    if not path.exists():
        raise EEBenchError(
            f"no distillation report at {path} (run `eebench distil --out {directory}` to the end first)"
        )
    from eebench.errors import load_json

    try:
        report = load_json(path.read_text(), str(path))
    except (OSError, ValueError) as err:
        raise EEBenchError(f"{path} is not a distillation report ({str(err).splitlines()[0][:200]}): "
                           f"run `eebench distil --out {directory}` to the end again") from None
    if not isinstance(report, dict):
        raise EEBenchError(f"{path} is not a distillation report (a JSON {type(report).__name__}): "
                           f"run `eebench distil --out {directory}` to the end again")
    return report


def report_table(report: dict):
    """A rich Table of held-out velocity MSE per exit: trained exit vs layer truncation."""
    from rich.table import Table

    val = report.get("val", {})
    table = Table(
        title=f"distil {report['policy']} on {report['dataset']}: step {report['step']}, "
        f"held-out velocity MSE vs teacher ({val.get('frames', 0)} frames)"
    )
    for col in ("exit", "trained ET", "untrained ET", "truncation", "ET / trunc."):
        table.add_column(col, justify="right")
    for row in val.get("exits", []):
        name = ("V=" if row["axis"] == "vlm" else "A=") + str(row["depth"])
        trunc = row.get("mse_truncation")
        untrained = row.get("mse_untrained")
        table.add_row(
            name,
            f"{row['mse_exit']:.3e}",
            "-" if untrained is None else f"{untrained:.3e}",
            "-" if trunc is None else f"{trunc:.3e}",
            "-" if not trunc else f"{row['mse_exit'] / trunc:.3f}",
        )
    return table


def record_to_store(report: dict, results: str | Path | None = None, store=None, run: int | None = None) -> int:
    """Record a distillation report in the results store (one metric row per exit) under ``run``
    (started by the caller on ``store``, finished by it), or a new finished run; the run id."""
    from eebench.store import DistilMetric, ResultsStore

    own = store is None
    store = store or ResultsStore.open(results)
    exits_id = "exits:" + report["exits_hash"]
    about = dict(
        policy=report["policy"],
        policy_revision=report["base_weights_hash"],
        exits_id=exits_id,
        exits_hash=report["exits_hash"],
        extra={"dataset": report["dataset"], "out": report["out"], "step": report["step"], "train": report["train"]},
    )
    if run is None:
        run = store.start_run("distil", device=report["config"].get("device"), **about)
    else:
        store.describe_run(run, **about)
    for row in report["val"]["exits"]:
        for metric in ("mse_exit", "mse_truncation", "mse_untrained"):
            if row.get(metric) is not None:
                store.add_distil_metric(
                    run,
                    DistilMetric(
                        report["policy"],
                        exits_id,
                        row["axis"],
                        row["depth"],
                        f"val_{metric}",
                        float(row[metric]),
                        report["step"],
                    ),
                )
    if own:
        store.finish_run(run, "ok")
    return run
