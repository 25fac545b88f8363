"""Profile budgets of one policy: the measurement and the runner behind ``eebench profile``.

    >>> from eebench.profiling.record import profile_budgets
    >>> recs = profile_budgets("smolvla-tiny", ["4,6,3"], device="meta", mode="truncate")
    >>> recs[0].vad, recs[1].vad, recs[1].params_added["budget"]
    ([8, 8, 10], [4, 6, 3], 0)

A :class:`BudgetProfile` is everything one budget's measurement found (for the table and
``--json``); :meth:`BudgetProfile.store_record` turns it into the results store's one
:class:`~eebench.store.ProfileRecord`.

Every budget gets one action-generation call at batch 1 counted three times (the paper's
``torch.profiler`` convention, the complete ``FlopCounterMode`` count and fvcore's, one FLOP per
multiply-add: :mod:`eebench.profiling.modules`), an analytic count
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
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field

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
    gflops_fvcore: float | None = None  # fvcore's convention (eebench.profiling.modules)
    flops_fvcore: int = 0
    fvcore_unsupported: dict = field(default_factory=dict)  # operators fvcore counts as 0 -> occurrences
    modules: dict | None = None  # --by-module: fvcore's module tree ({"depth", "rows", "tree"})
    eebench_version: str = __version__
    torch_version: str = ""
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    mode: str = modes.DEFAULT_MODE
    policy_id: str = ""  # the weights' identity (ExitedPolicy.policy_id), which keys the stored record
    flops_from: str = "counted"  # "counted" in this run, or "cache" (eebench.profiling.cache)
    count_s: float = 0.0  # seconds the FLOP count took when it was counted (the cold time)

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
            gflops_profiler=self.gflops_profiler, gflops_full=self.gflops_full, gflops_fvcore=self.gflops_fvcore,
            breakdown={**self.gflops_breakdown, "fvcore_unsupported": self.fvcore_unsupported,
                       "latency_phases_ms": self.latency_phases_ms,
                       "analytic": self.gflops_analytic, "ratios": self.ratios, "peak_memory": self.peak_memory},
            latency_median_ms=lat.get("median"), latency_p10_ms=lat.get("p10"), latency_p90_ms=lat.get("p90"),
            peak_memory_mb=peak, params_added=self.params_added["budget"],
            inputs={**self.inputs, "kv_synthesis": self.kv_synthesis}, mode=self.mode, policy_id=self.policy_id or None,
        )


def machine_info(device: str) -> dict:
    """Where a profile ran. On meta nothing computes, so torch (and its thread count) is not asked."""
    info = {
        "host": platform.node(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": None,
        "gpu": None,
    }
    if device != "meta":
        import torch

        info["torch_threads"] = torch.get_num_threads()
        if str(device).startswith("cuda") and torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def _check_device(device: str) -> str:
    if device == "meta" or device == "cpu":
        return device
    if device == "cuda" or device.startswith("cuda:"):
        import torch

        if not torch.cuda.is_available():
            raise EEBenchError(f"--device {device}: no CUDA GPU is visible to torch here; use --device cpu or meta")
        return device
    raise EEBenchError(f"unknown device {device!r}: choose cpu, cuda, cuda:N or meta")


def _check_dtype(dtype: str) -> str:
    if dtype not in DTYPES:
        raise EEBenchError(f"unknown dtype {dtype!r}: choose {' or '.join(DTYPES)}")
    return dtype


def budget_params(shape, budget, mode: str = modes.DEFAULT_MODE) -> dict:
    """Parameters of the base policy and of its exits; ``budget``: those this budget runs (none when truncating).

    ``shape``: an ExitedPolicy or its :class:`~eebench.profiling.cache.PolicyShape`."""
    counts = shape.parameter_counts()
    used = 0
    if not modes.truncate(mode):
        if budget.V < budget.A and budget.V in counts["vlm_exits"]:
            used += counts["vlm_exits"][budget.V]
        if budget.A < shape.expert_depth and budget.A in counts["expert_exits"]:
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


def resolve_budgets(shape, vads: Iterable[str] | None, sweep: str | None) -> list:
    """Full budget first, then ``--vad`` budgets, then the sweep's; duplicates dropped (``shape``: as budget_params)."""
    out = [shape.full_budget]
    for spec in vads or ():
        out.append(shape.budget(spec))
    if sweep:
        out.extend(shape.budgets(sweep))
    seen, unique = set(), []
    for b in out:
        if b not in seen:
            seen.add(b)
            unique.append(b)
    return unique


