"""``eebench report``: one self-contained page and its markdown twin, rendered in headless Chromium."""

from __future__ import annotations

import io
import json
import re

import pytest
from analysis_data import FULL, make_store, write_async_episodes
from browser import chromium, render
from helpers import invoke

AXIS = [(8, 16, 10), (4, 16, 10), (16, 8, 10), (16, 4, 10)]
CELLS = [
    (FULL, "exits"),
    *((b, "exits") for b in AXIS),
    *((b, "truncate") for b in AXIS),
    ((8, 16, 10), "no-kv-synthesis"),
    ((4, 16, 10), "no-kv-synthesis"),
    ((16, 16, 5), "exits"),
    ((16, 16, 2), "exits"),
]
PROFILES = [(FULL, "exits"), *((b, "exits") for b in AXIS), ((16, 16, 5), "exits"), ((16, 16, 2), "exits"),
            ((8, 16, 10), "no-kv-synthesis"), ((4, 16, 10), "no-kv-synthesis")]
PARTS = ["summary", "heatmap", "pareto", "truncation", "ablation_kv", "compose", "best_held_out", "controllers",
         "realtime"]


def report(store, out, *extra):
    return invoke("report", "metaworld", "-o", out, "--repeats", "2", "--results", store, *extra)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    store = make_store(root / "r.sqlite", CELLS, PROFILES, episodes=6)
    from eebench.store import ResultsStore

    with ResultsStore.open(store) as s:
        write_async_episodes(s, [FULL, AXIS[0]])
    proc = report(store, root / "out")
    assert proc.returncode == 0, proc.stderr
    return root / "out", proc


def test_report_fills_every_part_with_command_runs_and_power(written):
    out, proc = written
    assert "9 of 9 parts filled" in proc.stdout
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    for key in PARTS:
        assert (out / f"{key}.json").exists()
        assert f'id="{key}"' in page
    assert md.count("Command: `eebench ") == len(PARTS) and md.count("*Power*: ") == len(PARTS)
    assert md.count("Runs behind it:") == len(PARTS) and "| 1 | eval |" in md  # the run, its revision and date
    assert re.search(r"\| 1 \| eval \| \d{4}-\d\d-\d\d \d\d:\d\d:\d\d \| [0-9a-f-]+ \|", md)
    assert "detects" in md and "pp at 80% power" in md
    # the markdown twin's figures lie beside it; the page embeds them and loads nothing else
    for name in re.findall(r"\]\(figures/([^)]+)\)", md):
        assert (out / "figures" / name).stat().st_size > 5_000
    sources = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert sources and all(s.startswith("data:") for s in sources)
    assert "<script" not in page
    doc = json.loads((out / "best_held_out.json").read_text())
    assert doc["held_out"]["scheme"]["repeats"] == 2 and doc["held_out"]["vs_full"]["detectable"] > 0
    summary = json.loads((out / "summary.json").read_text())
    assert {r["vs"] for r in summary["rows"]} == {"(16,16,10)"}


def test_report_renders_in_headless_chromium(written):
    from PIL import Image

    if chromium() is None:
        pytest.fail("headless Chromium is not installed: run `bash scripts/setup.sh` (installs Debian's chromium)")
    out, _ = written
    page = render(out / "report.html")
    assert page.errors == []
    n_img = (out / "report.html").read_text().count("<img ")
    assert n_img == 5 and len(page.images) == n_img  # heatmap, Pareto, truncation, controllers, realtime
    assert all(i["complete"] and i["width"] > 100 for i in page.images), page.images
    shot = Image.open(io.BytesIO(page.screenshot)).convert("L")
    low, high = shot.getextrema()
    assert shot.size[0] == 1280 and shot.size[1] > 2000 and high - low > 200
    histogram = shot.histogram()
    assert sum(histogram[:200]) > 0.02 * sum(histogram)  # ink: text, tables and figures, not a blank page


