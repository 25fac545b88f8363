"""What a benchmark writes beside its numbers: the command, the machine, the date and eebench's commit
(:func:`provenance`, :func:`made_by`), and paths named so the files read the same on any machine.

A path under the working directory (the repository) is written relative to it, and the recorded
command leaves out ``--out``, the folder the files went to, which changes no number:

    >>> import os
    >>> portable(os.path.join(os.getcwd(), "results", "ckpt"))
    'results/ckpt'
    >>> command_line("benchmarks/eval_throughput.py", ["--episodes", "8", "--out", "/tmp/x"])
    'python benchmarks/eval_throughput.py --episodes 8'
"""

from __future__ import annotations

import os
import platform
import shlex
import socket
from datetime import UTC, datetime

from eebench.analysis.report import relative_to_root
from eebench.provenance import git_revision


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
    return shlex.join(["python", script, *kept])


def machine() -> str:
    """This machine as a results file names it: host, architecture, CPU count."""
    return f"{socket.gethostname()}, {platform.machine()}, {os.cpu_count()} CPUs"


def provenance(script: str, argv: list[str]) -> dict[str, str]:
    """The command, machine, date (UTC) and eebench commit of a benchmark run, for its JSON document."""
    return {"command": command_line(script, argv), "machine": machine(),
            "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M"), "commit": git_revision()[:10]}


def made_by(prov: dict[str, str]) -> str:
    """The line a benchmark's markdown file carries under its title.

        >>> made_by({"command": "python benchmarks/x.py", "machine": "vm, x86_64, 2 CPUs", "date": "2026-12-18 10:00",
        ...          "commit": "0123abcdef"})
        'Made by `python benchmarks/x.py` on vm, x86_64, 2 CPUs, 2026-12-18 10:00 UTC; eebench commit: 0123abcdef.'
    """
    return f"Made by `{prov['command']}` on {prov['machine']}, {prov['date']} UTC; eebench commit: {prov['commit']}."


def with_provenance(lines: list[str], prov: dict[str, str]) -> list[str]:
    """A markdown file's ``lines`` with :func:`made_by` after its title (the first line)."""
    return [*lines[:1], "", made_by(prov), *lines[1:]]
