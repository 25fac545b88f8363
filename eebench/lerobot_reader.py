"""How eebench reads lerobot datasets: only the columns an action window asks for, and a quiet video backend.

lerobot 0.6.1 reads a sample's ``delta_timestamps`` window (SmolVLA's ``chunk_size`` actions)
through ``hf_dataset[key][rows]``; under the reader's ``set_transform`` that formats *every*
column of those rows, so each sample decodes ``chunk_size`` PNG frames and throws them away
(lerobot issue #4392, fixed in 0.7.1). On the testbed's demos a sample costs 5.5x what it needs
(``benchmarks/train_loader.py``); where reading is not hidden behind the step (distillation reads
in its own process; a GPU step is faster than a batch's reading) the loader sets the pace.

:func:`read_queried_columns` swaps the reader's window query for one that formats only the
queried column, through a ``select_columns`` view of the same dataset (same arrow rows, same
transform), so every sample is the same tensors as lerobot's own, bit for bit
(``tests/test_testbed_demos.py`` compares every sample of a demos dataset). A lerobot whose reader
it does not know keeps its own (correct, only slower), and a test fails loudly on that version.

    >>> from eebench.lerobot_reader import read_queried_columns
    >>> read_queried_columns()  # doctest: +SKIP
    >>> # from here on every LeRobotDataset in this process reads its windows column by column

(Skipped: it changes a lerobot class for the rest of the process.)
"""

from __future__ import annotations

import logging
from importlib.metadata import version

#: lerobot versions whose ``DatasetReader._query_hf_dataset`` this replaces (0.7.1 has the fix).
KNOWN_LEROBOT = ("0.6.1",)
_stock = None  # lerobot's own method, once replaced (tests compare against it)


def _query_columns(self, query_indices: dict[str, list[int]]) -> dict:
    """``DatasetReader._query_hf_dataset``, formatting one column per key instead of whole rows."""
    import torch

    views = self.__dict__.get("_eebench_views")
    if views is None or views[0] is not self.hf_dataset:  # a reader may reload its hf_dataset
        views = self.__dict__["_eebench_views"] = (self.hf_dataset, {})
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        rows = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        view = views[1].get(key)
        if view is None:
            view = views[1][key] = self.hf_dataset.select_columns([key])
        result[key] = torch.stack(view[rows][key])
    return result


def video_backend() -> str:
    """lerobot's choice (torchcodec if it loads, else pyav), without the multi-line traceback lerobot
    logs when torchcodec is installed but cannot load (no FFmpeg libraries on this machine)."""
    import importlib

    try:
        importlib.import_module("torchcodec")
        return "torchcodec"
    except (ImportError, OSError, RuntimeError):
        return "pyav"


def read_queried_columns() -> bool:
    """Make lerobot's ``DatasetReader`` in this process format only the columns a window queries;
    False (lerobot's reader left as it is) on a lerobot this was not written against."""
    have = version("lerobot")
    if have not in KNOWN_LEROBOT:
        logging.getLogger(__name__).debug("lerobot %s: its own dataset reader is kept (eebench's column reader "
                                          "is written against %s)", have, ", ".join(KNOWN_LEROBOT))
        return False
    from lerobot.datasets.dataset_reader import DatasetReader

    global _stock
    if DatasetReader._query_hf_dataset is not _query_columns:
        _stock = DatasetReader._query_hf_dataset
        DatasetReader._query_hf_dataset = _query_columns
    return True
