"""Profile budgets of one policy: the measurement and the runner behind ``eebench profile``.

    >>> from eebench.profiling.record import profile_budgets
    >>> recs = profile_budgets("smolvla-tiny", ["4,6,3"], device="meta", mode="truncate")
    >>> recs[0].vad, recs[1].vad, recs[1].params_added["budget"]
    ([8, 8, 10], [4, 6, 3], 0)

A :class:`BudgetProfile` is everything one budget's measurement found (for the table and
``--json``); :meth:`BudgetProfile.store_record` turns it into the results store's one
:class:`~eebench.store.ProfileRecord`.

Every budget gets one action-generation call at batch 1 counted twice (the paper's
``torch.profiler`` convention and the complete ``FlopCounterMode`` count), an analytic count
where the family has a formula, and (not on meta) latency over ``repeats`` after ``warmup``
and peak memory. The full budget is always profiled first; ratios are against it.

The run mode (:mod:`eebench.mode`) is part of every record: ``truncate`` runs no Exit
Transformer, so it adds no parameters (``params_added["budget"] == 0``) and no exit FLOPs (the
``vlm_exit`` and ``expert_exit`` phases are 0); ``no-kv-synthesis`` runs backbone layers
V < i <= A instead of synthesising their K/V.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from eebench import __version__
from eebench import mode as modes
from eebench.errors import EEBenchError

DTYPES = ("float32", "bfloat16")


@dataclass
class BudgetProfile:
    """One budget of one policy as measured; ``store_record()`` is the row the results store keeps."""

    policy: str
    vad: list[int]
    device: str
    dtype: str
    kv_synthesis: bool
    exits: str
    inputs: dict
    gflops_profiler: float
    gflops_full: float
    gflops_breakdown: dict  # {"profiler": {...}, "full": {...}}, each summing to its total
    gflops_analytic: float | None
    latency_ms: dict | None  # {median, p10, p90} or None on meta
    latency_phases_ms: dict | None  # {vision, prefix, denoising: {median, p10, p90}}
    peak_memory: dict | None
    params_added: dict  # base, per exit, this budget's exits, percent
    ratios: dict  # against the full budget: flops_profiler, flops_full, latency
    utilisation: float | None
    is_full: bool
    repeats: int
    warmup: int
    machine: dict
    flops_profiler: int = 0  # exact integers behind the GFLOPs
    flops_full: int = 0
    eebench_version: str = __version__
    torch_version: str = ""
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    mode: str = modes.DEFAULT_MODE
    policy_id: str = ""  # the weights' identity (ExitedPolicy.policy_id), which keys the stored record

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=False)


    def store_record(self):
        """This record as the results store keeps it.

        Cost does not depend on exit weights, only on which blocks run, so profiles are stored
        under exits id ``none``: they then sit beside the episodes of any exits checkpoint.
        """
        from eebench.budget import Budget
        from eebench.store import ProfileRecord

        peak = (self.peak_memory or {}).get("peak_mb") if self.peak_memory else None
        lat = self.latency_ms or {}
        return ProfileRecord(
            policy=self.policy, exits_id="none", budget=Budget(*self.vad), device=self.device, dtype=self.dtype,
            gflops_profiler=self.gflops_profiler, gflops_full=self.gflops_full,
            breakdown={**self.gflops_breakdown, "latency_phases_ms": self.latency_phases_ms,
                       "analytic": self.gflops_analytic, "ratios": self.ratios, "peak_memory": self.peak_memory},
            latency_median_ms=lat.get("median"), latency_p10_ms=lat.get("p10"), latency_p90_ms=lat.get("p90"),
            peak_memory_mb=peak, params_added=self.params_added["budget"],
            inputs={**self.inputs, "kv_synthesis": self.kv_synthesis}, mode=self.mode, policy_id=self.policy_id or None,
        )


def machine_info(device: str) -> dict:
    import torch

    info = {
        "host": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "gpu": None,
    }
    if str(device).startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def _check_device(device: str) -> str:
    import torch

    if device == "meta" or device == "cpu":
        return device
    if device == "cuda" or device.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise EEBenchError(f"--device {device}: no CUDA GPU is visible to torch here; use --device cpu or meta")
        return device
    raise EEBenchError(f"unknown device {device!r}: choose cpu, cuda, cuda:N or meta")


def _torch_dtype(dtype: str):
    import torch

    if dtype not in DTYPES:
        raise EEBenchError(f"unknown dtype {dtype!r}: choose {' or '.join(DTYPES)}")
    return getattr(torch, dtype)


def budget_params(ep, budget, mode: str = modes.DEFAULT_MODE) -> dict:
    """Parameters of the base policy and of its exits; ``budget``: those this budget runs (none when truncating)."""
    counts = ep.parameter_counts()
    used = 0
    if not modes.truncate(mode):
        if budget.V < budget.A and budget.V in counts["vlm_exits"]:
            used += counts["vlm_exits"][budget.V]
        if budget.A < ep.expert_depth and budget.A in counts["expert_exits"]:
            used += counts["expert_exits"][budget.A]
    per_exit = {f"vlm:{d}": n for d, n in counts["vlm_exits"].items()}
    per_exit.update({f"expert:{d}": n for d, n in counts["expert_exits"].items()})
    return {
        "base": counts["base"],
        "per_exit": per_exit,
        "attached": counts["added"],
        "attached_percent": counts["added_percent"],
        "budget": used,
        "budget_percent": 100.0 * used / counts["base"],
    }


def resolve_budgets(ep, vads: Iterable[str] | None, sweep: str | None) -> list:
    """Full budget first, then ``--vad`` budgets, then the sweep's; duplicates dropped."""
    out = [ep.full_budget]
    for spec in vads or ():
        out.append(ep.budget(spec))
    if sweep:
        out.extend(ep.budgets(sweep))
    seen, unique = set(), []
    for b in out:
        if b not in seen:
            seen.add(b)
            unique.append(b)
    return unique


