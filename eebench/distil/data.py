"""Distillation data: lerobot's own LeRobotDataset, a feature check, a held-out split, a deterministic sampler.

The dataset is opened exactly as ``lerobot-train`` opens it: ``LeRobotDataset`` with the
``delta_timestamps`` that ``lerobot.datasets.factory.resolve_delta_timestamps`` derives from the
policy config (an action chunk of ``chunk_size`` steps, with ``action_is_pad`` past the episode end).
Batches are collated with torch's ``default_collate`` and then go through the policy's own
preprocessor (tokenizer, normaliser, device), as in lerobot-train. Windows are read column by
column (:mod:`eebench.lerobot_reader`): the same samples, 5x faster on image-in-parquet datasets.

Determinism: sample ``i`` of the run (``i = step * batch_size + j``) is frame
``perm_e[i mod n]`` of the training frames, ``perm_e`` a permutation seeded by ``(seed, e)`` with
``e = i // n`` the epoch. The batch of a step is a pure function of (seed, step), so resuming at a
step needs nothing but the step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from eebench.errors import EEBenchError
from eebench.lerobot_reader import read_queried_columns, video_backend

VAL_EPISODE_FRACTION = 0.1


def open_dataset(spec: str, config, episodes: list[int] | None = None):
    """LeRobotDataset from a local dataset root (a directory with meta/info.json) or a repo id."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    path = Path(spec).expanduser()
    if path.is_dir():
        if not (path / "meta" / "info.json").exists():
            raise EEBenchError(f"dataset directory {spec} is not a LeRobotDataset (no meta/info.json): give a "
                               "LeRobotDataset directory, e.g. one `eebench testbed demos` wrote")
        repo_id, root = f"local/{path.name}", path
    elif "/" in spec and spec.count("/") == 1 and not spec.startswith((".", "/")):
        repo_id, root = spec, None
    else:
        raise EEBenchError(f"dataset {spec!r} is neither a LeRobotDataset directory nor a repo id (owner/name): "
                           "give an existing dataset directory or an owner/name in the local cache")
    try:
        meta = LeRobotDatasetMetadata(repo_id, root=root)
    except Exception as err:  # hub / cache errors come in many classes
        raise EEBenchError(
            f"cannot open dataset {spec!r} ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}); "
            "offline, give a local LeRobotDataset directory"
        ) from None
    check_features(meta.features, config, spec)
    delta = resolve_delta_timestamps(config, meta)
    read_queried_columns()  # the same samples, without decoding every frame of an action window
    return LeRobotDataset(repo_id, root=root, delta_timestamps=delta, episodes=episodes, video_backend=video_backend())


def check_features(features: dict, config, name: str = "dataset") -> None:
    """One-line EEBenchError when the dataset cannot feed the policy (camera key, state/action dim)."""
    problems = []
    cameras = [k for k in config.image_features if "empty_camera" not in k]
    missing = [k for k in cameras if k not in features]
    if missing:
        have = sorted(k for k, f in features.items() if f.get("dtype") in ("image", "video"))
        problems.append(f"camera {', '.join(missing)} missing (dataset cameras: {', '.join(have) or 'none'})")
    for key, feature in (("observation.state", config.robot_state_feature), ("action", config.action_feature)):
        if feature is None:
            continue
        if key not in features:
            problems.append(f"no {key!r} feature")
            continue
        want, got = tuple(feature.shape)[0], tuple(features[key]["shape"])[0]
        if want != got:
            problems.append(f"{key} is {got}-d, the policy's is {want}-d")
    if problems:
        raise EEBenchError(f"dataset {name} does not match the policy: {'; '.join(problems)} "
                           "(give a dataset recorded with this policy's cameras, state and action sizes)")


@dataclass
class Split:
    """Absolute dataset indices of training and held-out validation frames."""

    train: list[int]
    val: list[int]
    val_episodes: list[int]


