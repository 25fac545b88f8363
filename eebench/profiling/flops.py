"""FLOPs of one action-generation call, in two conventions, attributed to phases.

* ``profiler``: the paper's number. ``torch.profiler`` with ``with_flops=True``, summed over
  operators. It counts only conv2d (0 with transformers' string padding), mm, addmm, bmm,
  baddbmm, mul and add, and 0 for scaled-dot-product attention.
* ``complete``: ``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention),
  with a formula registered for the CPU attention kernel
  ``aten._scaled_dot_product_flash_attention_for_cpu`` so SDPA counts on CPU as on GPU. It counts
  no element-wise arithmetic. The two are measured in separate calls, never nested.

Phases come from ``eebench.phases`` marks the adapter makes (plus its ``phase_hooks``): every
operator is attributed to the innermost phase running when it is dispatched (complete count) or
to the innermost ``record_function`` range enclosing it (profiler), so the breakdown sums to the
total by construction.

``meta_device()`` makes counting on ``torch.device("meta")`` work (no compute, no memory) and
give the same numbers as real compute: it is the one place where those adjustments live.
"""

from __future__ import annotations

import contextlib
import functools
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

from eebench import phases

# innermost phase -> breakdown bucket (unknown phases and unmarked code count as "other")
LEAF_BUCKETS = {
    None: "other",
    "prefix": "other",
    "backbone_norm": "other",
    "vision": "vision",
    "backbone": "backbone_layers",
    "vlm_exit": "vlm_exit",
    "kv_synthesis": "kv_synthesis",
    "expert": "expert_layers",
    "expert_exit": "expert_exit",
    "action_io": "action_io",
    "denoising": "action_io",  # the Euler update between steps
}
BUCKETS = (
    "vision",
    "backbone_layers",
    "vlm_exit",
    "kv_synthesis",
    "expert_layers",
    "expert_exit",
    "action_io",
    "other",
)
RANGE_PREFIX = "eebench.phase:"

# Profiler events that are not counted: anything inside an operator that has a kernel of its own.
# On CPU/CUDA such operators run a kernel and record no children; on the meta device many run a
# Python decomposition whose aten calls the profiler records too (gelu, layer_norm, addmm, arange).
# Only composite operators (CompositeImplicitAutograd: linear, matmul, ...) pass FLOPs on from
# their children. SDPA is composite but the convention counts it as 0 (its CPU/GPU kernels carry
# no formula; on meta it decomposes to the math path), so nothing inside it counts either.
_OPAQUE = {"aten::scaled_dot_product_attention"}


@functools.cache
def _is_composite(name: str) -> bool:
    import torch

    namespace, _, op = name.partition("::")
    try:
        overloads = getattr(getattr(torch.ops, namespace), op).overloads()
    except (AttributeError, RuntimeError):
        return False
    names = [name] if "default" in overloads else [f"{name}.{o}" for o in overloads]
    for full in names:
        try:
            if torch._C._dispatch_has_kernel_for_dispatch_key(full, "CompositeImplicitAutograd"):
                return True
        except RuntimeError:
            continue
    return False


def _hides_children(name: str, flops: int) -> bool:
    if name in _OPAQUE or flops:
        return True
    return name.startswith("aten::") and not _is_composite(name)


@dataclass
class FlopBreakdown:
    """FLOPs (integers) per phase bucket of one call with ``steps`` denoising steps."""

    steps: int = 1
    vision: int = 0
    backbone_layers: int = 0
    vlm_exit: int = 0
    kv_synthesis: int = 0
    expert_layers: int = 0  # expert layers and the expert's final norm, all steps
    expert_exit: int = 0
    action_io: int = 0  # time embedding, action in/out projections, Euler updates
    other: int = 0  # language/state embedding, masks, final backbone norm, input preprocessing
    by_op: dict = field(default_factory=dict)

    @property
    def denoising(self) -> int:
        return self.expert_layers + self.expert_exit + self.action_io

    @property
    def total(self) -> int:
        return sum(getattr(self, b) for b in BUCKETS)

    def add(self, bucket: str, op: str, flops: int) -> None:
        setattr(self, bucket, getattr(self, bucket) + int(flops))
        self.by_op[op] = self.by_op.get(op, 0) + int(flops)

    def gflops(self) -> dict:
        """The breakdown in GFLOPs, nested as reported (denoising per step and in all)."""
        g = 1e-9
        return {
            "vision": self.vision * g,
            "backbone_layers": self.backbone_layers * g,
            "vlm_exit": self.vlm_exit * g,
            "kv_synthesis": self.kv_synthesis * g,
            "denoising": {
                "expert_layers": self.expert_layers * g,
                "expert_exit": self.expert_exit * g,
                "action_io": self.action_io * g,
                "per_step": self.denoising / self.steps * g,
                "total": self.denoising * g,
            },
            "other": self.other * g,
            "total": self.total * g,
        }

    def as_dict(self) -> dict:
        d = asdict(self)
        d["total"] = self.total
        return d