def profile_budgets(
    policy: str,
    vads: Iterable[str] | None = None,
    sweep: str | None = None,
    exits: str | None = None,
    device: str = "cpu",
    dtype: str = "float32",
    repeats: int = 10,
    warmup: int = 2,
    lang_tokens: int | None = None,
    mode: str = modes.DEFAULT_MODE,
    on_record: Callable[[BudgetProfile], None] | None = None,
    ep=None,
) -> list[BudgetProfile]:
    """Profile the full budget, then ``vads``, then ``sweep``'s budgets, in run ``mode``."""
    import torch

    from eebench.policies.exited import ExitedPolicy
    from eebench.profiling import analytic, flops, latency, peak

    mode = modes.check(mode)
    kv_synthesis = modes.kv_synthesis(mode)
    device = _check_device(device)
    tdtype = _torch_dtype(dtype)
    if repeats < 1 or warmup < 0:
        raise EEBenchError(f"--repeats must be >= 1 and --warmup >= 0 (got {repeats}, {warmup})")
    if lang_tokens is not None and lang_tokens < 1:
        raise EEBenchError(f"--lang-tokens must be >= 1 (got {lang_tokens})")
    meta = device == "meta"
    if ep is None:
        ep = ExitedPolicy.load(policy, exits=exits, device="cpu" if meta else device, meta=meta)
    identity = ep.policy_id()  # before any cast: the identity is of the weights as stored
    if tdtype is not torch.float32:
        ep.adapter.cast(tdtype, ep.exits)
    budgets = resolve_budgets(ep, vads, sweep)  # validate everything before spending time

    preset = ep.loaded.preset
    n_lang = lang_tokens or (preset.lang_tokens if preset else ep.policy.config.tokenizer_max_length)
    batch = ep.sample_batch(1, lang_tokens=n_lang, seed=0)
    noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0)).to(next(ep.policy.parameters()).device)
    cfg = ep.policy.config
    inputs = {
        "batch_size": 1,
        "cameras": list(cfg.image_features),
        "image_shape": [list(f.shape) for f in cfg.image_features.values()],
        "image_size": preset.image_size if preset else list(cfg.image_features.values())[0].shape[-1],
        "lang_tokens": n_lang,
        "chunk_size": cfg.chunk_size,
        "backbone_depth": ep.backbone_depth,
        "expert_depth": ep.expert_depth,
    }
    machine = machine_info(device)
    records: list[BudgetProfile] = []
    full = None
    for budget in budgets:
        call = flops.budget_call(ep, budget, batch, noise, mode)
        count = flops.count_flops(call, steps=budget.D, meta=meta)
        ana = analytic.mode_flops(ep, budget, n_lang, mode)
        lat = mem = None
        if not meta:
            lat = latency.time_call(call, repeats=repeats, warmup=warmup, device=device)
            mem = latency.peak_memory(call, device=device)
        rec = BudgetProfile(
            policy=ep.loaded.source,
            policy_id=identity,
            vad=budget.as_list(),
            device=device,
            dtype=dtype,
            kv_synthesis=kv_synthesis,
            exits=ep.exits_id(),
            inputs=inputs,
            gflops_profiler=count.profiler.total * 1e-9,
            gflops_full=count.complete.total * 1e-9,
            gflops_breakdown={"profiler": count.profiler.gflops(), "full": count.complete.gflops()},
            gflops_analytic=None if ana is None else ana["total"] * 1e-9,
            latency_ms=None if lat is None else lat.summary(),
            latency_phases_ms=None if lat is None else lat.phases,
            peak_memory=mem,
            params_added=budget_params(ep, budget, mode),
            ratios={},
            utilisation=None if lat is None else peak.utilisation(count.complete.total, lat.median, machine["gpu"], dtype),
            is_full=budget == ep.full_budget,
            repeats=0 if meta else repeats,
            warmup=0 if meta else warmup,
            machine=machine,
            flops_profiler=count.profiler.total,
            flops_full=count.complete.total,
            torch_version=torch.__version__,
            mode=mode,
        )
        if full is None:
            full = rec
        rec.ratios = {
            "flops_profiler": rec.flops_profiler / full.flops_profiler,
            "flops_full": rec.flops_full / full.flops_full,
            "latency": None if lat is None else rec.latency_ms["median"] / full.latency_ms["median"],
        }
        records.append(rec)
        if on_record is not None:
            on_record(rec)
    return records
