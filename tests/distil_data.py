"""A small LeRobotDataset built locally for distillation tests (no hub).

Images are structured, not noise: a bright square whose position follows the state, on a
gradient background. State = (sin, cos) of two oscillators; the action is the next state, so an
action chunk is a deterministic function of the observation (a teacher can fit it quickly).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TINY_FEATURES = {
    "observation.image": {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
    "action": {"dtype": "float32", "shape": (4,), "names": None},
}


# LIBERO's layout (two cameras, 8-d state, 7-d action), for the pi0 / pi0.5 presets.
LIBERO_FEATURES = {
    "observation.images.image": TINY_FEATURES["observation.image"],
    "observation.images.image2": TINY_FEATURES["observation.image"],
    "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
    "action": {"dtype": "float32", "shape": (7,), "names": None},
}


def make_dataset(root: Path, episodes: int = 4, frames: int = 24, features: dict | None = None,
                 camera: str = "observation.image", seed: int = 0) -> Path:
    """``features``: TINY_FEATURES (default) or LIBERO_FEATURES; every camera sees the same scene."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = dict(features or TINY_FEATURES)
    if camera != "observation.image" and "observation.image" in features:
        features[camera] = features.pop("observation.image")
    cameras = [k for k, f in features.items() if f["dtype"] == "image"]
    state_dim = features["observation.state"]["shape"][0]
    action_dim = features["action"]["shape"][0]
    ds = LeRobotDataset.create(f"local/{Path(root).name}", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:64, 0:64] / 63.0
    tasks = ["push the puck to the goal", "open the drawer"]
    omega = 0.25

    def oscillators(phase, dim):  # [sin p1, cos p1, sin p2, cos p2, ...] cut to dim
        return np.stack([f(p) for p in phase for f in (np.sin, np.cos)])[:dim].astype(np.float32)

    for episode in range(episodes):
        phase0 = rng.uniform(0, 2 * np.pi, size=max(state_dim, action_dim))
        for t in range(frames):
            phase = phase0 + omega * t
            s = oscillators(phase, state_dim)
            a = oscillators(phase + omega, action_dim)  # the next state: a deterministic function of the state
            img = np.stack([xx * 0.5, yy * 0.5, 0.25 + 0.0 * xx], -1)
            cx, cy = int(32 + 24 * s[0]), int(32 + 24 * s[1 % state_dim])
            img[max(0, cy - 6) : cy + 6, max(0, cx - 6) : cx + 6] = [1.0, 0.9, 0.1]
            img = (np.clip(img + rng.normal(0, 0.02, img.shape), 0, 1) * 255).astype(np.uint8)
            ds.add_frame(
                {**dict.fromkeys(cameras, img), "observation.state": s, "action": a, "task": tasks[episode % 2]}
            )
        ds.save_episode()
    ds.finalize()
    return Path(root)


def train_teacher(dataset_root: Path, out: Path, steps: int = 150, lr: float = 1e-3, batch_size: int = 16,
                  seed: int = 0) -> Path:
    """Fit smolvla-tiny to the dataset with lerobot's own flow-matching loss; save a lerobot checkpoint.

    A teacher fitted to the data (v ~ E[u | A^tau, c]) is what the paper distils from: with a
    random-weight teacher the expert exits' flow-matching term (Eq. loss_ae) pulls them towards the
    data and away from the teacher. The checkpoint carries its preprocessor (with the dataset's
    stats) and its VLM directory as ``vlm/``, so ``load_policy(out)`` takes lerobot's loading path.
    """
    import shutil

    import torch
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    from eebench.distil.data import StepSampler, collate, open_dataset
    from eebench.policies.load import build_preset

    loaded = build_preset("smolvla-tiny")
    policy, config = loaded.policy, loaded.policy.config
    dataset = open_dataset(str(dataset_root), config)
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    for p in policy.parameters():
        p.requires_grad_(True)
    policy.train()
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr)
    sampler = StepSampler(list(range(len(dataset))), batch_size, seed)
    torch.manual_seed(seed)
    for step in range(steps):
        batch = pre(collate(dataset, sampler.batch(step)))
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    out = Path(out)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    shutil.copytree(config.vlm_model_name, out / "vlm", dirs_exist_ok=True)
    (out / "teacher_loss.txt").write_text(f"{loss.item():.6f}\n")
    return out
