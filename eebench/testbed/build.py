"""The offline testbed, end to end: demos -> train -> distil -> profile -> eval -> plots.

    $ eebench testbed build                 # the full testbed (about 45 minutes on 2 CPU cores)
    $ eebench testbed build --config ci     # minutes-sized: the same pipeline on a sliver

Every stage is cached under ``results/testbed/<config>/`` and resumable: demos keep finished tasks,
training resumes from lerobot's last checkpoint, distillation from its last checkpoint, and
evaluation skips the episodes the results store already holds. A re-run redoes nothing.

The policy is ``smolvla-testbed`` (8 layers, 4 image tokens per camera) trained from scratch on
Meta-World scripted-expert demos with lerobot's own trainer, then its exits are distilled and
the single-axis and joint budgets are evaluated on held-out seeds (1000 and up; demos use 0..999).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from eebench.errors import unknown

# Easy, medium and hard tasks; two hard ones that a small policy can learn from demonstrations.
TESTBED_TASKS = (
    "button-press-topdown,drawer-close,door-open,window-open,plate-slide,handle-press,coffee-button,"
    "sweep-into,push,push-back"
)
# Single-axis points (each axis varied alone) and two joint budgets, for the Pareto plot and heatmap.
SWEEP = ("8,8,10", "2,8,10", "4,8,10", "6,8,10", "8,2,10", "8,4,10", "8,6,10",
         "8,8,1", "8,8,2", "8,8,5", "4,6,3", "6,6,2")


@dataclass(frozen=True)
class TestbedConfig:
    """One named testbed configuration (openpi-style); every stage reads only these fields."""

    name: str
    tasks: str = TESTBED_TASKS
    demos_per_task: int = 50
    image_size: int = 64
    train_steps: int = 3000
    # One DataLoader worker decodes the next batch's PNGs while the trainer computes: measured
    # 0.44 s compute + 0.45 s data per step in one process.
    train_workers: int = 1
    train_batch: int = 64
    train_lr: float = 5e-4
    train_warmup: int = 200
    # One OpenMP thread per process: on a shared or busy 2-core machine two threads per process
    # made lerobot-train 10x slower (3.7 s/step against 0.3 s/step measured with one).
    threads: int = 1
    distil_steps: int = 800
    distil_batch: int = 16
    distil_lr: float = 5e-4
    distil_warmup: int = 50
    budgets: tuple[str, ...] = SWEEP
    eval_episodes: int = 5
    eval_max_steps: int = 300
    workers: int = 2
    profile_repeats: int = 5
    extra: dict = field(default_factory=dict, compare=False)


CONFIGS = {
    "full": TestbedConfig("full"),
    # Minutes-sized: the same stages on two tasks, a handful of demos and steps (CI runs this).
    "ci": TestbedConfig("ci", tasks="drawer-close,push", demos_per_task=2, train_steps=20, train_batch=8, train_workers=0,
                        distil_steps=6, distil_batch=4, distil_warmup=1, budgets=("8,8,10", "4,8,10", "8,4,2"),
                        eval_episodes=1, eval_max_steps=15, workers=1, profile_repeats=1),
}


def get_config(name: str) -> TestbedConfig:
    if name not in CONFIGS:
        raise unknown("testbed config", name, CONFIGS)
    return CONFIGS[name]


def build(config: TestbedConfig, root: str | Path = "results/testbed", results: str | None = None,
          plots_dir: str | Path = "results/plots", show_progress: bool = True, log=print) -> dict:
    """Run every stage (skipping what is done); returns paths and timings, also in ``build.json``."""
    from eebench.distil.trainer import DistilConfig
    from eebench.distil.trainer import train as distil
    from eebench.envs.metaworld import Look
    from eebench.evaluate import EvalRequest, evaluate
    from eebench.testbed.demos import collect_demos
    from eebench.testbed.train import train_policy

    root = Path(root) / config.name
    root.mkdir(parents=True, exist_ok=True)
    manifest_path = root / "build.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"stages": {}}
    manifest["config"] = asdict(config)
    look = Look("fast", config.image_size)

    def stage(name: str, fn):
        log(f"[testbed {config.name}] {name} ...")
        start = time.perf_counter()
        value = fn()
        seconds = round(time.perf_counter() - start, 1)
        calls = manifest["stages"].get(name, {}).get("calls_s", []) + [seconds]
        manifest["stages"][name] = {"seconds": seconds, "calls_s": calls, "output": value}
        manifest_path.write_text(json.dumps(manifest, indent=2, default=str))
        log(f"[testbed {config.name}] {name}: done in {seconds:.0f} s")
        return value

    demos_dir = root / "demos"

    def run_demos() -> str:
        collect_demos(config.tasks, config.demos_per_task, out=demos_dir, look=look, workers=config.workers,
                      show_progress=show_progress)
        return str(demos_dir)

    stage("demos", run_demos)
    checkpoint = stage("train", lambda: str(train_policy(
        demos_dir, root / "train", steps=config.train_steps, batch_size=config.train_batch, lr=config.train_lr,
        warmup=config.train_warmup, save_freq=max(1, config.train_steps // 4), threads=config.threads,
        num_workers=config.train_workers,
        show_progress=show_progress)))

    distil_dir = root / "distil"

    def run_distil() -> str:
        exits = distil_dir / "checkpoints" / "last"
        report = distil_dir / "report.json"
        if report.exists() and json.loads(report.read_text()).get("step") == config.distil_steps:
            return str(exits.resolve())
        cfg = DistilConfig(policy=checkpoint, dataset=str(demos_dir), out=str(distil_dir), steps=config.distil_steps,
                           batch_size=config.distil_batch, lr=config.distil_lr, warmup=config.distil_warmup,
                           val_frames=64, save_every=max(1, config.distil_steps // 4))
        distil(cfg, resume=exits.exists(), progress=show_progress)
        return str(exits.resolve())

    exits = stage("distil", run_distil)

    def run_profile() -> int:
        from eebench.profiling.record import profile_budgets
        from eebench.store import ResultsStore

        store = ResultsStore.open(results)
        have = store.profiles(policy=checkpoint)
        if len(have) >= len(config.budgets):
            return len(have)
        run = store.start_run("profile", policy=checkpoint, device="cpu", extra={"testbed": config.name})
        try:
            records = profile_budgets(checkpoint, vads=list(config.budgets), exits=exits, device="cpu",
                                      repeats=config.profile_repeats, warmup=1,
                                      on_record=lambda rec: store.add_profile(run, rec.store_record()))
        except KeyboardInterrupt:
            store.finish_run(run, "interrupted")
            raise
        except BaseException:
            store.finish_run(run, "failed")
            raise
        store.finish_run(run, "ok")
        return len(records)

    stage("profile", run_profile)
    evaluation = stage("eval", lambda: evaluate(EvalRequest(
        policy=checkpoint, exits=exits, benchmark="metaworld", tasks=config.tasks, vads=list(config.budgets),
        episodes=config.eval_episodes, max_steps=config.eval_max_steps, render="fast", image_size=config.image_size,
        workers=config.workers, results=results), show_progress=show_progress))

    def run_plots() -> list[str]:
        from eebench.plots.heatmap import heatmap_plot
        from eebench.plots.pareto import pareto_plot
        from eebench.store import ResultsStore

        store = ResultsStore.open(results)
        scope = dict(policy=checkpoint, exits_id=evaluation["exits_id"], render=evaluation["render"])
        files = heatmap_plot(store, "metaworld", out_dir=plots_dir, **scope)
        files += pareto_plot(store, "metaworld", metric="both", out_dir=plots_dir, **scope)
        return [str(f) for f in files]

    plots = stage("plots", run_plots)
    manifest.update(checkpoint=checkpoint, exits=exits, plots=plots, success=evaluation.get("success"))
    manifest_path.write_text(json.dumps(manifest, indent=2, default=str))
    return manifest


def with_overrides(config: TestbedConfig, **overrides) -> TestbedConfig:
    """A copy of ``config`` with the given fields changed (None values ignored)."""
    return replace(config, **{k: v for k, v in overrides.items() if v is not None})
