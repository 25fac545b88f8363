"""The product's files speak of the product: results name no machine's paths, the README's commands
parse, and no file tells the history of how it was built (that is git log's and CHANGELOG.md's job)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# an absolute path of the machine that wrote a file: a home, a scratch or a work folder
MACHINE_PATH = re.compile(rb"(?<![\w.~-])/(?:work|root|home|tmp|Users|mnt|private|var/folders|scratch|data)/")


def tracked(*folders: str) -> list[Path]:
    """Files git tracks under ``folders`` (every file there when this is not a git checkout)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", *folders], capture_output=True,
                             check=True).stdout
        return [ROOT / name for name in out.decode().split("\0") if name]
    except (OSError, subprocess.CalledProcessError):
        return [p for folder in folders for p in (ROOT / folder).rglob("*") if p.is_file()]


def test_no_committed_result_names_an_absolute_machine_path():
    files = tracked("results")
    assert files, "no committed results found"
    offenders = [f"{p.relative_to(ROOT)}: {m.group().decode()!r}" for p in files
                 for m in [MACHINE_PATH.search(p.read_bytes())] if m]
    assert offenders == [], "absolute paths in results (write them relative to the repository): " + str(offenders)


def test_machine_path_pattern_catches_paths_and_spares_relative_ones():
    assert MACHINE_PATH.search(b"--policy /work/clone13/results/x") and MACHINE_PATH.search(b'"out": "/tmp/et1"')
    assert not MACHINE_PATH.search(b"results/testbed/full/train and ~/.cache/eebench and docs/work/x")
