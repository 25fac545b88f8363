"""Files a command writes: whole or not at all, and a full disk said in one line.

A full filesystem shows up as ``OSError(ENOSPC)`` from Python, ``SQLITE_FULL`` (or, when SQLite
cannot grow its ``-shm`` map, a ``disk I/O error``) from SQLite, and as text in the errors of
libraries that write on their own (safetensors' ``No space left on device (os error 28)``).
:func:`is_disk_full` knows them all; :func:`disk_full_error` says what could not be written, how
much room there is and how much was needed. :func:`atomic_write` and :func:`staged_dir` write
under a temporary name and move the result in place only once it is whole, so a full disk, an
error or Ctrl-C leaves nothing partial behind.

    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "report"
    >>> with staged_dir(out, "the report", "--out") as stage:
    ...     _ = (stage / "report.md").write_text("# a report\\n")
    >>> sorted(p.name for p in out.iterdir())
    ['report.md']
    >>> with staged_dir(out / "again", "the report", "--out") as stage:
    ...     raise ValueError("the work failed")  # or Ctrl-C, or a full disk: nothing of it is left
    Traceback (most recent call last):
    ValueError: the work failed
    >>> sorted(p.name for p in out.iterdir())
    ['report.md']
"""

from __future__ import annotations

import errno
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from eebench.errors import EEBenchError

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
FULL_WORDS = ("no space left on device", "database or disk is full", "disk quota exceeded", "os error 28")
LOW_SPACE = 1 << 20
"""Free bytes under which SQLite's ``disk I/O error`` is taken for a full disk (it maps its ``-shm``
file in 32 KiB pieces and its pages are 4 KiB: a disk with a MiB left can still grow them)."""


def is_disk_full(err: BaseException) -> bool:
    """Whether ``err`` says the disk (or the user's quota) is full.

    >>> is_disk_full(OSError(errno.ENOSPC, "No space left on device")), is_disk_full(OSError(errno.EACCES, "x"))
    (True, False)
    >>> is_disk_full(RuntimeError("Error while serializing: IoError(Os { code: 28, ... })"))
    False
    >>> is_disk_full(sqlite3.OperationalError("database or disk is full"))
    True
    """
    if isinstance(err, OSError) and err.errno in FULL_ERRNOS:
        return True
    if isinstance(err, sqlite3.Error) and (getattr(err, "sqlite_errorcode", 0) or 0) & 0xFF == sqlite3.SQLITE_FULL:
        return True
    text = str(err).lower()
    return any(words in text for words in FULL_WORDS)


def is_disk_io_error(err: BaseException) -> bool:
    """SQLite's SQLITE_IOERR family (a write or a map the file system refused)."""
    code = (getattr(err, "sqlite_errorcode", 0) or 0) & 0xFF
    return isinstance(err, sqlite3.Error) and (code == sqlite3.SQLITE_IOERR or "disk i/o error" in str(err).lower())


def free_bytes(path: str | os.PathLike) -> int | None:
    """Free bytes on the file system that holds ``path`` (or would: its nearest existing folder)."""
    here = Path(path).absolute()
    while not here.exists() and here != here.parent:
        here = here.parent
    try:
        return shutil.disk_usage(here).free
    except OSError:
        return None


def full_or_io_error(err: BaseException, path: str | os.PathLike) -> bool:
    """Whether ``err``, met writing ``path``, is the disk being full: said so, or SQLite's I/O error on
    a file system with almost nothing left."""
    if is_disk_full(err):
        return True
    free = free_bytes(path)
    return is_disk_io_error(err) and free is not None and free < LOW_SPACE


def size_text(n: int) -> str:
    """
    >>> size_text(0), size_text(4096), size_text(3 * 2**20 + 1)
    ('0 B', '4.0 KiB', '3.0 MiB')
    """
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def disk_full_error(what: str, path: str | os.PathLike, need: int | None = None,
                    fix: str = "free some space there, or choose another place") -> EEBenchError:
    """The one line for a write of ``what`` at ``path`` that the disk had no room for.

    >>> str(disk_full_error("the table", "/nonexistent/x.csv", need=5000, fix="free some space")).split(": ")[0]
    'cannot write the table /nonexistent/x.csv'
    """
    free = free_bytes(path)
    room = "" if free is None else f"{size_text(free)} free"
    if need:
        room += (", " if room else "") + f"{size_text(need)} needed"
    subject = f"{what} {path}" if what else str(path)
    return EEBenchError(f"cannot write {subject}: the disk is full" + (f" ({room})" if room else "") + f"; {fix}")


def atomic_write(path: str | os.PathLike, data: bytes | str, what: str, flag: str = "--out") -> Path:
    """Write ``data`` to ``path`` whole or not at all (a temporary file beside it, renamed in place)."""
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and is_disk_full(err):
            raise disk_full_error(what, path, len(payload),
                                  f"free some space there, or choose another {flag}") from None
        if isinstance(err, OSError):
            raise EEBenchError(f"cannot write {what} {path}: {err.strerror} (choose another {flag})") from None
        raise
    return path


@contextmanager
def staged_dir(out: str | os.PathLike, what: str, flag: str = "--out") -> Iterator[Path]:
    """A temporary folder beside ``out`` to write into; its contents move into ``out`` (created,
    or merged into: files of the same name replaced) when the block ends without error. On an
    error, a full disk or Ctrl-C the folder is removed, with every parent of ``out`` it created,
    so nothing partial is left. Made at once: an ``out`` nothing can be written under fails
    before any work (``/proc/x``: no writable folder there)."""
    out = Path(out).expanduser()
    anchor, created = out, []
    while not anchor.exists():
        created.append(anchor)
        anchor = anchor.parent
    if not anchor.is_dir():
        raise EEBenchError(f"{flag} {out}: {anchor} is a file, not a folder (choose another {flag})")
    try:
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=anchor))
    except OSError as err:
        if is_disk_full(err):
            raise disk_full_error(what, out, fix=f"free some space there, or choose another {flag}") from None
        raise EEBenchError(f"{flag} {out}: cannot write under {anchor} ({err.strerror}; "
                           f"choose another {flag})") from None
    try:
        yield stage
        out.mkdir(parents=True, exist_ok=True)
        _move_into(stage, out)
    except BaseException as err:
        shutil.rmtree(stage, ignore_errors=True)
        for folder in created:  # deepest first; only if still empty (nothing else wrote there)
            try:
                folder.rmdir()
            except OSError:
                break
        if is_disk_full(err):
            raise disk_full_error(what, out, fix=f"free some space there, or choose another {flag}") from None
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _move_into(source: Path, target: Path) -> None:
    for child in sorted(source.iterdir()):
        dest = target / child.name
        if child.is_dir() and dest.is_dir():
            _move_into(child, dest)
        else:
            os.replace(child, dest)
