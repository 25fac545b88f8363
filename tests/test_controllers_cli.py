"""Controllers through the real rollout and CLI (smolvla-tiny, fast look, few steps)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import invoke as run_cli

from eebench.budget import Budget


def test_static_controller_executes_exactly_what_vad_executes(tiny):
    """Same noise as lerobot's own sampling: static:B through the controller path == --vad B."""
    import numpy as np

    from eebench.controllers import parse_controller
    from eebench.controllers.runtime import ControlledHandle
    from eebench.envs.metaworld import Look
    from eebench.envs.rollout import run_task

    look, b = Look("fast", 64), Budget(4, 6, 3)
    [plain] = run_task(tiny, "reach-v3", 1, look=look, max_steps=12, budgets=[b], record_actions=True)
    handle = ControlledHandle(tiny, parse_controller("static:4,6,3").bind(tiny))
    handle.task = "reach-v3"
    [ctl] = run_task(handle, "reach-v3", 1, look=look, max_steps=12, record_actions=True)
    np.testing.assert_array_equal(plain.actions, ctl.actions)
    stats = handle.episode_stats
    # smolvla-tiny executes 5 actions per chunk: 12 steps are 3 chunks
    assert stats.chunks == 3 and stats.budget_counts() == {"4,6,3": 3} and stats.chunk_budgets() == ["4,6,3"] * 3
    assert handle.instruction == "Reach a goal position"  # what the rollout handed the preprocessor


def test_bad_controller_spec_is_one_line_before_any_model(tmp_path):
    p = run_cli("eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--controller", "adaptive-stepz",
                "--results", str(tmp_path / "r.sqlite"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "did you mean 'adaptive-steps'" in p.stderr


@pytest.fixture(scope="module")
def store_with_controller(tmp_path_factory):
    """Static budgets (in this process: no second torch import), their profiles, then the controller by the CLI."""
    from eebench.evaluate import EvalRequest, evaluate

    out = tmp_path_factory.mktemp("ctl") / "r.sqlite"
    vads = ["8,8,10", "8,8,2", "8,8,1"]
    # the same step limit as the controller's episodes: the store keeps other limits apart
    evaluate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3", vads=vads, episodes=2, max_steps=20, render="fast",
                         results=str(out)), show_progress=False)
    for args in (["profile", "--policy", "smolvla-tiny", *(x for v in vads for x in ("--vad", v)), "--repeats", "1",
                  "--warmup", "0"],
                 ["eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--controller", "adaptive-steps",
                  "--episodes", "1", "--max-steps", "20", "--render", "fast", "--json"]):
        p = run_cli(*args, "--results", str(out))
        assert p.returncode == 0, p.stderr[-2000:]
    return out, json.loads(p.stdout)


def test_eval_controller_writes_budgets_per_chunk_and_controllers_lists_it(store_with_controller, tmp_path):
    from eebench.store import ResultsStore

    out, summary = store_with_controller
    spec = summary["controller"]
    assert spec == "adaptive-steps:threshold=0.05,steps=1-2-10,v=8,a=8" and summary["written"] == 1
    with ResultsStore.open(out, create=False) as store:
        [row] = store.episodes(controller=spec).to_dict("records")
        prof = store.profiles(policy="smolvla-tiny").set_index(["V", "A", "D"])
    counts, per_chunk = json.loads(row["budget_counts"]), json.loads(row["chunk_budgets"])
    # 20 steps, 5 per chunk; the episode ran no one budget: its V, A, D are empty (schema v5), not a placeholder
    assert row["chunks"] == len(per_chunk) == 4 and all(row[c] is None for c in ("V", "A", "D"))
    assert set(per_chunk) <= {"8,8,2", "8,8,10"} and counts["8,8,1"] == counts["8,8,2"] == 4
    p = run_cli("controllers", "metaworld", "--json", "--results", str(out), "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    rows = {r["name"]: r for r in doc["rows"]}
    assert {"static Full 8,8,10", "static D2 8,8,2", "static D1 8,8,1"} <= set(rows)
    ctl = rows[spec]
    assert ctl["judged"] == "training-free" and ctl["episodes"] == 1 and ctl["chunks"] == 4
    naive = sum(n * prof.loc[tuple(map(int, b.split(","))), "gflops_profiler"] for b, n in counts.items()) / 4
    assert ctl["gflops_naive_per_chunk"] == pytest.approx(naive)
    # shared: D=1 pays the prefix and one step, D=2 one more step (of its two), D=10 nine (of ten)
    work = json.loads(row["budget_work"])
    assert work["8,8,2"]["denoising"] == pytest.approx(counts["8,8,2"] / 2) and work["8,8,2"]["prefix"] == 0
    assert work["8,8,1"] == {
        "backbone_layers": 4.0,
        "denoising": 4.0,
        "kv_synthesis": 0.0,
        "prefix": 4.0,
        "vlm_exit": 0.0,
    }
    from eebench.controllers.cost import PhaseCost

    phase = {b: PhaseCost.of(json.loads(prof.loc[tuple(map(int, b.split(","))), "breakdown"])) for b in counts}
    shared = sum(phase[b].price(work[b], "gflops") for b in counts) / 4
    assert ctl["gflops_per_chunk"] == pytest.approx(shared) and shared < 0.7 * naive
    assert ctl["latency_naive_ms_per_chunk"] > ctl["latency_ms_per_chunk"]
    assert ctl["latency_ms_per_chunk"] > ctl["overhead_ms_per_chunk"] >= 0
    assert any(f.endswith(".png") for f in doc["figures"])


def test_router_eval_runs_only_the_fold_it_was_not_fitted_on(store_with_controller):
    from eebench.controllers.eval import evaluate_controller as evaluate
    from eebench.request import EvalRequest
    from eebench.store import ResultsStore

    out, _ = store_with_controller
    summary = evaluate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3", controller="router:fold=0", episodes=2,
                                   max_steps=20, render="fast", results=str(out)), show_progress=False)
    assert summary["written"] == 1 and summary["calibration_fold_skipped"] == 1
    assert summary["controller_params"]["fitted_tasks"] == ["reach-v3"]
    with ResultsStore.open(out, create=False) as store:
        rows = store.episodes(controller=summary["controller"])
    assert list(rows["seed"]) == [1001]  # fitted on seed 1000's episodes, scored on 1001 only
    assert summary["controller_params"]["fit_seeds"] == [1000]
    from eebench.controllers.compare import compare

    with ResultsStore.open(out, create=False) as store:
        doc = compare(store, "metaworld")
    [row] = [r for r in doc["rows"] if r["name"] == summary["controller"]]
    assert row["judged"] == "held-out" and row["episodes"] == 1
    again = evaluate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3", controller="router:fold=0", episodes=2,
                                 max_steps=20, render="fast", results=str(out)), show_progress=False)
    assert again["written"] == 0 and again["skipped"] == 1  # resumes: nothing run twice


