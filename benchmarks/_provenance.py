"""How a benchmark names what it ran in the files it writes, so they read the same on any machine.

A path under the working directory (the repository) is written relative to it, and the recorded
command leaves out ``--out``, the folder the files went to, which changes no number:

    >>> import os
    >>> portable(os.path.join(os.getcwd(), "results", "ckpt"))
    'results/ckpt'
    >>> command_line("benchmarks/eval_throughput.py", ["--episodes", "8", "--out", "/tmp/x"])
    'python benchmarks/eval_throughput.py --episodes 8'
"""

from __future__ import annotations

from eebench.analysis.report import relative_to_root


def portable(path: str | None) -> str | None:
    """``path`` relative to the working directory when it lies under it, else unchanged."""
    return None if path is None else relative_to_root(str(path))


def command_line(script: str, argv: list[str]) -> str:
    """``python SCRIPT ARGS`` as run, without ``--out DIR`` and with paths under the working directory relative."""
    kept, skip = [], False
    for word in argv:
        if skip:
            skip = False
        elif word == "--out":
            skip = True
        elif not word.startswith("--out="):
            kept.append(portable(word))
    return " ".join(["python", script, *kept])
