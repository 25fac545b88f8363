"""The docs site builds strictly: a broken link, a missing include or an unresolved API reference fails,
and the generated references cover the code (the CLI reference every command of the typer app)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))

import docs_hooks  # noqa: E402  (scripts/ is not a package)


def command_paths() -> list[str]:
    """Every command path of the typer app: ``eebench info`` ... ``eebench testbed build``."""
    import typer

    from eebench.cli import app

    root = typer.main.get_command(app)
    ctx = root.context_class(root, info_name="eebench")
    paths = []

    def walk(command, ctx):
        for name in getattr(command, "list_commands", lambda _: [])(ctx):
            sub = command.get_command(ctx, name)
            sub_ctx = sub.context_class(sub, info_name=name, parent=ctx)
            paths.append(sub_ctx.command_path)
            walk(sub, sub_ctx)

    walk(root, ctx)
    return paths


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, "mkdocs build --strict failed (install the docs extra: bash scripts/setup.sh):\n" \
        + proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def test_site_builds_strictly_with_every_page(site):
    for page in ["index.html", "profiling/index.html", "sweeps/index.html", "testbed/index.html",
                 "reference/cli/index.html", "reference/api/index.html", "changelog/index.html"]:
        assert (site / page).stat().st_size > 2_000, page


def test_cli_reference_lists_every_command(site):
    page = (site / "reference" / "cli" / "index.html").read_text()
    paths = command_paths()
    assert {"eebench results merge", "eebench testbed build", "eebench controllers calibrate"} <= set(paths)
    missing = [p for p in paths if f"<code>{p}</code>" not in page]
    assert missing == []


def test_api_reference_renders_the_docstrings(site):
    page = (site / "reference" / "api" / "index.html").read_text()
    for name in ["ExitedPolicy", "ResultsStore", "EEBenchError", "design_power", "SweepSpec"]:
        assert re.search(rf">\s*{name}\s*<", page), name


def test_generated_results_are_included_not_copied(site):
    page = (site / "testbed" / "index.html").read_text()
    report = (ROOT / "results/testbed/full/report/report.md").read_text()
    full_row = next(line for line in report.splitlines() if line.startswith("| Full (8,8,10) |"))
    assert full_row.split("|")[2].strip() in page  # the report's own success cell, included at build time
    assert (site / "results/testbed/full/report/figures").is_dir()


def test_an_include_of_a_missing_section_fails_the_build():
    from mkdocs.exceptions import PluginError

    with pytest.raises(PluginError, match="no section"):
        docs_hooks.include_section("results/testbed/full/report/report.md", "No such heading", "testbed.md")
    with pytest.raises(PluginError, match="does not exist"):
        docs_hooks.include_section("results/none.md", "x", "testbed.md")
