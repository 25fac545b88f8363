"""How an episode's chunks meet the world: synchronously, or while the robot keeps moving.

* ``sync`` (the default, lerobot-eval's protocol): the simulator waits for every chunk; the first
  ``s`` actions of each chunk run (``s`` = the policy's ``n_action_steps``).
* ``async`` (naive asynchronous execution): at each chunk boundary the policy sees the current
  observation; while it computes, ``d`` control steps pass, in which the robot executes the next
  ``d`` actions left of the previous chunk (a hold action where none is left); the new chunk is
  executed from its index ``d``. The simulator is frozen during inference and stepped, never
  paced by a wall clock, so a run is reproducible.
* ``rtc``: ``async`` plus lerobot's real-time chunking guidance: the new chunk is computed with
  ``predict_action_chunk(batch, inference_delay=d, prev_chunk_left_over=...)``.

The delay is ``d = ceil(L * scale * f)`` control steps, ``L`` the budget's latency (seconds) from a
latency model (``ms:X`` fixed, ``table:FILE`` per budget, ``profile`` the store's measured one),
``scale`` the ``--latency-scale`` and ``f`` the control rate (Hz). All of it (the mode, the
latency model with its values, the scale, ``f`` and ``s``) is part of an episode's stored key
(:meth:`Execution.key`); a ``sync`` episode carries none of the delay parameters, so every
episode stored before execution modes existed is a ``sync`` one.

    >>> from eebench.budget import Budget
    >>> from eebench.execution import Execution, parse_latency
    >>> ex = Execution("async", parse_latency("ms:397"), scale=1.0, control_hz=80, horizon=5)
    >>> ex.delay(Budget(16, 16, 10)), ex.key()["latency_model"]
    (32, 'ms:397')
    >>> Execution().key()
    {'execution': 'sync', 'latency_model': 'none', 'latency_scale': 1.0, 'control_hz': 0.0, 'executed_horizon': 0}
    >>> parse_latency("ms:-3")
    Traceback (most recent call last):
    ...
    eebench.errors.EEBenchError: --latency ms:-3: give a latency in milliseconds >= 0, e.g. ms:80
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

from eebench.budget import Budget
from eebench.errors import EEBenchError, unknown

ExecutionMode = Literal["sync", "async", "rtc"]
EXECUTIONS: tuple[str, ...] = get_args(ExecutionMode)
SYNC: ExecutionMode = "sync"
NO_LATENCY = "none"
"""The stored latency model of a ``sync`` episode (it has none)."""
RTC_FAMILIES = ("smolvla", "pi0", "pi05")
"""Policy families whose lerobot policy ``supports_rtc()`` (lerobot 0.6.1; tests/test_execution.py checks)."""
MAX_TABLE_BYTES = 1 << 20
"""A latency table larger than this is refused before it is read (a table of every budget is a few kB)."""


def check_execution(mode: str) -> ExecutionMode:
    """``mode`` as an :data:`ExecutionMode`; anything else is a one-line error with a suggestion."""
    if mode not in EXECUTIONS:
        raise unknown("--execution", str(mode), EXECUTIONS)
    return mode  # type: ignore[return-value]


def _sha16(table: dict[str, float]) -> str:
    return hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:16]


def _budget_key(text: str, where: str) -> str:
    """A table's ``"V,A,D"`` key, canonical (``"8, 8,10"`` -> ``"8,8,10"``)."""
    parts = str(text).split(",")
    if len(parts) != 3 or not all(p.strip().isdigit() and int(p) >= 1 for p in parts):
        raise EEBenchError(f"{where}: key {text!r} is not a budget \"V,A,D\" of positive integers, e.g. \"8,8,10\"")
    return ",".join(str(int(p)) for p in parts)


