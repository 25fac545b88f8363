"""MkDocs hooks (``mkdocs.yml``: ``hooks``) that generate the pages which must not drift from the code.

* The CLI reference: the page holding ``<!-- eebench:cli-reference -->`` gets every command of the
  typer app, walked as the click command tree ``eebench --help`` prints (usage, help, options).
* The generated results: the committed ``results/`` markdown files and figures are added to the site as
  they are, so the docs link the files the commands wrote rather than copies of their numbers, and
  ``<!-- eebench:include results/FILE.md "Heading" -->`` inserts that heading's section of such a file.

A missing file, heading or command fails the build (``mkdocs build --strict`` runs in tests/test_docs.py).
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parent.parent
CLI_MARKER = "<!-- eebench:cli-reference -->"
INCLUDE = re.compile(r'<!-- eebench:include (\S+) "([^"]+)" -->')
RESULT_SUFFIXES = {".md", ".png"}


def committed_results() -> list[Path]:
    """The files git tracks under ``results/`` (every file there outside a git checkout): what a run
    left there locally is not part of the site."""
    import subprocess

    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", "results"], capture_output=True,
                             check=True).stdout.decode()
        return sorted(ROOT / name for name in out.split("\0") if name)
    except (OSError, subprocess.CalledProcessError):
        return sorted(p for p in (ROOT / "results").rglob("*") if p.is_file())


def on_files(files, config):
    """Add every committed result page and figure under ``results/`` at the same path in the site."""
    for path in committed_results():
        if path.suffix in RESULT_SUFFIXES and path.is_file():
            uri = path.relative_to(ROOT).as_posix()
            if files.get_file_from_path(uri) is None:
                files.append(File(uri, str(ROOT), config["site_dir"], config["use_directory_urls"]))
    return files


def on_page_markdown(markdown, page, config, files):
    if CLI_MARKER in markdown:
        markdown = markdown.replace(CLI_MARKER, cli_reference())
    return INCLUDE.sub(lambda m: include_section(m.group(1), m.group(2), page.file.src_uri), markdown)


def include_section(source: str, heading: str, page_uri: str) -> str:
    """The section of ``source`` (a path from the repository root) under ``## heading``, without the heading,
    its relative links rewritten for the page ``page_uri`` that includes it."""
    path = ROOT / source
    if not path.is_file():
        raise PluginError(f"{page_uri}: included file {source} does not exist")
    sections = re.split(r"(?m)^## ", path.read_text())
    found = [s for s in sections[1:] if s.splitlines()[0].strip() == heading]
    if not found:
        raise PluginError(f"{page_uri}: {source} has no section '## {heading}'")
    body = found[0].split("\n", 1)[1].strip()
    base, page_dir = posixpath.dirname(source), posixpath.dirname(page_uri)

    def relink(m: re.Match) -> str:
        target = m.group(2)
        if re.match(r"[a-z]+:|/|#", target):
            return m.group(0)
        return f"{m.group(1)}({posixpath.relpath(posixpath.join(base, target), page_dir or '.')})"

    return re.sub(r"(!?\[[^\]]*\])\(([^)\s]+)\)", relink, body)


def cli_reference() -> str:
    """Markdown for every command of ``eebench``, from the typer app itself."""
    import typer

    from eebench.cli import app

    root = typer.main.get_command(app)
    ctx = root.context_class(root, info_name="eebench")
    return "\n".join(_command_markdown(root, ctx, level=2))


def _command_markdown(command, ctx, level: int) -> list[str]:
    lines = [f"{'#' * level} `{ctx.command_path}`", "", _plain(command.help or ""), "", "```console",
             f"$ {ctx.command_path} {' '.join(command.collect_usage_pieces(ctx))}", "```", ""]
    records = [(p, p.get_help_record(ctx)) for p in command.get_params(ctx)]
    arguments = [(p, r or (p.human_readable_name, "")) for p, r in records if p.param_type_name == "argument"]
    if arguments:
        lines += ["**Arguments**:", ""]
        lines += [f"* `{name}`: {_plain(text)}" if text else f"* `{name}`" for _, (name, text) in arguments]
        lines.append("")
    options = [(p, r) for p, r in records if p.param_type_name == "option" and r]
    if options:
        lines += ["**Options**:", ""]
        lines += [f"* `{name}`: {_plain(text)}" if text else f"* `{name}`" for _, (name, text) in options]
        lines.append("")
    for name in getattr(command, "list_commands", lambda _: [])(ctx):
        sub = command.get_command(ctx, name)
        if sub is None:
            continue  # a hidden command (``controllers compare``, which ``controllers BENCH`` runs) is kept
        lines += _command_markdown(sub, sub.context_class(sub, info_name=name, parent=ctx), level + 1)
    return lines


def _plain(text: str) -> str:
    """Rich markup off, one paragraph per blank line kept."""
    return re.sub(r"\[/?(?:bold|italic|dim|red|green|yellow|blue|cyan|magenta)\]", "", text).strip()
