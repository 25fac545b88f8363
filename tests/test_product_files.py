"""The product's files speak of the product: results name no machine's paths, the README's commands
parse, and no file tells the history of how it was built (that is git log's and CHANGELOG.md's job)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# an absolute path of the machine that wrote a file: a home, a scratch or a work folder
MACHINE_PATH = re.compile(rb"(?<![\w.~-])/(?:work|root|home|tmp|Users|mnt|private|var/folders|scratch|data)/")


def tracked(*folders: str) -> list[Path]:
    """Files git tracks under ``folders`` (every file there when this is not a git checkout)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z", *folders], capture_output=True,
                             check=True).stdout
        return [ROOT / name for name in out.decode().split("\0") if name]
    except (OSError, subprocess.CalledProcessError):
        return [p for folder in folders for p in (ROOT / folder).rglob("*") if p.is_file()]


def test_no_committed_result_names_an_absolute_machine_path():
    files = tracked("results")
    assert files, "no committed results found"
    offenders = [f"{p.relative_to(ROOT)}: {m.group().decode()!r}" for p in files
                 for m in [MACHINE_PATH.search(p.read_bytes())] if m]
    assert offenders == [], "absolute paths in results (write them relative to the repository): " + str(offenders)


def test_machine_path_pattern_catches_paths_and_spares_relative_ones():
    assert MACHINE_PATH.search(b"--policy /work/clone13/results/x") and MACHINE_PATH.search(b'"out": "/tmp/et1"')
    assert not MACHINE_PATH.search(b"results/testbed/full/train and ~/.cache/eebench and docs/work/x")


# ---- history wording -----------------------------------------------------------------------------

# The product files: what a user or maintainer reads. CHANGELOG.md is the one place for history.
PRODUCT = ("README.md", "docs", "eebench", "tests", "benchmarks", "results", "scripts", "mkdocs.yml")
TEXT_SUFFIXES = {".md", ".py", ".toml", ".yml", ".yaml", ".txt", ".sh", ".json", ""}
# other projects' trackers may be cited (why a workaround exists); this project's may not
UPSTREAM = {"lerobot", "torch", "pytorch", "typer", "click", "mujoco", "metaworld", "robosuite", "ray", "transformers",
            "vla-eval", "libero"}
HEX = r"(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}"
HISTORY = {
    "a numbered work period": re.compile(r"(?i)\b(?:sessions?|work periods?)[ -]\d+"),
    "an issue number": re.compile(r"(?i)(?:(?P<project>[\w-]+) )?\b(?:issues?|tickets?|PR|pull requests?) ?#?\d+"),
    "a bare #number reference": re.compile(
        r"(?:(?P<project>[\w-]+) (?:issues? |PRs? |pull requests? )?)?"
        r"(?<![\w&#/\"'-])#\d{1,5}(?![\w;-])(?=[\s).,:]|$)"),
    # a hash cited in prose ("at commit abc1234", "at `abc1234`"); a provenance field `commit: abc1234`,
    # a table cell of a generated file and the ids eebench stores (sha256:..., exits:...) are not prose
    "a commit hash in prose": re.compile(rf"(?i)\b(?:commits?|at|revisions?|clone|checkout)\s+`?{HEX}`?(?![\w-])"),
    "a backticked commit hash": re.compile(rf"(?<![:@])`{HEX}`"),
    "a before/after comparison with earlier builds": re.compile(
        r"(?i)before/after|(?<=\w )\((?:before|after)\)|\bthe before\b|\bearlier builds?\b"
        r"|\bprevious (?:code|build)s?\b|\b(?:last|previous) session\b"),
}


def history_wording(text: str) -> list[str]:
    """``kind: excerpt`` for each history phrase in ``text``.

    >>> history_wording("measured in session 12 at commit `beb1d8d`")[:2]
    ['a numbered work period: session 12', 'a commit hash in prose: commit `beb1d8d`']
    """
    found = []
    for kind, pattern in HISTORY.items():
        found += [f"{kind}: {m.group().strip()}" for m in pattern.finditer(text)
                  if (m.groupdict().get("project") or "").lower() not in UPSTREAM]
    return found