# --- the complete count ------------------------------------------------------------------------

def _cpu_flash_formula():
    from torch.utils.flop_counter import sdpa_flop_count

    def cpu_flash_attention_flop(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
        return sdpa_flop_count(query_shape, key_shape, value_shape)

    return cpu_flash_attention_flop


def _phase_flop_counter_cls():
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    class PhaseFlopCounter(FlopCounterMode):
        """FlopCounterMode that also files each operator's FLOPs under the phase running now."""

        def __init__(self, steps: int = 1) -> None:
            super().__init__(display=False, custom_mapping={
                torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_flash_formula(),
            })
            self.breakdown = FlopBreakdown(steps=steps)

        def _count_flops(self, func_packet, out, args, kwargs):
            if func_packet in self.flop_registry:
                count = self.flop_registry[func_packet](*args, **kwargs, out_val=out)
                self.flop_counts["Global"][func_packet] += count
                self.breakdown.add(LEAF_BUCKETS.get(phases.current(), "other"), str(func_packet), count)
            return out

    return PhaseFlopCounter


def count_complete(fn: Callable[[], object], steps: int = 1) -> FlopBreakdown:
    """Run ``fn`` once under FlopCounterMode (SDPA counted on CPU too), attributed to phases."""
    counter = _phase_flop_counter_cls()(steps=steps)
    with phases.tracking(), counter:
        fn()
    total = counter.get_total_flops()
    if total != counter.breakdown.total:  # would mean an operator escaped attribution
        raise AssertionError(f"phase breakdown {counter.breakdown.total} != FlopCounterMode total {total}")
    return counter.breakdown


# --- the profiler convention --------------------------------------------------------------------

class _RangeListener:
    """Opens a ``record_function`` range per phase, so the profiler's event tree carries phases."""

    def __init__(self) -> None:
        self._open: list = []

    def enter(self, name: str) -> None:
        import torch

        rf = torch.autograd.profiler.record_function(RANGE_PREFIX + name)
        rf.__enter__()
        self._open.append(rf)

    def exit(self, name: str) -> None:
        self._open.pop().__exit__(None, None, None)


def _attribute_events(events, steps: int) -> FlopBreakdown:
    out = FlopBreakdown(steps=steps)
    for event in events:
        flops = getattr(event, "flops", 0) or 0
        if not flops:
            continue
        phase, nested, parent = None, False, event.cpu_parent
        while parent is not None:
            name = parent.name
            if name.startswith(RANGE_PREFIX):
                if phase is None:
                    phase = name[len(RANGE_PREFIX):]
            elif _hides_children(name, getattr(parent, "flops", 0) or 0):
                nested = True
                break
            parent = parent.cpu_parent
        if not nested:
            out.add(LEAF_BUCKETS.get(phase, "other"), event.name, flops)
    return out


def _attribute_kineto(results, steps: int) -> FlopBreakdown:
    """Same attribution as ``_attribute_events`` from the raw kineto events (nesting from times).

    Building ``prof.events()`` (a Python object tree) takes longer than the profiled call itself
    for a real-size policy on meta (~200 k events); the raw events carry name, flops and times.
    """
    out = FlopBreakdown(steps=steps)
    by_thread: dict[int, list] = defaultdict(list)
    for e in results.events():
        if e.device_type().name != "CPU":
            continue
        by_thread[e.start_thread_id()].append((e.start_ns(), -e.end_ns(), e.name(), e.flops()))
    for rows in by_thread.values():
        rows.sort()
        stack: list[tuple[int, str | None, bool]] = []  # (end, phase inside, children hidden)
        for start, neg_end, name, flops in rows:
            end = -neg_end
            while stack and stack[-1][0] <= start and stack[-1][0] < end:
                stack.pop()
            phase, hidden = (stack[-1][1], stack[-1][2]) if stack else (None, False)
            if flops and not hidden:
                out.add(LEAF_BUCKETS.get(phase, "other"), name, flops)
            if name.startswith(RANGE_PREFIX):
                stack.append((end, name[len(RANGE_PREFIX):], hidden))
            else:
                stack.append((end, phase, hidden or _hides_children(name, flops)))
    return out


def count_profiler(fn: Callable[[], object], steps: int = 1) -> FlopBreakdown:
    """Run ``fn`` once under ``torch.profiler(with_flops=True)`` and sum FLOPs per phase."""
    import warnings

    from torch.profiler import ProfilerActivity, profile

    listener = _RangeListener()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with profile(activities=[ProfilerActivity.CPU], with_flops=True, record_shapes=True) as prof:
            with phases.tracking(listener):
                fn()
        results = getattr(prof.profiler, "kineto_results", None)
        if results is not None and hasattr(results, "events"):
            return _attribute_kineto(results, steps)
        return _attribute_events(prof.events(), steps)


# --- the meta device ----------------------------------------------------------------------------

@contextlib.contextmanager
def meta_device() -> Iterator[None]:
    """Adjustments that let a policy run on ``torch.device("meta")`` as it runs for real.

    1. ``torch.fx.experimental._config.meta_nonzero_assume_all_nonzero = True``: SigLIP indexes
       position ids with a boolean mask (``aten.nonzero``), which has no data-free shape otherwise.
    2. transformers' SDPA mask shortcuts (``_ignore_bidirectional_mask_sdpa``,
       ``_ignore_causal_mask_sdpa``) call ``padding_mask.all()``, which a meta tensor cannot
       answer: on meta they decide as for a mask with no padding (profiling inputs have none), so
       the same attention kernel and mask path are taken as in real compute.

    Both are undone on exit.
    """
    import torch.fx.experimental._config as fx_config
    import transformers.masking_utils as masking

    saved_nonzero = fx_config.meta_nonzero_assume_all_nonzero
    saved = {name: getattr(masking, name) for name in ("_ignore_bidirectional_mask_sdpa", "_ignore_causal_mask_sdpa")
             if hasattr(masking, name)}

    def no_padding_on_meta(original):
        def shortcut(padding_mask=None, *args, **kwargs):
            if padding_mask is not None and getattr(padding_mask, "device", None) is not None \
                    and padding_mask.device.type == "meta":
                padding_mask = None
            return original(padding_mask, *args, **kwargs)

        return shortcut

    fx_config.meta_nonzero_assume_all_nonzero = True
    for name, original in saved.items():
        setattr(masking, name, no_padding_on_meta(original))
    try:
        yield
    finally:
        fx_config.meta_nonzero_assume_all_nonzero = saved_nonzero
        for name, original in saved.items():
            setattr(masking, name, original)


def on_meta(ep) -> bool:
    return next(ep.policy.parameters()).device.type == "meta"


# --- one budget ---------------------------------------------------------------------------------

@dataclass
class FlopCount:
    profiler: FlopBreakdown
    complete: FlopBreakdown


def budget_call(ep, budget, batch: dict, noise, mode: str = "exits") -> Callable[[], object]:
    """The measured call: one ``predict_action_chunk`` at ``budget`` in ``mode`` with the adapter's phase hooks."""

    def call():
        with ep.adapter.phase_hooks():
            return ep.predict_action_chunk(batch, budget, noise=noise, mode=mode)

    return call


def count_flops(fn: Callable[[], object], steps: int = 1, meta: bool = False) -> FlopCount:
    """Both conventions for ``fn`` (two separate runs; never nested)."""
    import torch

    ctx = meta_device() if meta else contextlib.nullcontext()
    with ctx, torch.no_grad():
        profiler = count_profiler(fn, steps)
        complete = count_complete(fn, steps)
    return FlopCount(profiler=profiler, complete=complete)


def count_budget(ep, budget, batch: dict, noise, mode: str = "exits") -> FlopCount:
    """FLOPs of one action-generation call of ``ep`` at ``budget`` in ``mode`` (on ep's device, meta included)."""
    budget = ep.budget(budget)
    return count_flops(budget_call(ep, budget, batch, noise, mode), steps=budget.D, meta=on_meta(ep))
