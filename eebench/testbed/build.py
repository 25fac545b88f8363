"""The offline testbed, end to end: demos -> train -> distil -> profile -> eval, then the paper's
three questions (truncation -> kv -> compose), the compute controllers -> plots and report tables.

    $ eebench testbed build                 # the full testbed (each stage's time: build.json)
    $ eebench testbed build --config ci     # minutes-sized: the same pipeline on a sliver

Every stage is cached under ``results/testbed/<config>/`` and resumable: demos keep finished tasks,
training resumes from lerobot's last checkpoint, distillation from its last checkpoint, profiling
measures only budgets (and modes) the store lacks, and evaluation skips the episodes the results
store already holds. A re-run redoes nothing.

The policy is ``smolvla-testbed`` (8 layers, 4 image tokens per camera) trained from scratch on
Meta-World scripted-expert demos with lerobot's own trainer, then its exits are distilled and
the single-axis and joint budgets are evaluated on held-out seeds (1000 and up; demos use 0..999).
With ``modes`` on, the ``truncation`` stage runs mode ``truncate`` at every exit depth on both
axes, ``kv`` runs mode ``no-kv-synthesis`` (episodes and profiles) at every budget with V < A,
``compose`` evaluates the joint budget of ``eebench compose``, ``controllers`` calibrates each
per-chunk controller of the config at its target costs on the demos' held-out frames (``eebench
controllers calibrate``), runs it (``eval --controller``) and profiles the budgets they ran, and
``plots`` writes the report of ``eebench report`` (:mod:`eebench.analysis.report`: every figure,
``report.html`` and ``report.md``, and the JSON and markdown table of each part: ``results summary
--vs full``, ``ablation truncation``, ``ablation kv``, ``compose``, ``best --held-out`` and
``controllers``) under ``<root>/<config>/report/``, its figures under the plots folder.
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
    """The configuration's name: its stages cache under ``<root>/<name>/``."""
    tasks: str = TESTBED_TASKS
    """Meta-World tasks (comma-separated) for demos, training and every evaluation."""
    demos_per_task: int = 50
    """Successful scripted-expert demos recorded per task (seeds 0 and up)."""
    image_size: int = 64
    """Square camera image size (pixels) of the demos and of every evaluation (look ``fast``)."""
    train_steps: int = 2000
    """lerobot-train steps of the policy trained from scratch (cosine decay over all of them)."""
    n_action_steps: int = 10
    """Actions the trained policy executes per predicted chunk (its config's ``n_action_steps``; it
    predicts ``chunk_size`` = 10): the whole chunk, as lerobot's SmolVLA does by default. The policy
    runs half as often as at 5, and only the frames it reads are rendered: on one checkpoint the
    full budget's 100 episodes scored 79% at 10 against 78% at 5 and ran 1.2x faster."""
    train_processes: int = 2
    """lerobot-train processes (``torch.distributed.run``, lerobot's accelerate path): each computes
    ``train_batch / train_processes`` samples of every step on one thread and the gradients are
    averaged, so both cores train (one process with two threads gains only 1.20x: its small
    matrices do not split well; ``benchmarks/train_loader.py``, ``results/benchmarks/train_loader.md``)."""
    train_workers: int = 0
    """DataLoader workers per training process. With two processes on two cores a worker only
    competes with them for a core (measured slower); with one process, one worker reads the next
    batch while the trainer computes."""
    train_batch: int = 64
    """Training batch size: the whole step's, over all ``train_processes``."""
    train_lr: float = 5e-4
    """Peak training learning rate (cosine decay after warm-up)."""
    train_warmup: int = 200
    """Training warm-up steps."""
    threads: int = 1
    """OpenMP threads per process: on a shared or busy 2-core machine two threads per process made
    lerobot-train 10x slower (3.7 s/step against 0.3 s/step measured with one)."""
    distil_steps: int = 800
    """Exit distillation steps."""
    distil_batch: int = 16
    """Distillation batch size."""
    distil_lr: float = 5e-4
    """Peak distillation learning rate."""
    distil_warmup: int = 50
    """Distillation warm-up steps."""
    budgets: tuple[str, ...] = SWEEP
    """Budgets ``V,A,D`` the ``eval`` stage evaluates in mode ``exits`` (and ``profile`` profiles)."""
    eval_episodes: int = 10
    """Episodes per task, budget and mode (seeds ``seed`` and up): at least 10 so that the held-out
    split (two folds by seed) has 5 per cell; 2 is the least it accepts."""
    eval_max_steps: int = 300
    """Step limit of every evaluated episode."""
    eval_batch: int = 10
    """Episodes of one task and budget stepped together through one vector env (``eval --batch-size``,
    lerobot-eval's ``eval.batch_size``), controllers' episodes too (each chooses its own budgets);
    an episode's actions agree at any size up to round-off, so this is a speed setting (one batch
    per cell at 10 episodes, the policy runs the batch in one call), though round-off can move a
    long episode onto another trajectory."""
    seed: int = 1000
    """First evaluation seed (the demos use 0..999, so every evaluation is on held-out seeds)."""
    modes: bool = True
    """Also run the paper's three questions: the ``truncation`` stage (mode ``truncate`` at every
    exit depth on both axes), the ``kv`` stage (mode ``no-kv-synthesis`` at every evaluated budget
    with V < A, episodes and profiles), the ``compose`` stage (the joint budget of ``eebench
    compose``) and, in ``plots``, their figure and tables."""
    controllers: tuple[str, ...] = ("adaptive-steps", "adaptive-steps:rule=look-ahead", "consistency-exit",
                                     "consistency-exit:rule=probe")
    """Controller specs the ``controllers`` stage evaluates (``eval --controller``, same tasks, seeds
    and step limit as ``eval``), each at the thresholds ``eebench controllers calibrate`` chooses for
    ``controller_targets`` on the demos' held-out frames (never on evaluation episodes); the router
    and task maps need no episodes of their own: ``eebench controllers`` scores them on the static
    budgets' held-out seeds. Empty: no such stage."""
    controller_targets: tuple[float, ...] = (0.3, 0.5, 0.7)
    """Mean costs per chunk, as fractions of the full budget's, each controller is calibrated for."""
    calibration_frames: int = 64
    """Held-out demo frames a threshold is calibrated on."""
    workers: int = 2
    """Processes for demos and evaluation."""
    profile_repeats: int = 5
    """Timed calls per profiled budget."""
    extra: dict = field(default_factory=dict, compare=False)
    """Free-form notes kept in ``build.json`` (not read by any stage)."""