def test_history_patterns_catch_history_and_spare_provenance():
    assert history_wording("Session 11's checkpoint scored 78%") and history_wording("sessions 5, 6 and 8")
    assert history_wording("see #34") and history_wording("(issue 11 item 8)")
    assert history_wording("a clean build at `f9eb448` on a new clone") and history_wording("commits f8ee908 and")
    assert history_wording("the before of the one cut made") and history_wording("before/after ratios")
    assert history_wording("| 2 | eval | 2026-12-18 | `beb1d8d85f` |")  # backticked: prose style
    spared = [
        "lerobot issue #4392, fixed in 0.7.1",  # upstream tracker
        "| 2 | eval | 2026-12-18 19:12:00 | beb1d8d85f | sha256:8a07d68ffba3298c | 8d1aea824d | 0.1.0 |",
        "    commit: dcf2f38",  # a provenance field
        "seeded `--seed + session` per session", "color: #333; margin", "exits:8d1aea824d9c03c2",
        "run once before lerobot-train starts", "a client session",
    ]
    assert [t for t in spared if history_wording(t)] == []


def test_product_files_tell_no_history():
    offenders = []
    for path in tracked(*PRODUCT):
        if path.suffix not in TEXT_SUFFIXES or path.name == "durations.json":
            continue
        text = path.read_text(errors="replace")
        if path == Path(__file__):  # this file's own examples of what it catches
            text = text.split("# ---- history wording", 1)[0]
        offenders += [f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, text.find(hit.split(': ', 1)[1])) + 1}: "
                      f"{hit}" for hit in history_wording(text)]
    assert offenders == [], "history belongs in git log and CHANGELOG.md:\n" + "\n".join(offenders)


# ---- the README's commands -----------------------------------------------------------------------

def readme_commands() -> list[list[str]]:
    """Every ``eebench ...`` command of README.md: the lines of its code blocks and its inline code."""
    import shlex

    text = (ROOT / "README.md").read_text()
    lines = []
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
        lines += block.replace("\\\n", " ").splitlines()
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    lines += re.findall(r"`([^`]+)`", prose)
    commands = []
    for line in lines:
        words = shlex.split(line.rstrip(" &"), comments=True)
        if words and words[0] in ("eebench", ".venv/bin/eebench"):
            commands.append(words[1:])
    return commands


def test_readme_names_every_command_of_the_app():
    from test_docs import command_paths

    named = {" ".join(["eebench", *c[:2]]) for c in readme_commands()} | {
        " ".join(["eebench", *c[:1]]) for c in readme_commands()}
    missing = [p for p in command_paths() if p not in named and not p.endswith("controllers compare")]
    assert missing == []


def test_every_readme_command_parses():
    """Each command runs through the real CLI with ``--help`` appended: an unknown command or option
    fails it (the help itself is printed before anything is loaded or run)."""
    from helpers import invoke

    commands = readme_commands()
    assert len(commands) >= 25
    failed = []
    for words in commands:
        proc = invoke(*words, "--help")
        if proc.returncode != 0 or "Usage" not in proc.stdout:
            failed.append(f"eebench {' '.join(words)}: {proc.returncode} {proc.stderr.strip()[-300:]}")
    assert failed == []


def test_readme_set_up_and_test_commands_are_what_ci_runs():
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    ci = [line for line in lines if line and not line.startswith(("#", "set ", "cd "))]
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    assert ci == ["bash scripts/setup.sh", ".venv/bin/python -m pytest -x -q"]
    assert [b.strip() for b in blocks[:2]] == ci


def test_readme_links_resolve():
    """Every relative link and image of README.md names a file or folder of the repository."""
    text = (ROOT / "README.md").read_text()
    targets = [t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text) if not re.match(r"[a-z]+:", t)]
    assert targets and [t for t in targets if t and not (ROOT / t).exists()] == []
