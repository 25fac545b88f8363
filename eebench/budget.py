"""Compute budgets (V, A, D): backbone exit depth, expert exit depth, Euler denoising steps.

    >>> b = Budget.parse("16,24,3")
    >>> b.validate(backbone_depth=32, expert_depth=32, vlm_exits=[8, 16, 24], expert_exits=[8, 16, 24])
    Budget(V=16, A=24, D=3)
    >>> Budget.full(32, 32, 10)
    Budget(V=32, A=32, D=10)
    >>> str(b), b.key
    ('(16,24,3)', '16,24,3')
    >>> Budget.parse(str(b)) == Budget.parse(b.key) == b
    True

One object from the command line to the model: ``str(b)`` is its one string form (tables,
summaries, labels), ``b.key`` its one key form (the ``"V,A,D"`` keys of stored JSON such as a
controller episode's ``budget_counts``); :meth:`Budget.parse` reads both.

Depths count layers from 1: V=16 runs backbone layers 1..16, then the exit attached at 16.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from eebench.errors import EEBenchError


@dataclass(frozen=True, order=True)
class Budget:
    V: int
    A: int
    D: int

    @classmethod
    def parse(cls, text: str) -> Budget:
        """Parse ``"V,A,D"`` (also accepts ``(V,A,D)`` and spaces)."""
        parts = [p.strip() for p in str(text).strip().strip("()[]").split(",")]
        if len(parts) != 3 or not all(p.lstrip("-").isdigit() for p in parts):
            raise EEBenchError(f"budget {text!r} is not V,A,D: give three integers, e.g. --vad 16,24,3")
        return cls(*(int(p) for p in parts))

    @classmethod
    def full(cls, backbone_depth: int, expert_depth: int, steps: int) -> Budget:
        return cls(backbone_depth, expert_depth, steps)

    def validate(
        self,
        backbone_depth: int,
        expert_depth: int,
        vlm_exits: Iterable[int] = (),
        expert_exits: Iterable[int] = (),
    ) -> Budget:
        """Check the budget against a policy's depths and attached exits; return self or raise."""
        valid_v = sorted(set(vlm_exits) | {backbone_depth})
        valid_a = sorted(set(expert_exits) | {expert_depth})
        problems = []
        if self.V not in valid_v:
            problems.append(f"V={self.V} is not one of {valid_v}")
        if self.A not in valid_a:
            problems.append(f"A={self.A} is not one of {valid_a}")
        if self.D < 1:
            problems.append(f"D={self.D} must be >= 1")
        if problems:
            raise EEBenchError(
                f"impossible budget {self}: {'; '.join(problems)} "
                f"(V: backbone depth {backbone_depth} or an attached VLM exit; "
                f"A: expert depth {expert_depth} or an attached expert exit)"
            )
        return self

    def as_list(self) -> list[int]:
        """``[V, A, D]``, for JSON documents."""
        return [self.V, self.A, self.D]

    @property
    def key(self) -> str:
        """``"V,A,D"``: the budget as a key of stored JSON (``budget_counts``, ``chunk_budgets``)."""
        return f"{self.V},{self.A},{self.D}"

    def __str__(self) -> str:
        return f"({self.V},{self.A},{self.D})"


def sweep_budgets(full: Budget, vlm_exits: Iterable[int], expert_exits: Iterable[int], sweep: str = "grid",
                  steps: Iterable[int] = (1, 2, 3, 5, 10)) -> list[Budget]:
    """Single-axis sweeps (``v``, ``a``, ``d``) or every combination (``grid``) of a policy's exits, full budget first.

    >>> sweep_budgets(Budget(8, 8, 10), [2, 4], [4], "v")
    [Budget(V=8, A=8, D=10), Budget(V=2, A=8, D=10), Budget(V=4, A=8, D=10)]
    """
    vs, as_ = sorted(vlm_exits) + [full.V], sorted(expert_exits) + [full.A]
    ds = sorted(set(steps) | {full.D})
    if sweep == "v":
        out = [Budget(v, full.A, full.D) for v in vs]
    elif sweep == "a":
        out = [Budget(full.V, a, full.D) for a in as_]
    elif sweep == "d":
        out = [Budget(full.V, full.A, d) for d in ds]
    elif sweep == "grid":
        out = [Budget(v, a, d) for v in vs for a in as_ for d in ds]
    else:
        raise EEBenchError(f"unknown sweep {sweep!r}: choose v, a, d or grid")
    return [full] + [b for b in out if b != full]
