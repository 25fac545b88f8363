"""fvcore's view of one budgeted call: FLOPs and parameters per module, in fvcore's convention.

    >>> from eebench.policies.exited import ExitedPolicy
    >>> from eebench.profiling.modules import count_modules
    >>> ep = ExitedPolicy.load("smolvla-tiny", meta=True)
    >>> count = count_modules(ep, ep.budget("4,6,3"))
    >>> count.total == count.by_module[""] == count.breakdown.total
    True
    >>> count.rows(depth=1)[0]["module"], count.rows(depth=1)[0]["flops"] == count.total
    ('call', True)

fvcore (``fvcore.nn.FlopCountAnalysis``) traces the call with ``torch.jit`` and counts the
operators it has a formula for: one fused multiply-add is **one** FLOP (a matmul counts half of
the complete convention), normalisations and upsampling count, element-wise arithmetic and
scaled-dot-product attention do not. What fvcore cannot count is listed in ``unsupported``
(operator -> occurrences), never silently taken as zero.

Tracing a whole ``predict_action_chunk`` needs one adjustment (:func:`tracing`): under
``torch.jit`` tracing a tensor's sizes are 0-d tensors, and transformers' mask builders then
read ``q_length.shape[0]`` of one (``IndexError: tuple index out of range``, from the SigLIP
vision model's ``create_bidirectional_mask``). The call is traced as one module, ``call``, whose
children are the policy (``call.policy``) and its exits (``call.exits``), so every FLOP belongs to
a module and the module tree sums to the total by construction. The budget's Python control flow
is unrolled by the trace: skipped layers are never called (``run`` is False) and each Euler step
is counted.

Phases (:mod:`eebench.phases`) reach the trace as ``record_function`` ranges, which
``torch.jit`` records as operators: fvcore meets them in program order, so the per-phase
breakdown is attributed exactly as the profiler convention's is.
"""

from __future__ import annotations

import contextlib
import warnings
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from numbers import Number

from eebench.profiling.flops import LEAF_BUCKETS, RANGE_PREFIX, FlopBreakdown, _RangeListener, meta_device, on_meta

_ENTER = "profiler::_record_function_enter_new"
_EXIT = "profiler::_record_function_exit"
ROOT = "call"  # the traced module's name in rows (fvcore names it "")
# operator name parts of the kinds the other conventions count: an unsupported one of these matters
COMPUTE_OPS = ("mm", "matmul", "einsum", "linear", "conv", "attention")


@contextlib.contextmanager
def tracing() -> Iterator[None]:
    """transformers' mask arguments as Python ints under ``torch.jit`` tracing (undone on exit)."""
    import torch
    import transformers.masking_utils as masking

    original = masking._preprocess_mask_arguments

    def as_ints(*args, **kwargs):
        return tuple(int(x) if isinstance(x, torch.Tensor) and x.dim() == 0 and not x.is_floating_point() else x
                     for x in original(*args, **kwargs))

    masking._preprocess_mask_arguments = as_ints
    try:
        yield
    finally:
        masking._preprocess_mask_arguments = original


@dataclass
class ModuleCount:
    """fvcore's count of one call: per module (ancestors include descendants), per phase, per operator."""

    breakdown: FlopBreakdown  # fvcore FLOPs per phase bucket (sums to ``total``)
    by_module: dict[str, int]  # module name ("" = the call) -> FLOPs of it and everything inside it
    params: dict[str, int]  # module name -> parameters (the call's modules, run or not)
    run: set[str]  # modules the call ran
    phases: dict[str, set[str]]  # module name -> phases it ran in
    unsupported: dict[str, int]  # operators fvcore has no formula for -> occurrences (counted as 0)
    by_op: dict[str, int] = field(default_factory=dict)  # fvcore's operator names -> FLOPs

    @property
    def total(self) -> int:
        return self.by_module[""]

    def role(self, name: str) -> str:
        """What a module is in this budget where that is not its name: not run, an exit head, KV synthesis."""
        parts = name.split(".")
        if name and name not in self.run:
            return "not run"
        if parts[:2] == ["exits", "vlm"] and len(parts) >= 3:
            return f"VLM exit V={parts[2]}"
        if parts[:2] == ["exits", "expert"] and len(parts) >= 3:
            return f"expert exit A={parts[2]}"
        if self.phases.get(name) == {"kv_synthesis"}:  # a skipped layer's projections, run only to fill its K/V
            return "KV synthesis"
        return ""

    def rows(self, depth: int = 3) -> list[dict]:
        """The module tree to ``depth`` levels below the call, in module order (depth 0: the call only).

        A module whose children are shown and which runs operators of its own (attention written
        in its ``forward``, eebench's budgeted control flow in the call's) gets a first child row
        ``<name>.(own)`` holding them, so every level's rows sum to their parent.
        """
        out = []
        names = list(self.params)
        for name in names:
            level = 0 if not name else name.count(".") + 1
            if level > depth:
                continue
            flops = self.by_module.get(name, 0)
            out.append({"module": ROOT if not name else f"{ROOT}.{name}", "depth": level, "params": self.params[name],
                        "flops": flops, "run": not name or name in self.run, "role": self.role(name)})
            prefix = f"{name}." if name else ""
            children = [n for n in names if n.startswith(prefix) and n and n.count(".") == level]
            own = flops - sum(self.by_module.get(n, 0) for n in children)
            if own and children and level < depth:
                out.append({"module": f"{out[-1]['module']}.(own)", "depth": level + 1, "params": 0, "flops": own,
                            "run": True, "role": "outside submodules"})
        return out

    def tree(self, depth: int = 3) -> dict:
        """The rows as nested ``{"module", "params", "flops", "run", "role", "children"}`` (``--json``)."""
        rows = self.rows(depth)
        root = {**rows[0], "children": []}
        stack = [root]
        for row in rows[1:]:
            node = {k: v for k, v in row.items() if k != "depth"} | {"children": []}
            del stack[row["depth"]:]
            stack[-1]["children"].append(node)
            stack.append(node)
        root.pop("depth")
        return root


