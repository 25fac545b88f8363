"""User-facing errors: one line that names the problem and the fix.

The CLI prints ``EEBenchError`` messages without a traceback; everything else is a bug.

    >>> from eebench.errors import did_you_mean
    >>> did_you_mean("smolvla-tinny", ["smolvla-tiny", "smolvla-libero"])
    " (did you mean 'smolvla-tiny'?)"
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class EEBenchError(Exception):
    """An error caused by the user's input or environment, explained in one line."""


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """A ' (did you mean ...?)' suffix for the closest choices, or '' when none is close."""
    close = difflib.get_close_matches(name, list(choices), n=3, cutoff=0.6)
    if not close:
        return ""
    return " (did you mean " + " or ".join(repr(c) for c in close) + "?)"


def unknown(kind: str, name: str, choices: Iterable[str]) -> EEBenchError:
    """``unknown policy 'x' (did you mean 'y'?); choose from: a, b``."""
    choices = sorted(choices)
    return EEBenchError(f"unknown {kind} {name!r}{did_you_mean(name, choices)}; choose from: {', '.join(choices)}")
