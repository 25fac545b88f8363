"""``eebench`` command line: one module per subcommand, registered on one typer app.

    $ eebench --help
    $ eebench verify --policy smolvla-tiny
"""

from __future__ import annotations

import importlib
import re
import sys

from eebench.cli.app import app

# One module per subcommand; each registers itself on `app` when imported.
SUBCOMMAND_MODULES = [
    "eebench.cli.info",
    "eebench.cli.verify",
    "eebench.cli.profile",
    "eebench.cli.eval",
    "eebench.cli.distil",
    "eebench.cli.results",
    "eebench.cli.pareto",
    "eebench.cli.heatmap",
    "eebench.cli.best",
    "eebench.cli.ablation",
    "eebench.cli.compose",
    "eebench.cli.controllers",
    "eebench.cli.realtime",
    "eebench.cli.testbed",
    "eebench.cli.sweep",
    "eebench.cli.report",
    "eebench.cli.serve",
]

for _name in SUBCOMMAND_MODULES:
    importlib.import_module(_name)


def _version(value: bool) -> None:
    if value:
        from eebench import __version__

        print(f"eebench {__version__}")
        raise SystemExit(0)


@app.callback()
def _root(
    version: bool = __import__("typer").Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
    quiet: bool = __import__("typer").Option(
        False, "--quiet", "-q", help="Show only warnings and errors on stderr (no eebench notes)."
    ),
    verbose: bool = __import__("typer").Option(
        False, "--verbose", "-v", help="Show every log record, third parties' included."
    ),
) -> None:
    """Benchmark and profile (V, A, D) compute budgets of flow-matching VLA policies."""
    from eebench import logs

    if quiet and verbose:
        from eebench.errors import EEBenchError

        raise EEBenchError("--quiet and --verbose contradict each other: give one")
    logs.configure("quiet" if quiet else "verbose" if verbose else "normal")


def main(args: list[str] | None = None) -> None:
    """Entry point; the one error path of every subcommand.

    User errors (``EEBenchError``) and usage errors (typer's) print ``eebench: error: <what> (<fix>)``
    on stderr and exit with status 2. Ctrl-C and
    SIGTERM print one line saying what was kept and how to resume, and exit 130 or 143.
    """
    from eebench import logs
    from eebench.errors import EEBenchError, Interrupted, install_signal_handlers

    install_signal_handlers()
    logs.configure()  # before any subcommand imports a library that logs; --quiet/--verbose adjust it
    try:
        status = app(args=args, prog_name="eebench", standalone_mode=False)
    except EEBenchError as err:
        _fail(str(err))
    except Interrupted as err:
        _last_line(f"eebench: {err}", own_process=args is None)
        raise SystemExit(err.exit_code) from None
    except KeyboardInterrupt as err:  # before typer ran the command (imports)
        _interrupted(err, own_process=args is None)
    except Exception as err:
        if _is_disk_full(err):
            _fail(_disk_full_line(err))
        if not _is_click_error(err):
            raise
        _usage_error(err)
    if status == 130:  # typer turned a KeyboardInterrupt no command described into Exit(130)
        _interrupted(None, own_process=args is None)
    if isinstance(status, int) and status:  # typer.Exit(n) is returned, not raised, here
        raise SystemExit(status)


def _is_disk_full(err: BaseException) -> bool:
    from eebench.outputs import is_disk_full

    return is_disk_full(err) or (err.__cause__ is not None and is_disk_full(err.__cause__))


def _disk_full_line(err: BaseException) -> str:
    """A write no command caught (a library's own, a cache's): what it was, when the error names it."""
    import os
    from pathlib import Path

    from eebench.outputs import LOW_SPACE, disk_full_error, free_bytes

    cause = err if getattr(err, "filename", None) else err.__cause__ or err
    target = getattr(cause, "filename", None)
    if target:
        return str(disk_full_error("", target, fix="free some space there, or point the command elsewhere"))
    # the error does not say where: name the places a command writes whose disk is the full one
    home = os.environ.get("EEBENCH_HOME") or str(Path.home() / ".cache" / "eebench")
    for label, place in (("under EEBENCH_HOME", home), ("in the current folder", os.getcwd())):
        free = free_bytes(place)
        if free is not None and free < LOW_SPACE:
            return str(disk_full_error(label, place, fix="free some space there, or point the command elsewhere"
                                       + (" (set EEBENCH_HOME to a folder on another disk)" if "HOME" in label
                                          else "")))
    return f"the disk is full ({type(err).__name__}: {err}); free some space, or point the command elsewhere"


def _fail(message: str) -> None:
    print(f"eebench: error: {message}", file=sys.stderr)
    raise SystemExit(2) from None


def _interrupted(err: BaseException | None, own_process: bool) -> None:
    import signal

    from eebench.errors import last_signal

    signum = getattr(err, "signum", None) or last_signal() or signal.SIGINT
    _last_line(f"eebench: interrupted by {signal.Signals(signum).name} before anything was written "
               "(run the command again)", own_process)
    raise SystemExit(128 + signum) from None


def _last_line(text: str, own_process: bool) -> None:
    """Print an interrupted command's one line as the last thing on stderr: what was kept is already
    saved, and the shutdown that follows (worker pools and queues cut off mid-message) could
    otherwise add noise such as "SystemError: deallocated BytesIO object has exported buffers"
    (seen once after SIGTERM to `eval --workers 2`). Only when ``main`` runs the process's own
    command line: called with ``args`` (in-process, as tests do) the caller's stderr stays open."""
    import os

    print(text, file=sys.stderr, flush=True)
    if not own_process:
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    sys.stderr = open(os.devnull, "w")  # noqa: SIM115 (open until the interpreter exits)


def _is_click_error(err: BaseException) -> bool:
    # typer 0.29 raises its own bundled copies of click's exceptions (typer._click); plain click's
    # are accepted too, in case a dependency raises them.
    from typer._click.exceptions import ClickException
    from typer.exceptions import Abort

    classes: tuple[type, ...] = (ClickException, Abort)
    try:
        import click

        classes += (click.ClickException, click.Abort)
    except ImportError:
        pass
    return isinstance(err, classes)


def _usage_error(err: Exception) -> None:
    """One ``eebench: error:`` line naming the option and pointing at ``--help``; exit 2."""
    ctx = getattr(err, "ctx", None)
    if type(err).__name__ == "NoArgsIsHelpError":  # `eebench` or `eebench results` alone
        print(ctx.get_help())
        names = sorted(getattr(ctx.command, "commands", {}) or {})
        _fail(f"no command given (choose one of: {', '.join(names)}; "
              f"`{ctx.command_path} COMMAND --help` explains each)")
    if type(err).__name__ == "Abort":
        _fail("aborted (nothing was written)")
    message = err.format_message() if hasattr(err, "format_message") else str(err)
    message = message.rstrip(".").replace("Value error, ", "")  # pydantic's prefix on enum values
    message = message[:1].lower() + message[1:]
    commands = getattr(getattr(ctx, "command", None), "commands", None)
    if commands and message.startswith("no such command"):
        from eebench.errors import did_you_mean

        message += did_you_mean(message.split("'")[1], commands)
    choice = re.search(r"'([^']*)' is not one of (.*)$", message)
    if choice:  # an enum option: name the closest choice, as unknown names elsewhere do
        from eebench.errors import did_you_mean

        message += did_you_mean(choice.group(1), re.findall(r"'([^']*)'", choice.group(2)))
    if ctx is not None:  # one line: the pointer to --help stands in for typer's usage line
        _fail(f"{message} (see `{ctx.command_path} --help`)")
    _fail(message)