def split_frames(dataset, val_frames: int) -> Split:
    """Hold out the last ``ceil(10%)`` episodes (at least one; with one episode, its last 10% of frames).

    ``val_frames`` frames, evenly spaced, are taken from the held-out part (all of it if fewer);
    training never sees any held-out frame. ``val_frames=0``: no validation, all frames train.
    """
    episode_table = dataset.meta.episodes
    bounds = [
        (int(a), int(b))
        for a, b in zip(episode_table["dataset_from_index"], episode_table["dataset_to_index"], strict=True)
    ]
    if dataset.episodes is not None:  # a subset was opened: keep those episodes, in the dataset's index space
        bounds = [bounds[e] for e in dataset.episodes]
    if val_frames <= 0:
        return Split([i for a, b in bounds for i in range(a, b)], [], [])
    if len(bounds) >= 2:
        n_val = max(1, math.ceil(len(bounds) * VAL_EPISODE_FRACTION))
        n_val = min(n_val, len(bounds) - 1)
        train = [i for a, b in bounds[:-n_val] for i in range(a, b)]
        held = [i for a, b in bounds[-n_val:] for i in range(a, b)]
        val_episode_ids = list(range(len(bounds) - n_val, len(bounds)))
    else:
        a, b = bounds[0]
        cut = b - max(1, (b - a) // 10)
        train, held, val_episode_ids = list(range(a, cut)), list(range(cut, b)), []
    if not train:
        raise EEBenchError("dataset too small: nothing left to train on after holding out validation frames "
                           "(lower --val-frames, or give a dataset with more episodes)")
    if len(held) > val_frames:
        stride = len(held) / val_frames
        held = [held[int(k * stride)] for k in range(val_frames)]
    return Split(train, held, val_episode_ids)


def to_position(dataset, indices: list[int]) -> list[int]:
    """Absolute frame indices -> positions for ``dataset[...]`` (they differ when a subset was opened)."""
    if dataset.episodes is None:
        return list(indices)
    absolute = [int(i) for i in dataset.hf_dataset["index"]]
    where = {a: p for p, a in enumerate(absolute)}
    return [where[i] for i in indices]


class StepSampler:
    """The frames of each step, a pure function of (seed, step): seeded permutation per epoch."""

    def __init__(self, frames: list[int], batch_size: int, seed: int) -> None:
        if not frames:
            raise EEBenchError("no training frames: give a dataset with episodes (or lower --val-frames)")
        self.frames, self.batch_size, self.seed = list(frames), batch_size, seed
        self._perms: dict[int, list[int]] = {}

    def _perm(self, epoch: int) -> list[int]:
        import torch

        if epoch not in self._perms:
            gen = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._perms = {epoch: torch.randperm(len(self.frames), generator=gen).tolist()}
        return self._perms[epoch]

    def batch(self, step: int) -> list[int]:
        n, out = len(self.frames), []
        for i in range(step * self.batch_size, (step + 1) * self.batch_size):
            out.append(self.frames[self._perm(i // n)[i % n]])
        return out

    def position(self, step: int) -> dict:
        """The sampler position after ``step`` steps (saved in training_state for the record)."""
        i = step * self.batch_size
        return {"samples_seen": i, "epoch": i // len(self.frames), "offset": i % len(self.frames), "seed": self.seed}


class StepBatches:
    """A ``batch_sampler`` for torch's DataLoader: the batches of steps ``start..end-1``."""

    def __init__(self, sampler: StepSampler, positions: dict[int, int] | None, start: int, end: int) -> None:
        self.sampler, self.positions, self.start, self.end = sampler, positions, start, end

    def __len__(self) -> int:
        return max(0, self.end - self.start)

    def __iter__(self):
        for step in range(self.start, self.end):
            frames = self.sampler.batch(step)
            yield [self.positions[f] for f in frames] if self.positions is not None else frames


def loader(dataset, sampler: StepSampler, start: int, end: int, num_workers: int = 0):
    """DataLoader yielding the collated raw batches of steps ``start..end-1`` in order."""
    from torch.utils.data import DataLoader, default_collate

    positions = None
    if dataset.episodes is not None:
        absolute = [int(i) for i in dataset.hf_dataset["index"]]
        positions = {a: p for p, a in enumerate(absolute)}
    return DataLoader(
        dataset, batch_sampler=StepBatches(sampler, positions, start, end), num_workers=num_workers,
        collate_fn=default_collate, persistent_workers=False,
    )


def collate(dataset, indices: list[int]) -> dict:
    from torch.utils.data import default_collate

    positions = to_position(dataset, indices)
    return default_collate([dataset[p] for p in positions])
