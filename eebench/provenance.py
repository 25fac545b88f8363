"""Where a result came from: versions, source revision, host device and command line.

Everything here is cheap and never imports torch, lerobot or transformers: versions come from
installed package metadata, the revision from ``git`` on eebench's own source tree.

    >>> p = collect(device="cpu")
    >>> sorted(p)[:4]
    ['command', 'device', 'eebench_version', 'git_revision']
    >>> p["device"]
    'cpu'
    >>> utc_now().endswith("+00:00")
    True
"""

from __future__ import annotations

import subprocess
import sys
from datetime import UTC, datetime
from functools import lru_cache
from importlib import metadata
from pathlib import Path

# Packages whose versions change results; read from metadata so collecting them stays fast.
TRACKED_PACKAGES = ("lerobot", "torch", "transformers")


def utc_now() -> str:
    """The current time as an ISO 8601 UTC string (second precision)."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def package_version(name: str) -> str:
    """Installed version of ``name`` or ``"unknown"``; never imports the package."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


@lru_cache(maxsize=1)
def git_revision() -> str:
    """``git rev-parse HEAD`` of the source tree eebench is imported from, ``+dirty`` if modified.

    ``"unknown"`` when eebench is installed outside a git checkout or git is missing.
    """
    source = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        if rev.returncode != 0:
            return "unknown"
        # Only the package and its tests count: untracked results files must not mark a run dirty.
        status = subprocess.run(
            ["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    dirty = "+dirty" if status.returncode == 0 and status.stdout.strip() else ""
    return rev.stdout.strip() + dirty


def name_policy_id(policy: str) -> str:
    """The identity of a policy whose weights gave none (no revision, no hash): its name, marked as such.

    >>> name_policy_id("smolvla-tiny")
    'name:smolvla-tiny'
    """
    return f"name:{policy}"


def policy_identity(policy: str, revision: str | None) -> str:
    """``policy_id`` of a policy: its revision / fingerprint / weights hash, else :func:`name_policy_id`."""
    return revision or name_policy_id(policy)


def collect(device: str | None = None, argv: list[str] | None = None) -> dict[str, str | None]:
    """Provenance fields common to every run (the caller adds policy, exits and times).

    ``device`` is passed in by the caller (e.g. ``"cuda:0 NVIDIA H100"``) because finding it out
    would mean importing torch.
    """
    from eebench import __version__

    return {
        "eebench_version": __version__,
        "git_revision": git_revision(),
        **{f"{name}_version": package_version(name) for name in TRACKED_PACKAGES},
        "device": device,
        "command": " ".join(argv if argv is not None else sys.argv),
    }
