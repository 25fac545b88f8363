"""How eebench logs, and how the CLI keeps third-party noise off the terminal.

The library logs through ``logging.getLogger(__name__)`` (loggers ``eebench.<module>``) and never
configures logging: a program that imports eebench chooses what it sees. Notes the user should
read (a store read through a migrated copy, a policy name that several weights share) are INFO;
something that may make a result wrong is WARNING. The CLI calls :func:`configure` once: eebench's
records go to stderr as ``eebench: note: ...`` / ``eebench: warning: ...``, third-party records
keep lerobot's ``LEVEL:logger:message`` form, and the loggers in :data:`NOISE` are raised to
ERROR (``--verbose`` shows them and third parties' INFO records, ``--quiet`` only warnings and errors).

Third-party noise is filtered by logger, never by ``logging.disable`` (which would silence
eebench's own records too). lerobot logs through the root logger (``logging.warning(...)``), so
its records are recognised by the file that emitted them (:class:`FromPackages`).

    >>> import logging
    >>> record = logging.LogRecord("root", logging.WARNING, "/x/site-packages/lerobot/policies/f.py", 1, "m", (), None)
    >>> FromPackages(["lerobot"], roots=["/x/site-packages"]).filter(record)
    False
    >>> record.levelno = logging.ERROR  # errors always pass
    >>> FromPackages(["lerobot"], roots=["/x/site-packages"]).filter(record)
    True
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import sys
from collections.abc import Iterable, Iterator

# Third-party loggers whose WARNING-level records are known noise on every eebench command.
NOISE = {
    "robosuite_logs": "robosuite's 'No private macro file found!' at every import",
    "transformers": "model-building notices (weights not initialised from a checkpoint: eebench's are random or "
                    "checked)",
    "torch.utils.flop_counter": "one line per op the flop counter cannot count (conv2d)",
}

# Packages that log through the root logger, and whose WARNING-level records are noise while
# eebench builds a policy (``check_weights_loaded`` turns a key problem into one error instead).
ROOT_LOGGING_PACKAGES = ("lerobot",)

VERBOSITIES = ("quiet", "normal", "verbose")
_HANDLER_NAME = "eebench-cli"


def _package_dirs(packages: Iterable[str], roots: Iterable[str] | None) -> tuple[str, ...]:
    if roots is not None:
        return tuple(os.path.join(r, p) + os.sep for r in roots for p in packages)
    dirs = []
    for package in packages:
        spec = importlib.util.find_spec(package)
        for location in (spec.submodule_search_locations or []) if spec else []:
            dirs.append(os.path.join(location, ""))
    return tuple(dirs)


class FromPackages(logging.Filter):
    """Drops records below ``level`` emitted by code inside ``packages`` (whatever logger it used)."""

    def __init__(self, packages: Iterable[str], level: int = logging.ERROR, roots: Iterable[str] | None = None):
        super().__init__()
        self.dirs = _package_dirs(packages, roots)
        self.level = level

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= self.level or not record.pathname.startswith(self.dirs)


@contextlib.contextmanager
def quiet(packages: Iterable[str] = ROOT_LOGGING_PACKAGES, level: int = logging.ERROR) -> Iterator[None]:
    """Within the block, drop records below ``level`` from ``packages`` (named loggers and root-logged ones)."""
    packages = tuple(packages)
    root = logging.getLogger()
    only = FromPackages(packages, level)
    named = [logging.getLogger(p) for p in packages]
    before = [lg.level for lg in named]
    root.addFilter(only)
    for lg in named:
        lg.setLevel(max(level, lg.getEffectiveLevel()))
    try:
        yield
    finally:
        root.removeFilter(only)
        for lg, lvl in zip(named, before, strict=True):
            lg.setLevel(lvl)


class _Format(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        if record.name == "eebench" or record.name.startswith("eebench."):
            kind = {logging.DEBUG: "debug", logging.INFO: "note"}.get(record.levelno, record.levelname.lower())
            text = f"eebench: {kind}: {record.getMessage()}"
            if record.exc_info:
                text += "\n" + self.formatException(record.exc_info)
            return text
        return f"{record.levelname}:{record.name}:{record.getMessage()}"


def configure(verbosity: str = "normal") -> None:
    """The CLI's logging: one stderr handler on the root logger, eebench's level, the noise table.

    Idempotent (a second call replaces the first's settings). ``verbosity``: ``quiet`` (eebench's
    warnings and errors only), ``normal`` (eebench's notes too; the :data:`NOISE` loggers at
    ERROR), ``verbose`` (eebench's debug records, third parties' INFO records and the noise too).
    """
    if verbosity not in VERBOSITIES:
        raise ValueError(f"verbosity {verbosity!r} is not one of {VERBOSITIES}")
    root = logging.getLogger()
    handler = next((h for h in root.handlers if h.get_name() == _HANDLER_NAME), None)
    if handler is None:
        handler = logging.StreamHandler(sys.stderr)
        handler.set_name(_HANDLER_NAME)
        handler.setFormatter(_Format())
        root.addHandler(handler)  # root has a handler now, so a library's logging.warning() adds no other
    levels = {"quiet": logging.WARNING, "normal": logging.INFO, "verbose": logging.DEBUG}
    logging.getLogger("eebench").setLevel(levels[verbosity])
    root.setLevel(logging.INFO if verbosity == "verbose" else logging.WARNING)
    for name in NOISE:
        logging.getLogger(name).setLevel(logging.NOTSET if verbosity == "verbose" else logging.ERROR)
