"""``eebench`` command line: one module per subcommand, registered on one typer app.

    $ eebench --help
    $ eebench verify --policy smolvla-tiny
"""

from __future__ import annotations

import importlib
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
    "eebench.cli.testbed",
    "eebench.cli.sweep",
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
    version: bool = __import__("typer").Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Benchmark and profile (V, A, D) compute budgets of flow-matching VLA policies."""


def main() -> None:
    """Entry point: user errors print one line (no traceback) and exit with status 2."""
    from eebench.errors import EEBenchError

    try:
        app(standalone_mode=False)
    except EEBenchError as err:
        print(f"eebench: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except SystemExit:
        raise
    except Exception as err:  # click usage errors arrive here with standalone_mode=False
        import click

        if isinstance(err, click.exceptions.ClickException):
            err.show()
            raise SystemExit(err.exit_code) from None
        if isinstance(err, click.exceptions.Abort):
            print("eebench: aborted", file=sys.stderr)
            raise SystemExit(130) from None
        raise