class _Call:
    """The budgeted call as one ``nn.Module`` (children ``policy`` and ``exits``) over the batch's tensors."""

    def __new__(cls, ep, budget, batch: dict, noise, mode: str):
        import torch

        names = [k for k, v in batch.items() if isinstance(v, torch.Tensor)]

        class Call(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.policy = ep.policy
                self.exits = ep.exits

            def forward(self, *tensors):
                inputs = {**batch, **dict(zip(names, tensors))}
                return ep.predict_action_chunk(inputs, budget, noise=noise, mode=mode)

        return Call(), tuple(batch[k] for k in names)


def parameter_table(ep, depth: int = 3) -> str:
    """fvcore's ``parameter_count_table`` of the policy with its exits (rows ``policy...``, ``exits...``)."""
    import torch
    from fvcore.nn import parameter_count_table

    holder = torch.nn.Module()
    holder.policy, holder.exits = ep.policy, ep.exits
    return parameter_count_table(holder, max_depth=depth)


def _phase_handles(analysis, breakdown: FlopBreakdown) -> dict:
    """fvcore's own operator handles, each also filing its count under the phase open in the trace."""
    open_phases: list[str] = []

    def attributed(kind, handle):
        def count(inputs, outputs):
            result = handle(inputs, outputs)
            flops = result if isinstance(result, Number) else sum(result.values())
            phase = open_phases[-1] if open_phases else None
            breakdown.add(LEAF_BUCKETS.get(phase, "other"), kind, int(flops))
            return result

        return count

    def enter(inputs, outputs):
        name = inputs[0].toIValue()
        if isinstance(name, str) and name.startswith(RANGE_PREFIX):
            open_phases.append(name[len(RANGE_PREFIX):])
        else:  # a range that is not a phase: kept on the stack so exits pair up
            open_phases.append(open_phases[-1] if open_phases else None)
        return 0

    def leave(inputs, outputs):
        if open_phases:
            open_phases.pop()
        return 0

    handles = {kind: attributed(kind, h) for kind, h in analysis._op_handles.items() if h is not None}
    return {**handles, _ENTER: enter, _EXIT: leave}


def count_modules(ep, budget, batch: dict | None = None, noise=None, mode: str = "exits") -> ModuleCount:
    """fvcore's per-module count of one ``predict_action_chunk`` of ``ep`` at ``budget`` (batch 1 by default)."""
    import torch
    from fvcore.nn import FlopCountAnalysis, parameter_count

    from eebench import phases

    budget = ep.budget(budget)
    if batch is None:
        batch = ep.sample_batch(1, seed=0)
    if noise is None:
        noise = torch.randn(ep.noise_shape(1), generator=torch.Generator().manual_seed(0))
        noise = noise.to(next(ep.policy.parameters()).device)
    module, inputs = _Call(ep, budget, batch, noise, mode)
    names = {m: n for n, m in module.named_modules()}
    ran: dict[str, set[str]] = {}

    def seen(mod, args):
        ran.setdefault(names[mod], set()).add(phases.current() or "")

    breakdown = FlopBreakdown(steps=budget.D)
    hooks = []
    meta = meta_device() if on_meta(ep) else contextlib.nullcontext()
    try:
        with warnings.catch_warnings(), meta, tracing(), torch.no_grad(), ep.adapter.phase_hooks(), \
                phases.tracking(_RangeListener()):
            # fvcore 0.1.5 calls torch.jit.script (deprecated in torch 2.11) for its own helpers
            warnings.filterwarnings("ignore", category=DeprecationWarning, message=".*torch.jit.script.*")
            # after the adapter's phase hooks, so a module marked as a phase is seen inside it
            hooks = [m.register_forward_pre_hook(seen) for m in names]
            analysis = FlopCountAnalysis(module, inputs)
            analysis.unsupported_ops_warnings(False).uncalled_modules_warnings(False).tracer_warnings("none")
            analysis.set_op_handle(**_phase_handles(analysis, breakdown))
            by_module = dict(analysis.by_module())
    finally:
        for h in hooks:
            h.remove()
    unsupported = Counter(analysis.unsupported_ops())
    if by_module[""] != breakdown.total:  # would mean an operator escaped attribution
        raise AssertionError(f"fvcore phase breakdown {breakdown.total} != fvcore total {by_module['']}")
    run = {n for n in ran if n} | {n for n in by_module if n and by_module[n]}
    counts = parameter_count(module)
    params = {n: counts.get(n, 0) for n in names.values()}  # modules only (fvcore also lists each parameter)
    return ModuleCount(breakdown=breakdown, by_module=by_module, params=params, run=run,
                       phases={n: {p for p in ps if p} for n, ps in ran.items()}, unsupported=dict(unsupported),
                       by_op=dict(analysis.by_operator()))
