"""A preprocessed batch's rows: split into batches of one, and stacked back.

What a batch holds per row (tensors with the batch dimension first, lists such as ``task``) is
split row by row; anything else (a scalar, a shared tensor) goes to every row as it is.

    >>> import torch
    >>> batch = {"state": torch.arange(6.0).reshape(3, 2), "task": ["a", "b", "c"], "fps": 30}
    >>> rows = split_batch(batch, 3)
    >>> rows[1]["state"].tolist(), rows[1]["task"], rows[1]["fps"]
    ([[2.0, 3.0]], ['b'], 30)
    >>> back = stack_batches(rows)
    >>> torch.equal(back["state"], batch["state"]), back["task"]
    (True, ['a', 'b', 'c'])
"""

from __future__ import annotations


def split_batch(batch: dict, n: int) -> list[dict]:
    """Row ``i`` of every tensor (and list) of a batch of ``n``, as ``n`` batches of one."""
    import torch

    out = [{} for _ in range(n)]
    for key, value in batch.items():
        for i in range(n):
            if isinstance(value, torch.Tensor) and value.ndim and value.shape[0] == n:
                out[i][key] = value[i : i + 1]
            elif isinstance(value, (list, tuple)) and len(value) == n:
                out[i][key] = type(value)([value[i]])
            else:
                out[i][key] = value
    return out


def stack_batches(batches: list[dict]) -> dict:
    """The batch of ``len(batches)`` rows made of batches of one (the inverse of :func:`split_batch`)."""
    import torch

    out = {}
    for key, first in batches[0].items():
        values = [b[key] for b in batches]
        if isinstance(first, torch.Tensor) and first.ndim:
            out[key] = torch.cat(values)
        elif isinstance(first, (list, tuple)):
            out[key] = type(first)(x for v in values for x in v)
        else:
            out[key] = first
    return out