CONFIGS = {
    "full": TestbedConfig("full"),
    # Minutes-sized: the same stages on one task, a handful of demos and steps, one policy call per
    # episode (CI runs this); two episodes per cell are the least the held-out split takes.
    # Its eval stage's budgets are few: the truncation stage adds every exit depth on both axes.
    "ci": TestbedConfig("ci", tasks="drawer-close", demos_per_task=2, train_steps=20, train_batch=8,
                        distil_steps=6, distil_batch=4, distil_warmup=1, budgets=("8,8,10", "8,8,2"),
                        eval_episodes=2, eval_max_steps=5, workers=1, profile_repeats=1,
                        controllers=("adaptive-steps",), calibration_frames=2),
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
        num_workers=config.train_workers, processes=config.train_processes, n_action_steps=config.n_action_steps,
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

    scope = _PolicyBudgets.of(checkpoint, exits, config)

    def profile(budgets, mode: str) -> int:
        """Profile those of ``budgets`` the store has no ``mode`` record of; the store's record count."""
        return _profile_missing(results, checkpoint, scope.policy_id, exits, budgets, mode, config)

    stage("profile", lambda: profile(scope.exits_budgets, "exits"))

    # one pool of workers for every evaluation call: imports, the policy and ~100 envs per worker once
    with _pool(config) as pool:
        def run_eval(budgets, mode: str = "exits") -> dict:
            return evaluate(EvalRequest(
                policy=checkpoint, exits=exits, benchmark="metaworld", tasks=config.tasks, vads=list(budgets),
                episodes=config.eval_episodes, seed=config.seed, max_steps=config.eval_max_steps, render="fast",
                image_size=config.image_size, workers=config.workers, batch_size=config.eval_batch, results=results,
                mode=mode),
                show_progress=show_progress, backend=pool)

        evaluation = stage("eval", lambda: run_eval(config.budgets))
        if config.modes:
            # exits episodes at every axis depth too: the figure sets each truncated depth beside its exit
            stage("truncation", lambda: {mode: run_eval(scope.axis_budgets, mode)["success"]
                                         for mode in ("exits", "truncate")})
            stage("kv", lambda: {"episodes": run_eval(scope.kv_budgets, "no-kv-synthesis")["success"],
                                 "profiles": profile(scope.kv_budgets, "no-kv-synthesis")})
            stage("compose", lambda: _compose(results, checkpoint, exits, evaluation, config, show_progress,
                                              profile=lambda budgets: profile(budgets, "exits"), backend=pool))
        if config.controllers:
            stage("controllers", lambda: _controllers(results, checkpoint, exits, config, show_progress,
                                                      profile=lambda budgets: profile(budgets, "exits"),
                                                      demos=demos_dir, calibrations=root / "calibration.json",
                                                      backend=pool))
    reports = root / "report"

    def run_plots() -> list[str]:
        from eebench.analysis.report import build_report, write_report
        from eebench.analysis.scope import ScopeOptions
        from eebench.store import ResultsStore

        options = ScopeOptions(policy=checkpoint, exits=evaluation["exits_id"], render=evaluation["render"],
                               step_limit=config.eval_max_steps, results=str(results) if results else None)
        with ResultsStore.open(results) as store:
            report = build_report(store, "metaworld", options, Path(plots_dir))
        write_report(report, reports)
        files = [f for part in report.parts if part.doc for f in part.doc.get("files", part.doc.get("figures", []))]
        return [str(f) for f in files]

    plots = stage("plots", run_plots)
    manifest.update(checkpoint=checkpoint, exits=exits, plots=plots, success=evaluation.get("success"),
                    reports=str(reports), report=str(reports / "report.html"))
    manifest_path.write_text(json.dumps(manifest, indent=2, default=str))
    return manifest


@dataclass(frozen=True)
class _PolicyBudgets:
    """The budgets each stage evaluates, derived from the policy's depths and exits."""

    exits_budgets: tuple[str, ...]  # mode exits: the config's budgets, plus every axis depth with modes on
    axis_budgets: tuple[str, ...]  # every exit depth on the V and the A axis, the others at full
    kv_budgets: tuple[str, ...]  # the exits budgets with V < A (where K/V synthesis runs)
    policy_id: str = ""  # the checkpoint's weights identity, which keys its profiles and episodes

    @classmethod
    def of(cls, checkpoint: str, exits: str, config: TestbedConfig) -> _PolicyBudgets:
        from eebench.budget import Budget
        from eebench.policies.exited import ExitedPolicy

        ep = ExitedPolicy.load(checkpoint, exits=exits, meta=True)  # depths and exits only: no weights
        full = ep.full_budget
        axis = [b for b in ep.budgets("v") + ep.budgets("a") if b != full] if config.modes else []
        text = [",".join(map(str, b.as_list())) for b in axis]
        evaluated = list(dict.fromkeys([*config.budgets, *text]))
        kv = [b for b in evaluated if Budget.parse(b).V < Budget.parse(b).A] if config.modes else []
        return cls(tuple(evaluated), tuple(text), tuple(kv), ep.policy_id())


def _pool(config: TestbedConfig):
    """The build's evaluation workers, kept across its calls (each call's own pool when one worker)."""
    from contextlib import nullcontext

    from eebench.backends import LocalBackend

    return LocalBackend(config.workers, keep_workers=True) if config.workers > 1 else nullcontext()


def _profile_missing(results, checkpoint: str, policy_id: str, exits: str, budgets, mode: str,
                     config: TestbedConfig) -> int:
    from eebench.budget import Budget
    from eebench.profiling.record import profile_budgets
    from eebench.store import ResultsStore

    store = ResultsStore.open(results)
    have = store.profiles(policy_id=policy_id, mode=mode)  # by the weights: a profile of any spelling counts
    done = set(zip(have["V"], have["A"], have["D"]))
    todo = [b for b in budgets if tuple(Budget.parse(b).as_list()) not in done]
    if todo:
        run = store.start_run("profile", policy=checkpoint, device="cpu", extra={"testbed": config.name, "mode": mode})

        def keep(rec) -> None:
            # profile_budgets profiles the full budget first, as its reference; storing it again would
            # replace the record an earlier stage measured beside the other budgets (the store keeps
            # one per budget), and the tables would set budgets from two runs side by side.
            if tuple(rec.vad) not in done:
                store.add_profile(run, rec.store_record())

        with store.finishing(run):
            profile_budgets(checkpoint, vads=todo, exits=exits, device="cpu", repeats=config.profile_repeats, warmup=1,
                            mode=mode, on_record=keep)
    return len(store.profiles(policy_id=policy_id, mode=mode))


def _compose(results, checkpoint: str, exits: str, evaluation: dict, config: TestbedConfig, show_progress: bool,
             profile, backend=None) -> dict:
    """``eebench compose`` (default rule) on the eval's scope; its joint budget evaluated if missing."""
    from eebench.analysis import compose as co
    from eebench.analysis.scope import ScopeOptions
    from eebench.store import ResultsStore

    with ResultsStore.open(results) as store:
        found = co.compose_in_store(store, "metaworld", ScopeOptions(policy=checkpoint, exits=evaluation["exits_id"],
                                                                     render=evaluation["render"],
                                                                     step_limit=config.eval_max_steps))
    # the context reads --exits off the eval runs' command lines, which here were `testbed build`
    context = replace(found.context, exits=exits)
    lacking = co.tasks_lacking(found.scope.episodes, found.scope.full, [found.composition.joint])
    if lacking:
        co.evaluate_joint(context, list(lacking), sorted(set().union(*lacking.values())), results,
                          show_progress=show_progress, workers=config.workers, batch_size=config.eval_batch,
                          backend=backend)
    joint = ",".join(map(str, found.composition.joint))
    profiles = profile([joint])  # the table's joint cost
    return {**found.composition.to_json(), "evaluated": bool(lacking), "profiles": profiles}


def _controllers(results, checkpoint: str, exits: str, config: TestbedConfig, show_progress: bool, profile,
                 demos: Path, calibrations: Path, backend=None) -> dict:
    """Each controller of the config calibrated at each target cost on the demos' held-out frames
    (kept in ``calibrations``, so a rebuild does not redo them), evaluated (resumable), then the
    budgets they ran profiled."""
    from eebench.controllers.calibrate import calibrate_targets
    from eebench.controllers.eval import evaluate_controller
    from eebench.request import EvalRequest
    from eebench.store import ResultsStore

    kept = json.loads(calibrations.read_text()) if calibrations.exists() else {}
    specs = []
    for spec in config.controllers:
        key = json.dumps([spec, list(config.controller_targets), checkpoint, exits, config.calibration_frames])
        if key not in kept:
            kept[key] = calibrate_targets(spec, str(demos), list(config.controller_targets), config.calibration_frames,
                                          policy=checkpoint, exits=exits, show_progress=show_progress)
            tmp = calibrations.with_suffix(".tmp")
            tmp.write_text(json.dumps(kept, indent=2))
            tmp.replace(calibrations)
        specs += [doc["spec"] for doc in kept[key]]
    # Targets that calibrate to one threshold (a controller whose cost floor is above them) give one
    # controller: it is evaluated once, under the first such target's spec.
    evaluated_as = {}
    for spec in specs:
        evaluated_as[spec] = next((s for s in evaluated_as.values() if _same_decisions(s, spec)), spec)
    success, ran, identity = {}, set(), None
    for spec in dict.fromkeys(evaluated_as.values()):
        out = evaluate_controller(EvalRequest(
            policy=checkpoint, exits=exits, benchmark="metaworld", tasks=config.tasks, controller=spec,
            episodes=config.eval_episodes, seed=config.seed, max_steps=config.eval_max_steps, render="fast",
            image_size=config.image_size, workers=config.workers, batch_size=config.eval_batch, results=results),
            show_progress=show_progress, backend=backend)
        success.update(out["success"])  # keyed by the canonical spec
        identity = out["policy_id"]
    with ResultsStore.open(results) as store:  # by the weights: episodes of any spelling of the checkpoint
        episodes = store.episodes(benchmark="metaworld", policy_id=identity, controller=None)
    for spec, counts in zip(episodes["controller"], episodes["budget_counts"]):
        if spec in success and counts:
            ran |= set(json.loads(counts))
    # a controller's cost per chunk is priced by the profiles of the budgets it ran (per phase)
    profiles = profile(sorted(ran))
    calibrated = [{**{k: d[k] for k in ("spec", "target_cost", "achieved_cost", "cost_floor", "dataset")},
                   "evaluated_as": evaluated_as[d["spec"]]}
                  for key in kept for d in kept[key] if d["spec"] in evaluated_as]
    return {"success": success, "budgets_run": sorted(ran), "profiles": profiles, "calibrated": calibrated}


def _same_decisions(a: str, b: str) -> bool:
    """Whether two controller specs differ only in the target cost they were calibrated for."""
    from dataclasses import replace as changed

    from eebench.controllers import parse_controller

    return changed(parse_controller(a), target=None).spec == changed(parse_controller(b), target=None).spec


def with_overrides(config: TestbedConfig, **overrides) -> TestbedConfig:
    """A copy of ``config`` with the given fields changed (None values ignored)."""
    return replace(config, **{k: v for k, v in overrides.items() if v is not None})
