"""Helpers shared by tests that run the real CLI, in subprocesses or in this process (:func:`invoke`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "eebench"]


def cli_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    env["HF_HUB_OFFLINE"] = "1"
    return env


def invoke(*args, env: dict | None = None, cwd=None) -> subprocess.CompletedProcess:
    """``eebench ARGS`` in this process, through the console script's entry point
    (``eebench.cli.main``: the same parsing, error path and exit statuses), its stdout, stderr and
    exit status captured as :func:`subprocess.run` would return them. A subprocess pays the
    interpreter's start and every import again (torch, lerobot: several seconds a call); use one
    where the process itself is under test (signals, start-up, environment variables read at import).

    ``env`` entries are set for the call only; an exception the CLI lets through becomes exit
    status 1 with its traceback on stderr, as in a subprocess."""
    import contextlib
    import io
    import logging
    import signal
    import traceback

    from eebench.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved_env = {k: os.environ.get(k) for k in (env or {})}
    saved_signals = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    root = logging.getLogger()
    saved_levels = [(lg, lg.level) for lg in (root, logging.getLogger("eebench"))]
    saved_cwd = os.getcwd()
    code = 0
    try:
        os.environ.update({k: str(v) for k, v in (env or {}).items()})
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main([str(a) for a in args])
            except SystemExit as exit_:
                code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
            except Exception:  # noqa: BLE001  (a traceback, as the subprocess would print it)
                traceback.print_exc()
                code = 1
    finally:
        os.chdir(saved_cwd)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        for s, handler in saved_signals.items():
            signal.signal(s, handler)
        # the CLI's stderr handler was bound to this call's stream: the next call makes its own
        for handler in [h for h in root.handlers if h.get_name() == "eebench-cli"]:
            root.removeHandler(handler)
        for logger, level in saved_levels:
            logger.setLevel(level)
    return subprocess.CompletedProcess([*CLI, *map(str, args)], code, out.getvalue(), err.getvalue())
