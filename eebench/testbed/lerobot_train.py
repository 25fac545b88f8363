"""``lerobot-train`` itself, its dataset reader decoding only the columns a sample's window asks for.

    python -m eebench.testbed.lerobot_train --policy.type=smolvla --dataset.root=... --steps=100
    python -m torch.distributed.run --standalone --nproc_per_node=2 -m eebench.testbed.lerobot_train ...

takes exactly ``lerobot-train``'s flags and runs lerobot's own ``main`` (model, loss, optimiser,
data order, checkpoints, resume), in one process or, under ``torch.distributed.run``, in several
(lerobot's accelerate path: each process computes ``--batch_size`` samples of every step and
the gradients are averaged). Two differences, each a function below:

* :func:`eebench.lerobot_reader.read_queried_columns` makes each sample the same tensors 5-6x
  faster on image-in-parquet datasets such as the testbed's demos (lerobot issue #4392;
  ``benchmarks/train_loader.py``);
* :func:`seed_per_rank`: lerobot seeds every process alike, so each would draw the same
  flow-matching noise and times for its share of the batch; process ``r`` is seeded ``seed + r``.
"""

from __future__ import annotations

import os


def rank_seed(seed: int) -> int:
    """This process's seed: ``seed`` plus its rank under ``torch.distributed.run`` (0 alone).

        >>> rank_seed(0), os.environ.get("RANK") is None
        (0, True)
    """
    return int(seed) + int(os.environ.get("RANK", "0"))


def seed_per_rank() -> None:
    """Seed lerobot-train's processes apart (``seed + rank``).

    lerobot 0.6.1 calls ``set_seed(cfg.seed)`` on every rank and accelerate's ``set_seed`` is not
    device-specific, so without this every rank draws the noise and times rank 0 draws (the
    effective batch would hold each draw twice). Rank 0 keeps the seed: the data order (lerobot's
    sampler takes ``cfg.seed`` itself) and the initial weights (DDP copies rank 0's to the others)
    do not change. A resumed run restores rank 0's saved random state on every rank (lerobot
    saves one), so it draws alike from then on."""
    import lerobot.scripts.lerobot_train as train

    stock = train.set_seed
    if getattr(stock, "per_rank", False):
        return

    def set_seed(seed, accelerator=None):
        stock(rank_seed(seed) if seed is not None else seed, accelerator=accelerator)

    set_seed.per_rank = True
    train.set_seed = set_seed


def main() -> None:
    from eebench.lerobot_reader import read_queried_columns

    read_queried_columns()
    seed_per_rank()
    from lerobot.scripts.lerobot_train import main as lerobot_train

    lerobot_train()


if __name__ == "__main__":
    main()
