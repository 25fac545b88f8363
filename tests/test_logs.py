"""Logging: the library logs to eebench.* loggers, the CLI shows its notes and filters third-party noise by logger."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from helpers import CLI, ROOT, cli_env

V1 = Path(__file__).resolve().parent / "fixtures" / "store_v1.sqlite"

# The CLI's configuration, then one record of each kind, as the commands emit them.
EMIT = """
import logging, sys
from eebench import logs
logs.configure(sys.argv[1])
logging.getLogger("eebench.store").info("a note")
logging.getLogger("eebench.summary").warning("a warning")
logging.getLogger("eebench.summary").debug("a debug line")
logging.getLogger("robosuite_logs").warning("No private macro file found!")
logging.getLogger("somelib").warning("a third-party warning")
logging.getLogger("somelib").info("a third-party info")
logging.warning("root-logged, as lerobot logs")
"""


def _emit(verbosity: str) -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", EMIT, verbosity], capture_output=True, text=True, env=cli_env(), timeout=60
    )
    assert out.returncode == 0 and out.stdout == "", out.stderr
    return out.stderr.splitlines()


def test_the_cli_shows_notes_and_filters_noise_by_logger():
    assert _emit("normal") == ["eebench: note: a note", "eebench: warning: a warning",
                               "WARNING:somelib:a third-party warning", "WARNING:root:root-logged, as lerobot logs"]
    assert _emit("quiet") == ["eebench: warning: a warning", "WARNING:somelib:a third-party warning",
                              "WARNING:root:root-logged, as lerobot logs"]
    verbose = _emit("verbose")
    assert (
        "eebench: debug: a debug line" in verbose and "WARNING:robosuite_logs:No private macro file found!" in verbose
    )
    assert "INFO:somelib:a third-party info" in verbose


def test_quiet_drops_a_packages_records_and_keeps_eebenchs(caplog):
    import logging

    from eebench.logs import quiet

    with caplog.at_level(logging.INFO), quiet(("lerobot",)):
        logging.getLogger("lerobot.policies").warning("lerobot noise")
        logging.getLogger("lerobot.policies").error("a lerobot error")
        logging.getLogger("eebench.x").warning("ours")
    assert [r.getMessage() for r in caplog.records] == ["a lerobot error", "ours"]
    assert logging.getLogger("lerobot.policies").getEffectiveLevel() <= logging.WARNING  # restored


def test_a_library_note_reaches_stderr_through_the_cli(tmp_path):
    store = tmp_path / "v1.sqlite"
    shutil.copyfile(V1, store)
    args = ["results", "runs", "--results", str(store)]
    shown = subprocess.run([*CLI, *args], capture_output=True, text=True, env=cli_env(), cwd=ROOT, timeout=120)
    assert shown.returncode == 0, shown.stderr
    assert "eebench: note: " in shown.stderr and "read through a migrated copy in memory" in shown.stderr
    hidden = subprocess.run([*CLI, "-q", *args], capture_output=True, text=True, env=cli_env(), cwd=ROOT, timeout=120)
    assert hidden.returncode == 0 and "migrated copy" not in hidden.stderr


def test_the_library_never_disables_logging_globally():
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "eebench").rglob("*.py")
                 if "logging.disable(" in p.read_text() or "logging.basicConfig(" in p.read_text()]
    assert offenders == []