class _Model:
    """The policy, loaded (and cast) on first use: a profile answered from the cache never builds it."""

    def __init__(self, policy: str, exits, device: str, dtype: str, ep=None) -> None:
        self.args, self.ep, self.build_s = (policy, exits, device, dtype), ep, 0.0
        self.noise = self.batch = None

    def get(self):
        if self.ep is None:
            from eebench.policies.exited import ExitedPolicy

            policy, exits, device, _ = self.args
            t0 = time.perf_counter()
            meta = device == "meta"
            self.ep = ExitedPolicy.load(policy, exits=exits, device="cpu" if meta else device, meta=meta)
            self.build_s = time.perf_counter() - t0
            self._cast()
        elif self.batch is None:
            self._cast()
        return self.ep

    def _cast(self) -> None:
        import torch

        self.identity = self.ep.policy_id()  # before any cast: the identity is of the weights as stored
        if self.args[3] != "float32":
            self.ep.adapter.cast(getattr(torch, self.args[3]), self.ep.exits)
        self.batch = {}

    def inputs(self, lang_tokens: int):
        import torch

        ep = self.get()
        if lang_tokens not in self.batch:
            noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
            self.batch[lang_tokens] = (ep.sample_batch(1, lang_tokens=lang_tokens, seed=0),
                                       noise.to(next(ep.policy.parameters()).device))
        return self.batch[lang_tokens]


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
    cache: bool = True,
    by_module: int | None = None,
) -> list[BudgetProfile]:
    """Profile the full budget, then ``vads``, then ``sweep``'s budgets, in run ``mode``.

    FLOP counts (and, on meta, the policy's shape) come from :mod:`eebench.profiling.cache` when
    counted before; ``cache=False`` recounts them (and refreshes the cache). A policy passed as
    ``ep`` (already loaded) is counted, not looked up. ``by_module=N`` also gives each record fvcore's
    module tree to depth N (``BudgetProfile.modules``; always traced, never from the cache)."""
    from eebench.profiling import cache as caching

    mode = modes.check(mode)
    kv_synthesis = modes.kv_synthesis(mode)
    device = _check_device(device)
    _check_dtype(dtype)
    if repeats < 1 or warmup < 0:
        raise EEBenchError(f"--repeats must be >= 1 and --warmup >= 0 (got {repeats}, {warmup})")
    if lang_tokens is not None and lang_tokens < 1:
        raise EEBenchError(f"--lang-tokens must be >= 1 (got {lang_tokens})")
    if by_module is not None and by_module < 0:
        raise EEBenchError(f"--depth must be >= 0 (got {by_module})")
    meta = device == "meta"
    store = caching.CountCache(read=cache)
    key = caching.policy_key(policy, exits) if ep is None else None  # validates policy and exits first
    model = _Model(policy, exits, device, dtype, ep)
    shape = store.shape(key) if key is not None and meta else None
    if shape is None:  # describe it from the model (and keep the description)
        shape = caching.PolicyShape.of(model.get(), build_s=model.build_s)
        shape.policy_id = model.identity
        if key is not None:
            store.put_shape(key, shape)
    elif exits is not None:
        shape.check_exits(exits)
    budgets = resolve_budgets(shape, vads, sweep)  # validate everything before spending time

    n_lang = lang_tokens or shape.lang_tokens
    inputs = {**shape.inputs, "lang_tokens": n_lang}
    inputs = {k: inputs[k] for k in ("batch_size", "cameras", "image_shape", "image_size", "lang_tokens", "chunk_size",
                                     "backbone_depth", "expert_depth")}
    exits_id = model.ep.exits_id() if model.ep is not None else _exits_id(exits)
    machine = machine_info(device)
    records: list[BudgetProfile] = []
    full = None
    for budget in budgets:
        # At the full budget no layer is skipped, so every run mode computes the same thing (tested):
        # one count serves them all.
        counted_as = modes.DEFAULT_MODE if budget == shape.full_budget else mode
        ckey = None if key is None else caching.count_key(key, budget, n_lang, counted_as, dtype, device)
        count = store.count(ckey) if ckey is not None else None
        modules = None
        if count is None:
            count, modules = _count(model, budget, n_lang, mode, meta)
            if ckey is not None:
                store.put_count(ckey, count)
        if by_module is not None and modules is None:
            modules = _count_modules(model, budget, n_lang, mode)
        lat = mem = None
        if not meta:
            from eebench.profiling import latency, peak

            call = _call(model, budget, n_lang, mode)
            lat = latency.time_call(call, repeats=repeats, warmup=warmup, device=device)
            mem = latency.peak_memory(call, device=device)
        rec = BudgetProfile(
            policy=shape.source,
            policy_id=shape.policy_id,
            vad=budget.as_list(),
            device=device,
            dtype=dtype,
            kv_synthesis=kv_synthesis,
            exits=exits_id,
            inputs=inputs,
            gflops_profiler=count.totals["profiler"] * 1e-9,
            gflops_full=count.totals["complete"] * 1e-9,
            gflops_breakdown={"profiler": count.gflops["profiler"], "full": count.gflops["complete"],
                              "fvcore": count.gflops["fvcore"]},
            gflops_analytic=None if count.analytic is None else count.analytic["total"] * 1e-9,
            latency_ms=None if lat is None else lat.summary(),
            latency_phases_ms=None if lat is None else lat.phases,
            peak_memory=mem,
            params_added=budget_params(shape, budget, mode),
            ratios={},
            utilisation=None
            if lat is None
            else peak.utilisation(count.totals["complete"], lat.median, machine["gpu"], dtype),
            is_full=budget == shape.full_budget,
            repeats=0 if meta else repeats,
            warmup=0 if meta else warmup,
            machine=machine,
            flops_profiler=count.totals["profiler"],
            flops_full=count.totals["complete"],
            gflops_fvcore=count.totals["fvcore"] * 1e-9,
            flops_fvcore=count.totals["fvcore"],
            fvcore_unsupported=count.unsupported,
            modules=None if by_module is None else {"depth": by_module, "rows": modules.rows(by_module),
                                                    "tree": modules.tree(by_module)},
            torch_version=caching.versions()["torch"] or "",
            mode=mode,
            flops_from=count.source,
            count_s=count.count_s,
        )
        if full is None:
            full = rec
        rec.ratios = {
            "flops_profiler": rec.flops_profiler / full.flops_profiler,
            "flops_full": rec.flops_full / full.flops_full,
            "flops_fvcore": rec.flops_fvcore / full.flops_fvcore,
            "latency": None if lat is None else rec.latency_ms["median"] / full.latency_ms["median"],
        }
        records.append(rec)
        if on_record is not None:
            on_record(rec)
    return records


