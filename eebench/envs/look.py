"""How a benchmark's frames are rendered (the *look*), shared by every benchmark module.

A look is a mode and a square image size; its label (``str(look)``) is what the results store
keeps in ``episodes.render`` and what reports filter on:

* ``faithful``: the benchmark's stock rendering through lerobot's env, at its stock size
  (Meta-World 480 px, LIBERO 256 px): what lerobot's checkpoints trained on.
* ``fast``: shadows, MSAA and reflections off, any size (default 64 px); much cheaper, but a
  different picture: evaluate a policy on the look it was trained on.

Each benchmark subclasses :class:`Look` only to give its faithful size:

    >>> from eebench.envs.metaworld import Look
    >>> Look.parse("fast"), str(Look("faithful")), str(Look("fast", 224))
    (Look(mode='fast', image_size=64), 'faithful@480', 'fast@224')

The results store keeps its own copy of each benchmark's stock label, for records written
without a look (``eebench.store.records.STOCK_LOOKS``, checked against these by the tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from eebench.errors import EEBenchError, did_you_mean

MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 16, 1024
"""The camera sizes a look renders (pixels, square); ``--image-size`` takes these (its help says so)."""

RENDER_MODES = ("faithful", "fast")
FAST_DEFAULT_SIZE = 64


@dataclass(frozen=True)
class Look:
    """How frames are rendered: ``mode`` (faithful | fast) and square ``image_size`` in pixels.

    ``image_size=None`` takes the benchmark's size: ``faithful_size`` (set by each benchmark's
    subclass) for faithful, 64 px for fast.
    """

    mode: str = "faithful"
    image_size: int | None = None
    faithful_size: ClassVar[int | None] = None

    def __post_init__(self):
        if self.mode not in RENDER_MODES:
            raise EEBenchError(
                f"unknown render mode {self.mode!r}{did_you_mean(self.mode, RENDER_MODES)}; choose from: faithful, fast"
            )
        if self.image_size is None:
            size = self.faithful_size if self.mode == "faithful" else FAST_DEFAULT_SIZE
            if size is None:
                raise EEBenchError(
                    "the faithful look needs an image size: use a benchmark's look (e.g. metaworld.Look)"
                )
            object.__setattr__(self, "image_size", size)
        if not (MIN_IMAGE_SIZE <= int(self.image_size) <= MAX_IMAGE_SIZE):
            raise EEBenchError(f"--image-size {self.image_size} is out of range: "
                               f"give {MIN_IMAGE_SIZE}..{MAX_IMAGE_SIZE} pixels")
        object.__setattr__(self, "image_size", int(self.image_size))

    @classmethod
    def parse(cls, mode: str = "faithful", image_size: int | None = None) -> Look:
        return cls(mode.strip().lower(), image_size)

    @classmethod
    def from_label(cls, label: str) -> Look:
        """Inverse of ``str(look)``: ``'fast@64'`` -> ``Look('fast', 64)``."""
        mode, _, size = label.partition("@")
        return cls(mode, int(size) if size else None)

    def __str__(self) -> str:
        return f"{self.mode}@{self.image_size}"

    def as_dict(self) -> dict:
        return {"render": self.mode, "image_size": self.image_size}


def is_blank(frame) -> bool:
    """True for a frame with (almost) no content: the symptom of a dead EGL context."""
    import numpy as np

    f = np.asarray(frame)
    return f.size == 0 or int(f.max()) - int(f.min()) < 8


def check_frame(frame, message: str) -> None:
    """Raise ``EEBenchError(message)`` for a blank frame (a lost GL context renders black silently)."""
    if is_blank(frame):
        raise EEBenchError(message)
