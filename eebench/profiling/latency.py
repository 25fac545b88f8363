"""Wall-clock latency of one action-generation call: median, p10, p90 after warm-up, per phase.

On CUDA every repeat is timed with CUDA events and synchronised; phase times (vision, prefix,
denoising) come from events recorded at the adapter's phase marks, read after the repeat's
synchronisation, so the marks add no synchronisation of their own. On CPU ``perf_counter``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from eebench import phases

TIMED_PHASES = ("vision", "prefix", "denoising")


def percentile(values: list[float], q: float) -> float:
    """Linear-interpolated percentile (numpy's default), q in [0, 100]."""
    xs = sorted(values)
    if not xs:
        raise ValueError("no values")
    k = (len(xs) - 1) * q / 100.0
    lo, hi = int(k), min(int(k) + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


@dataclass
class Stats:
    median: float
    p10: float
    p90: float

    @classmethod
    def of(cls, values: list[float]) -> Stats:
        return cls(statistics.median(values), percentile(values, 10), percentile(values, 90))


@dataclass
class Latency:
    """Milliseconds. ``phases``: vision, prefix (without vision), denoising; ``samples``: per repeat."""

    median: float
    p10: float
    p90: float
    repeats: int
    warmup: int
    samples: list[float] = field(default_factory=list)
    phases: dict[str, dict] = field(default_factory=dict)

    def summary(self) -> dict:
        return {"median": self.median, "p10": self.p10, "p90": self.p90}

    def as_dict(self) -> dict:
        return asdict(self)


class _PhaseClock:
    """Listener: start/stop marks for the timed phases (CUDA events or perf_counter)."""

    def __init__(self, cuda: bool) -> None:
        self.cuda = cuda
        self.marks: list[tuple[str, object, object]] = []
        self._open: list[tuple[str, object]] = []

    def _now(self):
        if self.cuda:
            import torch

            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def enter(self, name: str) -> None:
        if name in TIMED_PHASES:
            self._open.append((name, self._now()))

    def exit(self, name: str) -> None:
        if name in TIMED_PHASES and self._open and self._open[-1][0] == name:
            _, start = self._open.pop()
            self.marks.append((name, start, self._now()))

    def totals_ms(self) -> dict[str, float]:
        out = dict.fromkeys(TIMED_PHASES, 0.0)
        for name, start, end in self.marks:
            out[name] += start.elapsed_time(end) if self.cuda else (end - start) * 1e3
        out["prefix"] = max(0.0, out["prefix"] - out["vision"])  # vision runs inside the prefix
        self.marks.clear()
        return out


def _is_cuda(device) -> bool:
    return str(device).startswith("cuda")


def time_call(fn: Callable[[], object], repeats: int = 10, warmup: int = 2, device: str = "cpu",
              by_phase: bool = True) -> Latency:
    """Time ``fn`` ``repeats`` times after ``warmup`` untimed calls."""
    import torch

    cuda = _is_cuda(device)
    if repeats < 1:
        raise ValueError("repeats must be >= 1")
    with torch.no_grad():
        for _ in range(max(0, warmup)):
            fn()
        if cuda:
            torch.cuda.synchronize()
        clock = _PhaseClock(cuda)
        samples, per_phase = [], {name: [] for name in TIMED_PHASES}
        ctx = phases.tracking(clock) if by_phase else _null()
        with ctx:
            for _ in range(repeats):
                if cuda:
                    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                    start.record()
                    fn()
                    end.record()
                    torch.cuda.synchronize()
                    samples.append(start.elapsed_time(end))
                else:
                    t0 = time.perf_counter()
                    fn()
                    samples.append((time.perf_counter() - t0) * 1e3)
                if by_phase:
                    for name, ms in clock.totals_ms().items():
                        per_phase[name].append(ms)
    s = Stats.of(samples)
    phase_stats = {name: asdict(Stats.of(v)) for name, v in per_phase.items() if by_phase and v}
    return Latency(s.median, s.p10, s.p90, repeats, warmup, samples, phase_stats)


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def peak_memory(fn: Callable[[], object], device: str = "cpu") -> dict:
    """Peak memory of one call: CUDA max allocated (MiB); on CPU the process RSS growth (MiB).

    CPU RSS growth is a lower bound on the call's working set (memory already held by the
    allocator is reused without growing RSS); it is reported as such, never as a peak.
    """
    import torch

    if _is_cuda(device):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        with torch.no_grad():
            fn()
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated()
        return {
            "peak_mb": peak / 2**20,
            "peak_above_weights_mb": (peak - before) / 2**20,
            "method": "cuda_max_allocated",
        }
    try:
        import psutil
    except ImportError:
        return {"peak_mb": None, "rss_growth_mb": None, "method": "unavailable"}
    proc = psutil.Process()
    before = proc.memory_info().rss
    with torch.no_grad():
        fn()
    after = proc.memory_info().rss
    return {"peak_mb": None, "rss_growth_mb": max(0, after - before) / 2**20, "method": "cpu_rss_growth"}