def test_controller_episodes_are_the_same_on_worker_processes_and_in_batches(tmp_path):
    """``eval --controller --workers 2``: each worker rebuilds the policy and runs its copy of the
    bound controller; ``--batch-size 2`` steps a task's episodes together; every episode's row
    (outcome, budgets per chunk, work) equals one process's at batch 1. The workers run on a kept
    pool (``testbed build``'s) that served a static evaluation first: the same processes, their
    loaded policy and envs serve the controller, and its rows are still one process's."""
    from eebench.backends import LocalBackend
    from eebench.controllers.eval import evaluate_controller
    from eebench.evaluate import evaluate
    from eebench.request import EvalRequest
    from eebench.store import ResultsStore

    cols = ["task", "seed", "success", "reward", "steps", "chunks", "chunk_budgets", "budget_counts", "budget_work"]
    rows = {}
    with LocalBackend(2, keep_workers=True) as pool:
        static = evaluate(EvalRequest(policy="smolvla-tiny", tasks="reach-v3,push-v3", episodes=2, max_steps=10,
                                      render="fast", workers=2, batch_size=1, results=str(tmp_path / "static.sqlite")),
                          show_progress=False, backend=pool)
        assert static["written"] == 4
        pids = pool.pids
        assert len(pids) == 2
        for workers, batch in ((1, 1), (2, 1), (1, 2)):
            out = tmp_path / f"w{workers}b{batch}.sqlite"
            summary = evaluate_controller(EvalRequest(
                policy="smolvla-tiny", tasks="reach-v3,push-v3", controller="adaptive-steps:threshold=0.1", episodes=2,
                max_steps=10, render="fast", workers=workers, batch_size=batch, results=str(out)), show_progress=False,
                backend=pool if workers == 2 else None)
            assert summary["written"] == 4
            with ResultsStore.open(out, create=False) as store:
                stored = store.episodes(controller=summary["controller"])
            rows[workers, batch] = stored[cols].sort_values(["task", "seed"])
        assert pool.pids == pids  # the same two processes served both evaluations
    assert pool.pids == []
    assert rows[1, 1].to_dict("records") == rows[2, 1].to_dict("records")
    # --batch-size 2: both episodes of a task stepped together, each choosing its own budgets:
    # the same rows, the summed reward up to a batched matmul's round-off
    assert rows[1, 1].drop(columns="reward").to_dict("records") == rows[1, 2].drop(columns="reward").to_dict("records")
    np.testing.assert_allclose(rows[1, 1]["reward"], rows[1, 2]["reward"], rtol=1e-6)


def test_controllers_tables_fit_80_columns_with_shared_and_naive_costs(store_with_controller, tmp_path):
    """Two tables (success; cost per chunk), each no wider than 80 columns on a wider terminal and
    unfolded at 80; the controller by its short label, shared beside naive GFLOPs, its full spec below."""
    out, summary = store_with_controller
    texts = {}
    for columns in ("200", "80"):
        p = run_cli("controllers", "metaworld", "--results", str(out), "--no-plot", env={"COLUMNS": columns})
        assert p.returncode == 0, p.stderr
        lines = p.stdout.splitlines()
        assert max(len(line) for line in lines if " = " not in line) <= 80, p.stdout  # spec lines stay whole
        texts[columns] = p.stdout
    text = texts["80"]
    assert texts["200"] == text
    success = text[:text.index("cost per action chunk")]
    (row,) = [line.split() for line in success.splitlines() if line.strip().startswith("adaptive-steps t=0.05 ")]
    assert row[2] == "free"
    cost = text[text.index("cost per action chunk"):]
    (line,) = [line for line in cost.splitlines()
               if line.strip().startswith("adaptive-steps t=0.05 ") and " = " not in line]
    shared, naive = (float(x) for x in line.split()[3:5])
    assert 0 < shared < naive
    assert f"adaptive-steps t=0.05 = {summary['controller']}" in text.splitlines()
    assert "D2 (8,8,2)" in text and "naive" in cost