def _exits_id(exits) -> str:
    """As ExitedPolicy.exits_id, from the checkpoint's weights file (no torch needed)."""
    from eebench.policies.exits_files import exits_id

    return exits_id(exits)


def _call(model: _Model, budget, lang_tokens: int, mode: str):
    from eebench.profiling import flops

    batch, noise = model.inputs(lang_tokens)
    return flops.budget_call(model.get(), budget, batch, noise, mode)


def _count_modules(model: _Model, budget, lang_tokens: int, mode: str):
    from eebench.profiling.modules import count_modules

    batch, noise = model.inputs(lang_tokens)
    return count_modules(model.get(), budget, batch, noise, mode)


def _count(model: _Model, budget, lang_tokens: int, mode: str, meta: bool):
    """Count one budget's FLOPs (every convention) and its analytic formula, timing the count; also
    returns fvcore's module count behind its convention."""
    from eebench.profiling import analytic, flops
    from eebench.profiling.cache import Count

    t0 = time.perf_counter()
    call = _call(model, budget, lang_tokens, mode)
    count = flops.count_flops(call, steps=budget.D, meta=meta)
    modules = _count_modules(model, budget, lang_tokens, mode)
    ana = analytic.mode_flops(model.get(), budget, lang_tokens, mode)
    found = {"profiler": count.profiler, "complete": count.complete, "fvcore": modules.breakdown}
    return Count(totals={k: b.total for k, b in found.items()}, gflops={k: b.gflops() for k, b in found.items()},
                 analytic=ana, count_s=time.perf_counter() - t0, unsupported=modules.unsupported), modules
