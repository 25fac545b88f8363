"""Self-check of an exit-enabled policy against stock lerobot (``eebench verify``).

    >>> from eebench.policies.exited import ExitedPolicy
    >>> from eebench.verify import verify
    >>> report = verify(ExitedPolicy.load("smolvla-tiny"))
    >>> report.passed, report.full_budget_max_abs_diff
    (True, 0.0)

Three checks on one sample input (a checkpoint's weights were checked when it loaded: every
tensor of the policy came from its ``model.safetensors``, reported as ``tensors_loaded``):
(a) the full budget equals lerobot's own ``predict_action_chunk`` with the same noise, bit for bit;
(b) for every backbone layer, K/V synthesised from a state equal what that layer itself projects
    from the same state (lerobot's attention code), within ``KV_TOLERANCE``;
(c) every budget over the attached exits runs and returns finite actions of the right shape. The
    grid runs through one chunk's shared computation (:mod:`eebench.policies.chunk`, as a controller
    runs its ladder: the prefix once, each backbone layer once), so it also checks at this policy's
    size that a shared run equals a fresh ``predict_action_chunk``, bit for bit, for the smallest and
    the full budget of the grid.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import torch

from eebench.budget import Budget

KV_TOLERANCE = 1e-6
GRID_STEPS = 2  # D for the budget grid of check (c): two steps exercise the cache reuse between steps


@dataclass
class BudgetCheck:
    vad: list[int]
    shape: list[int]
    finite: bool
    ok: bool


@dataclass
class VerifyReport:
    policy: str
    family: str
    backbone_depth: int
    expert_depth: int
    vlm_exits: list[int]
    expert_exits: list[int]
    full_budget: list[int]
    full_budget_max_abs_diff: float
    full_budget_ok: bool
    kv_max_abs_diff: dict[int, float]  # 1-based backbone layer -> max |synthesised - projected| over K and V
    kv_ok: bool
    budgets: list[BudgetCheck] = field(default_factory=list)
    budgets_ok: bool = True
    shared_vs_fresh_max_abs_diff: dict[str, float] = field(default_factory=dict)
    """Per budget "(V,A,D)": max |shared run - fresh predict_action_chunk| (must be 0: bit for bit)."""
    seconds: float = 0.0
    tensors_loaded: list[int] | None = None  # (from the checkpoint, in the policy); None: built from a preset

    @property
    def passed(self) -> bool:
        return self.full_budget_ok and self.kv_ok and self.budgets_ok and self.shared_ok

    @property
    def shared_ok(self) -> bool:
        return all(d == 0.0 for d in self.shared_vs_fresh_max_abs_diff.values())

    def to_dict(self) -> dict:
        d = asdict(self)
        d["passed"], d["shared_ok"] = self.passed, self.shared_ok
        d["kv_max_abs_diff"] = {str(k): v for k, v in self.kv_max_abs_diff.items()}
        return d


def _max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a.to(torch.float64) - b.to(torch.float64)).abs().max().item()


@torch.no_grad()
def verify(ep, seed: int = 0, lang_tokens: int | None = None, progress=None) -> VerifyReport:
    """Run checks (a), (b), (c) on ``ep`` (an ExitedPolicy); ``progress(label)`` is called per step."""
    start = time.perf_counter()
    step = progress or (lambda _label: None)
    batch = ep.sample_batch(batch_size=1, lang_tokens=lang_tokens, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    device = next(ep.policy.parameters()).device
    noise = torch.randn(ep.noise_shape(1), generator=gen).to(device)
    action_dim = ep.policy.config.action_feature.shape[0]
    chunk = ep.noise_shape(1)[1]

    # (a) full budget against the stock policy, same input and noise.
    step("full budget vs stock lerobot")
    stock = ep.policy.predict_action_chunk(dict(batch), noise=noise.clone())
    ours = ep.predict_action_chunk(dict(batch), ep.full_budget, noise=noise.clone())
    full_diff = _max_abs(stock, ours)

    # (b) K/V synthesis identity on the state the first backbone layer consumes.
    hidden, position_ids = ep.adapter.prefix_states(dict(batch))
    pad = torch.ones(hidden.shape[:2], dtype=torch.bool, device=hidden.device)
    kv = {}
    for layer in range(1, ep.backbone_depth + 1):
        step(f"K/V synthesis, layer {layer}")
        k_syn, v_syn = ep.adapter.synthesise_kv(layer, hidden, position_ids)
        k_ref, v_ref = ep.adapter.layer_kv(layer, hidden, position_ids, pad)
        kv[layer] = max(_max_abs(k_syn, k_ref), _max_abs(v_syn, v_ref))

    # (c) every (V, A) over the attached exits, through one chunk's shared work; its two ends also fresh.
    checks, shared = [], {}
    grid = [Budget(v, a, GRID_STEPS) for v in ep.vlm_exits + [ep.backbone_depth]
            for a in ep.expert_exits + [ep.expert_depth]]
    with ep.chunk(dict(batch), noise.clone()) as c:
        for budget in grid:
            step(f"budget {budget}")
            actions = shared[budget] = c.run(budget)
            shape = list(actions.shape)
            finite = bool(torch.isfinite(actions).all())
            checks.append(BudgetCheck(budget.as_list(), shape, finite, finite and shape == [1, chunk, action_dim]))
    fresh = {}
    for budget in dict.fromkeys([grid[0], grid[-1]]):
        step(f"budget {budget}, fresh")
        fresh[str(budget)] = _max_abs(shared[budget], ep.predict_action_chunk(dict(batch), budget, noise=noise.clone()))

    return VerifyReport(
        policy=ep.loaded.source,
        family=ep.loaded.family,
        backbone_depth=ep.backbone_depth,
        expert_depth=ep.expert_depth,
        vlm_exits=ep.vlm_exits,
        expert_exits=ep.expert_exits,
        full_budget=ep.full_budget.as_list(),
        full_budget_max_abs_diff=full_diff,
        full_budget_ok=full_diff == 0.0,
        kv_max_abs_diff=kv,
        kv_ok=all(d <= KV_TOLERANCE for d in kv.values()),
        budgets=checks,
        budgets_ok=all(c.ok for c in checks),
        shared_vs_fresh_max_abs_diff=fresh,
        seconds=time.perf_counter() - start,
        tensors_loaded=list(ep.loaded.meta["tensors_loaded"]) if "tensors_loaded" in ep.loaded.meta else None,
    )