def _latency_value(value, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
        raise EEBenchError(f"{where}: latency of {key} is {value!r}; give milliseconds as a number >= 0")
    return float(value)


@dataclass(frozen=True)
class LatencyModel:
    """Where a budget's per-chunk latency comes from: ``kind`` ``ms`` (one fixed latency),
    ``table`` (a file's per-budget latencies) or ``profile`` (the results store's, resolved by the
    episode pipeline into ``table``). ``label`` is what the stored key holds: ``ms:X``,
    ``table:<hash>`` or ``profile:<device>[@<ref>]:<hash>`` (the hash is over the latencies, so
    an edited table or a re-measured profile is another model)."""

    kind: Literal["ms", "table", "profile"]
    text: str
    """As given on the command line."""
    fixed_ms: float | None = None
    table: dict[str, float] = field(default_factory=dict)
    """``"V,A,D"`` -> ms (``table``, and ``profile`` once resolved)."""
    reference_ms: float | None = None
    """``profile:REF``: the full budget's latency the profile's ratios are scaled to."""
    device: str | None = None
    """``profile``: the device whose profile records it reads."""

    @property
    def resolved(self) -> bool:
        return self.kind != "profile" or bool(self.table)

    @property
    def label(self) -> str:
        if self.kind == "ms":
            return f"ms:{self.fixed_ms:g}"
        if self.kind == "table":
            return f"table:{_sha16(self.table)}"
        if not self.table:
            raise ValueError("a profile latency model is keyed once it is resolved (eebench.realtime)")
        ref = "" if self.reference_ms is None else f"@{self.reference_ms:g}"
        return f"profile:{self.device}{ref}:{_sha16(self.table)}"

    def ms(self, budget: Budget) -> float:
        """The per-chunk latency of ``budget`` in milliseconds."""
        if self.kind == "ms":
            return float(self.fixed_ms)
        key = ",".join(str(x) for x in budget.as_list())
        if key not in self.table:
            raise EEBenchError(f"--latency {self.text} has no latency for budget {key}: add \"{key}\" to it")
        return self.table[key]

    def check_budgets(self, budgets) -> None:
        """Every budget of a run has a latency (before anything runs)."""
        for budget in budgets:
            self.ms(budget)


def read_latency_table(path: str, where: str) -> dict[str, float]:
    """A latency table file: a JSON object ``{"V,A,D": ms}``, checked strictly, keys made canonical."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise EEBenchError(f"{where}: no such file {path}; give a JSON file mapping \"V,A,D\" to milliseconds")
    if file.stat().st_size > MAX_TABLE_BYTES:
        raise EEBenchError(f"{where}: {path} is over {MAX_TABLE_BYTES // 1024} KiB; a latency table maps budgets "
                           "\"V,A,D\" to milliseconds")
    try:
        data = json.loads(file.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise EEBenchError(f"{where}: {path} is not JSON ({str(err).splitlines()[0]}); give an object "
                           "{\"V,A,D\": ms}") from None
    if not isinstance(data, dict) or not data:
        raise EEBenchError(f"{where}: {path} must hold a non-empty JSON object {{\"V,A,D\": ms}}")
    table: dict[str, float] = {}
    for key, value in data.items():
        canonical = _budget_key(key, where)
        if canonical in table:
            raise EEBenchError(f"{where}: budget {canonical} appears twice in {path}; keep one")
        table[canonical] = _latency_value(value, canonical, where)
    return table


def parse_latency(text: str) -> LatencyModel:
    """``--latency``: ``ms:X``, ``table:FILE``, ``profile`` or ``profile:REF`` (the profile's
    latencies as ratios to its full budget, times ``REF`` ms); checked before anything loads."""
    text = str(text).strip()
    where = f"--latency {text}"
    kind, _, rest = text.partition(":")
    if kind == "ms":
        try:
            value = float(rest)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value < 0:
            raise EEBenchError(f"{where}: give a latency in milliseconds >= 0, e.g. ms:80")
        return LatencyModel("ms", text, fixed_ms=value)
    if kind == "table":
        if not rest:
            raise EEBenchError(f"{where}: name the file, e.g. table:latencies.json")
        return LatencyModel("table", text, table=read_latency_table(rest, where))
    if kind == "profile":
        reference = None
        if rest:
            try:
                reference = float(rest)
            except ValueError:
                reference = math.nan
            if not math.isfinite(reference) or reference <= 0:
                raise EEBenchError(f"{where}: give the full budget's reference latency in milliseconds > 0, "
                                   "e.g. profile:397, or plain profile")
        return LatencyModel("profile", text, reference_ms=reference)
    raise EEBenchError(f"{where}: give ms:X (fixed), table:FILE (per budget) or profile (the store's measured)")


def check_scale(scale: float) -> float:
    if not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
        raise EEBenchError(f"--latency-scale {scale}: give a factor > 0 (0.5: twice as fast, 2: twice as slow)")
    return float(scale)


def check_control_hz(hz: float) -> float:
    if not (isinstance(hz, int | float) and math.isfinite(hz) and hz > 0):
        raise EEBenchError(f"--control-hz {hz}: give a control rate > 0 in Hz, or leave it out (the benchmark's own)")
    return float(hz)


def delay_steps(latency_ms: float, control_hz: float) -> int:
    """``ceil(L * f)`` control steps, ``L`` in ms; products within 1e-9 of an integer are that
    integer (a 12.5 ms latency at 80 Hz is exactly 1 step, not 2 by round-off).

        >>> delay_steps(12.5, 80), delay_steps(12.6, 80), delay_steps(0, 80), delay_steps(397, 80)
        (1, 2, 0, 32)
    """
    steps = latency_ms * control_hz / 1000.0
    near = round(steps)
    return int(near) if abs(steps - near) < 1e-9 else math.ceil(steps)


@dataclass(frozen=True)
class Execution:
    """One run's execution condition: :data:`ExecutionMode`, latency model, scale, control rate
    ``control_hz`` (f) and executed horizon ``horizon`` (s, the policy's ``n_action_steps``)."""

    mode: ExecutionMode = SYNC
    latency: LatencyModel | None = None
    scale: float = 1.0
    control_hz: float = 0.0
    horizon: int = 0

    @property
    def realtime(self) -> bool:
        """Whether the world moves during inference (``async`` or ``rtc``)."""
        return self.mode != SYNC

    @property
    def rtc(self) -> bool:
        return self.mode == "rtc"

    def latency_ms(self, budget: Budget) -> float:
        """The budget's per-chunk latency after ``scale`` (0 under ``sync``)."""
        return 0.0 if not self.realtime else self.latency.ms(budget) * self.scale

    def delay(self, budget: Budget) -> int:
        """The budget's delay ``d`` in control steps (0 under ``sync``)."""
        return delay_steps(self.latency_ms(budget), self.control_hz) if self.realtime else 0

    def key(self) -> dict:
        """The stored key columns (:data:`eebench.store.schema.EXECUTION_KEY`)."""
        if not self.realtime:
            return {"execution": SYNC, "latency_model": NO_LATENCY, "latency_scale": 1.0, "control_hz": 0.0,
                    "executed_horizon": 0}
        return {"execution": self.mode, "latency_model": self.latency.label, "latency_scale": float(self.scale),
                "control_hz": float(self.control_hz), "executed_horizon": int(self.horizon)}

    def describe(self) -> str:
        """One line for tables and logs."""
        if not self.realtime:
            return "sync"
        return (f"{self.mode}, latency {self.latency.text} x{self.scale:g} at {self.control_hz:g} Hz, "
                f"s={self.horizon}")

    def as_dict(self) -> dict:
        """What a run's provenance keeps (the latencies themselves included)."""
        out = self.key()
        if self.realtime:
            out["latency_given"] = self.latency.text
            if self.latency.table:
                out["latency_table_ms"] = dict(self.latency.table)
        return out
