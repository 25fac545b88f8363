"""User-facing errors and interruptions: one line that names the problem and the fix.

The CLI prints ``EEBenchError`` messages without a traceback (exit status 2); everything else is a
bug. Ctrl-C and SIGTERM end a command with :class:`Interrupted`: one line saying what was kept and
how to resume, exit status 130 (SIGINT) or 143 (SIGTERM).

    >>> from eebench.errors import did_you_mean
    >>> did_you_mean("smolvla-tinny", ["smolvla-tiny", "pi05-tiny"])
    " (did you mean 'smolvla-tiny'?)"
    >>> str(Interrupted("3 episodes kept in results/eebench.sqlite", "run the same command again", signal.SIGTERM))
    'interrupted by SIGTERM: 3 episodes kept in results/eebench.sqlite (run the same command again)'
"""

from __future__ import annotations

import difflib
import signal
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager


class EEBenchError(Exception):
    """An error caused by the user's input or environment, explained in one line."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Python raises KeyboardInterrupt for SIGINT, so the same cleanup runs
    (``except KeyboardInterrupt`` marks a run ``interrupted``)."""

    signum = signal.SIGTERM


class Interrupted(BaseException):
    """A command stopped by Ctrl-C or SIGTERM after saving what it could.

    A BaseException (not a KeyboardInterrupt) so that neither ``except Exception`` nor typer's
    KeyboardInterrupt handling swallows the message on its way to the CLI's entry point.
    """

    def __init__(self, kept: str, resume: str, signum: int = signal.SIGINT):
        super().__init__(kept, resume, signum)
        self.kept, self.resume, self.signum = kept, resume, int(signum)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def __str__(self) -> str:
        return f"interrupted by {signal.Signals(self.signum).name}: {self.kept} ({self.resume})"


def signum_of(err: BaseException) -> int:
    """The signal behind a KeyboardInterrupt: SIGTERM for :class:`Terminated`, or once one was
    received (a library, Ray's driver among them, may raise its own KeyboardInterrupt), else SIGINT."""
    return int(getattr(err, "signum", None) or last_signal() or signal.SIGINT)


_received: list[int] = []  # SIGTERM once received: typer turns any KeyboardInterrupt into status 130


def last_signal() -> int | None:
    """SIGTERM if one was received in this process, else None (Ctrl-C is Python's own SIGINT)."""
    return _received[-1] if _received else None


_pending: list[int] = []  # a signal that arrived during an import, raised once the import is done
RETRY_S = 0.05


def _must_wait(frame) -> bool:
    """Whether an exception raised in ``frame`` now would be lost or fatal: the main thread is
    inside an import (a native extension's initialiser among others) or a finalizer (``__del__``,
    run wherever the garbage collector runs: Python prints what it raises as "Exception ignored"
    and goes on, so the interrupt would vanish)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib") or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def _raise_for(signum: int) -> None:
    if signum == signal.SIGTERM:
        _received.append(signum)
        raise Terminated()
    raise KeyboardInterrupt()


def _on_signal(signum, frame) -> None:
    # An exception raised while a C++ extension is being imported can abort the process
    # (pybind11's error_already_set thrown through its initialiser), and one raised in a finalizer
    # is printed and dropped: wait until the main thread is out of both.
    if _must_wait(frame):
        _pending.append(signum)
        signal.signal(signal.SIGALRM, _on_retry)
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    _raise_for(signum)


def _on_retry(signum, frame) -> None:
    if not _pending:
        return
    if _must_wait(frame):
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    _raise_for(_pending.pop())


def install_signal_handlers() -> None:
    """SIGTERM raises :class:`Terminated` (a KeyboardInterrupt), so ``kill`` cleans up like Ctrl-C;
    both wait for an import under way to finish (never an abort during start-up). A SIGINT the
    process was told to ignore (a background job) stays ignored."""
    signal.signal(signal.SIGTERM, _on_signal)
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _on_signal)


@contextmanager
def on_interrupt(describe: Callable[[], tuple[str, str]]) -> Iterator[None]:
    """Turn Ctrl-C/SIGTERM inside the block into :class:`Interrupted` with ``describe()``'s
    (what was kept, how to resume). An :class:`Interrupted` raised deeper passes unchanged.

        >>> with on_interrupt(lambda: ("3 episodes kept", "run it again")):
        ...     raise KeyboardInterrupt  # Ctrl-C during the long work
        Traceback (most recent call last):
        eebench.errors.Interrupted: interrupted by SIGINT: 3 episodes kept (run it again)
    """
    try:
        yield
    except KeyboardInterrupt as err:
        kept, resume = describe()
        raise Interrupted(kept, resume, signum_of(err)) from None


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


# --- JSON from files and clients, nesting bounded before it is parsed ------------------------------

MAX_JSON_DEPTH = 64  # eebench's own documents nest a handful of levels; Python's parser recurses per level
_JSON_STRING = None  # compiled on first use


class JSONTooDeep(EEBenchError, ValueError):
    """JSON nested deeper than a reader allows (a ValueError too, like any JSON that cannot be read)."""


def json_depth(text: str, stop_above: int | None = None) -> int:
    """How deeply ``text`` nests arrays and objects (brackets inside strings do not count); counting
    stops once the depth passes ``stop_above``.

    >>> json_depth('{"a": [1, {"b": "]]]["}], "c": []}')
    3
    """
    import re

    global _JSON_STRING
    if _JSON_STRING is None:
        _JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
    depth = deepest = 0
    for match in re.finditer(r"[\[\]{}]", _JSON_STRING.sub('""', text)):
        depth += 1 if match.group() in "[{" else -1
        if depth > deepest:
            deepest = depth
            if stop_above is not None and deepest > stop_above:
                break
    return deepest


def load_json(text: str | bytes, what: str = "JSON", max_depth: int = MAX_JSON_DEPTH):
    """``json.loads(text)`` for text from a user's file or a client, refused in one line
    (:class:`JSONTooDeep`) when it nests deeper than ``max_depth`` levels, before it is parsed (a
    200,000-deep document would otherwise end in RecursionError). Invalid JSON raises
    ``json.JSONDecodeError`` as ``json.loads`` does.

    >>> load_json('{"budgets": {"reach-v3": [8, 16, 10]}}')
    {'budgets': {'reach-v3': [8, 16, 10]}}
    >>> load_json("[" * 200_000 + "]" * 200_000, "results.json")
    Traceback (most recent call last):
    ...
    eebench.errors.JSONTooDeep: results.json nests JSON deeper than 64 levels: not a document eebench reads
    """
    import json

    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("utf-8")
    if json_depth(text, stop_above=max_depth) > max_depth:
        raise JSONTooDeep(f"{what} nests JSON deeper than {max_depth} levels: not a document eebench reads")
    return json.loads(text)