def test_a_part_the_store_cannot_fill_names_the_command(tmp_path):
    exits_only = [(FULL, "exits"), *((b, "exits") for b in AXIS)]
    store = make_store(tmp_path / "e.sqlite", exits_only, exits_only, episodes=4)
    proc = report(store, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    md = (tmp_path / "out" / "report.md").read_text()
    [truncation] = [s for s in md.split("\n## ") if s.startswith("Early exits against layer truncation")]
    assert "Not in the store yet" in truncation and "eebench eval" in truncation and "--mode truncate" in truncation
    [kv] = [s for s in md.split("\n## ") if s.startswith("KV-cache synthesis")]
    assert "Not in the store yet" in kv and "no-kv-synthesis" in kv and "eebench " in kv
    assert not (tmp_path / "out" / "truncation.json").exists() and (tmp_path / "out" / "summary.json").exists()
    assert "truncation: the store lacks" in proc.stdout


def test_compose_table_signs_the_joint_change_against_base():
    """A joint budget slower than base (CPU latencies move between profile runs) reads as +7.3%, not
    as a doubled minus; a cut reads as -11.7%."""
    from eebench.analysis.tables import compose_markdown

    def version(budget, latency, gflops):
        return {"budget": budget, "success": 0.77, "ci_low": 0.68, "ci_high": 0.84, "successes": 77, "n": 100,
                "latency_ms": latency, "gflops": gflops}

    doc = {"base": version([8, 8, 10], 106.89, 0.38), "joint": version([4, 8, 10], 114.68, 0.335),
           "delta_success_pp": 0.0, "latency_reduction_pct": -7.3, "gflops_reduction_pct": 11.7,
           "points": {"V": [4, 8, 10]}, "rule": "r", "rule_text": "t"}
    row = next(line for line in compose_markdown(doc).splitlines() if line.startswith("| joint vs base"))
    assert "| +7.3% | -11.7% |" in row and "--" not in row


def test_report_names_a_checkpoint_relative_to_the_working_directory(tmp_path, monkeypatch):
    """A policy stored by its absolute path reads, in the title, the scope and every command, as the
    path relative to the directory the report was written from (the repository), never the absolute one."""
    import analysis_data

    checkpoint = tmp_path / "results" / "train" / "pretrained_model"
    monkeypatch.setattr(analysis_data, "POLICY", str(checkpoint))
    monkeypatch.chdir(tmp_path)
    store = make_store(tmp_path / "r.sqlite", [(FULL, "exits"), *((b, "exits") for b in AXIS)], episodes=4)
    proc = report(store, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    md = (tmp_path / "out" / "report.md").read_text()
    assert str(tmp_path) not in md and str(tmp_path) not in (tmp_path / "out" / "report.html").read_text()
    assert md.startswith("# eebench report: results/train/pretrained_model (")
    assert "Command: `eebench results summary metaworld --policy results/train/pretrained_model " in md


def test_report_to_a_folder_nothing_can_be_written_under_fails_before_the_work(tmp_path, monkeypatch):
    import eebench.analysis.report as rp

    store = make_store(tmp_path / "r.sqlite", CELLS[:3], PROFILES[:3], episodes=2)
    monkeypatch.setattr(rp, "build_report", lambda *a, **k: pytest.fail("the report was built"))
    proc = report(store, "/proc/eebench-x")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "--out /proc/eebench-x" in lines[0] and "choose another --out" in lines[0]


def test_an_interrupted_report_leaves_no_folder(tmp_path, monkeypatch):
    """Ctrl-C once the figures are drawn: one line, exit 130, and neither -o nor its figures/ left."""
    import eebench.analysis.report as rp

    store = make_store(tmp_path / "r.sqlite", CELLS, PROFILES, episodes=2)
    real = rp.write_report

    def write_then_interrupt(report, out_dir, *args):
        real(report, out_dir, *args)
        assert (out_dir / "figures").is_dir()  # drawn, then Ctrl-C
        raise KeyboardInterrupt

    monkeypatch.setattr(rp, "write_report", write_then_interrupt)
    out = tmp_path / "out" / "report"
    proc = report(store, out)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines() == ["eebench: interrupted by SIGINT: nothing written (run the same "
                                                "command again)"]
    assert not (tmp_path / "out").exists() and not [p for p in tmp_path.iterdir() if "partial" in p.name]
