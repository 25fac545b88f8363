"""JSON read from files a user or client supplies: its size and nesting bounded before it is decoded.

Python's decoder recurses once per nesting level, so a small file of 200,000 ``[`` raises
``RecursionError`` deep inside it; and a file's size decides the memory its objects take. Both are
checked first, and either failure is one :class:`~eebench.errors.EEBenchError` line naming the file.

    >>> load_json_bounded('{"tasks": [1, [2, {"x": "]]]"}]]}', "results.json")
    {'tasks': [1, [2, {'x': ']]]'}]]}
    >>> load_json_bounded("[" * 200_000, "deep.json", fix="give vla-eval's file")
    Traceback (most recent call last):
    eebench.errors.EEBenchError: deep.json is nested deeper than 100 levels (the limit): give vla-eval's file
    >>> load_json_bounded("[1,", "cut.json", fix="give the whole file")
    Traceback (most recent call last):
    eebench.errors.EEBenchError: cut.json is not JSON (Expecting value: line 1 column 4 (char 3)): give the whole file
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from eebench.errors import EEBenchError, json_depth

MAX_DEPTH = 100
"""Deepest nesting accepted: results files nest a handful of levels (tasks, episodes, metrics)."""
MAX_BYTES = 256 * 2**20
"""Largest file accepted (a vla-eval or lerobot-eval results file of 100,000 episodes is a few MiB)."""



def nesting_depth(text: str) -> int:
    """How deep ``text``'s arrays and objects nest, brackets inside strings not counted
    (:func:`eebench.errors.json_depth`, which the servers' reader uses too).

    >>> nesting_depth('[1, {"a": [2]}]'), nesting_depth('"[[["'), nesting_depth("3")
    (3, 0, 0)
    """
    return json_depth(text)


def load_json_bounded(
    source: str | bytes | Path,
    what: str,
    fix: str = "give the file the tool wrote",
    max_bytes: int = MAX_BYTES,
    max_depth: int = MAX_DEPTH,
) -> Any:
    """Decode ``source`` (a file's :class:`~pathlib.Path`, or the text itself) once it is known to be at
    most ``max_bytes`` long and nested at most ``max_depth`` deep; ``what`` names it in the error
    line (a file's path), ``fix`` says what to give instead."""
    if isinstance(source, Path):
        try:
            size = source.stat().st_size
            if size > max_bytes:
                raise EEBenchError(f"{what} is {size / 2**20:.0f} MiB, over the {max_bytes / 2**20:.0f} MiB "
                                   f"accepted: {fix}")
            data: str | bytes = source.read_bytes()
        except OSError as err:
            raise EEBenchError(f"cannot read {what}: {err.strerror}: {fix}") from None
    else:
        data = source
    if len(data) > max_bytes:
        raise EEBenchError(f"{what} is over the {max_bytes / 2**20:.0f} MiB accepted: {fix}")
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
    except UnicodeDecodeError as err:
        raise EEBenchError(f"{what} is not JSON (not UTF-8 text: {err.reason}): {fix}") from None
    if json_depth(text, stop_above=max_depth) > max_depth:
        raise EEBenchError(f"{what} is nested deeper than {max_depth} levels (the limit): {fix}")
    try:
        return json.loads(text)
    except RecursionError:  # a depth the scan did not see (it counts every bracket outside a string)
        raise EEBenchError(f"{what} is nested deeper than {max_depth} levels (the limit): {fix}") from None
    except ValueError as err:
        raise EEBenchError(f"{what} is not JSON ({err}): {fix}") from None
