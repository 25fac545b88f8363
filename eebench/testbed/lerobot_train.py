"""``lerobot-train`` itself, its dataset reader decoding only the columns a sample's window asks for.

    python -m eebench.testbed.lerobot_train --policy.type=smolvla --dataset.root=... --steps=100

takes exactly ``lerobot-train``'s flags and runs lerobot's own ``main`` (model, loss, optimiser,
data order, checkpoints, resume); the only difference is :func:`eebench.lerobot_reader.read_queried_columns`,
which makes each sample the same tensors 4-5x faster on image-in-parquet datasets such as the
testbed's demos (lerobot issue #4392), so training is no longer paced by its loader.
"""

from __future__ import annotations


def main() -> None:
    from eebench.lerobot_reader import read_queried_columns

    read_queried_columns()
    from lerobot.scripts.lerobot_train import main as lerobot_train

    lerobot_train()


if __name__ == "__main__":
    main()
