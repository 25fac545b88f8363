"""Commands on a full file system: one line saying what could not be written and how much room
there is, exit 2, nothing partial left behind, and a store on a full disk never called damaged.

The disk is real: a 4 MiB tmpfs mounted in the test's folder and filled to the last KiBs (the
tests are skipped where mounting is not permitted, e.g. outside a root container).
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
from contextlib import closing
from pathlib import Path

import pytest
from helpers import invoke
from storedata import populate


class FullDisk:
    """A small tmpfs at ``root``; :meth:`fill` leaves ``leave_kib`` KiB free."""

    def __init__(self, root: Path):
        self.root = root
        self.filler = root / "filler"

    def fill(self, leave_kib: int = 0) -> None:
        with open(self.filler, "ab", buffering=0) as f:  # unbuffered: nothing left to flush when it is full
            try:
                while True:
                    f.write(b"\0" * 4096)
            except OSError:
                pass
        if leave_kib:
            os.truncate(self.filler, max(0, self.filler.stat().st_size - leave_kib * 1024))

    def contents(self) -> list[str]:
        """Everything on the disk but the filler (hidden partial files included)."""
        return sorted(str(p.relative_to(self.root)) for p in self.root.rglob("*") if p != self.filler)


@pytest.fixture
def disk(tmp_path):
    root = tmp_path / "disk"
    root.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(root)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        pytest.skip(f"a full file system needs a tmpfs mount here: {mounted.stderr.strip()}")
    try:
        yield FullDisk(root)
    finally:
        subprocess.run(["umount", "-l", str(root)], capture_output=True)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return populate(tmp_path_factory.mktemp("store") / "small.sqlite", n_tasks=4, episodes=4, profile=False)


def refused(res, *words: str, progress: bool = False) -> str:
    """The command's one line (``progress``: the last, after the progress lines it printed as it ran)."""
    lines = [line for line in res.stderr.splitlines() if line.strip()][-1 if progress else 0:]
    assert res.returncode == 2 and len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith("eebench: error: ") and all(w in lines[0] for w in words), lines[0]
    assert "damaged" not in lines[0]
    return lines[0]


@pytest.mark.parametrize("name", ["out.csv", "out.parquet", "out.json"])
def test_export_to_a_full_disk_writes_nothing(disk, store, name):
    disk.fill(leave_kib=8)
    line = refused(invoke("results", "export", disk.root / name, "--results", store), str(disk.root / name),
                   "the disk is full", "needed")
    assert "free" in line and disk.contents() == []


def test_lerobot_eval_export_and_report_to_a_full_disk_leave_no_folder(disk, store):
    disk.fill(leave_kib=8)
    refused(invoke("results", "export", "--format", "lerobot-eval", "-o", disk.root / "le", "--results", store),
            "lerobot-eval files", "the disk is full")
    refused(invoke("report", "metaworld", "-o", disk.root / "report" / "deeper", "--results", store),
            "the report", "the disk is full")
    assert disk.contents() == []


def test_merge_and_import_to_a_new_store_on_a_full_disk(disk, store, tmp_path):
    disk.fill()
    refused(invoke("results", "merge", store, "--out", disk.root / "all.sqlite"), "cannot create results store",
            "the disk is full", "--out")
    doc = tmp_path / "libero_aggregate.json"
    doc.write_text(json.dumps(_vla_eval_doc(2)))
    refused(invoke("results", "import", doc, "--format", "vla-eval", "-p", "m", "--vad", "16,16,10",
                   "--results", disk.root / "new.sqlite"), "cannot create results store", "the disk is full")
    assert disk.contents() == []


def test_a_store_on_a_full_disk_is_full_not_damaged(disk, store, tmp_path):
    """Reading a WAL store makes its -shm file; writing grows the -wal: both refused by a full disk."""
    on_disk = disk.root / "small.sqlite"
    on_disk.write_bytes(store.read_bytes())
    doc = tmp_path / "libero_aggregate.json"
    doc.write_text(json.dumps(_vla_eval_doc(4000)))
    disk.fill(leave_kib=64)
    refused(invoke("results", "import", doc, "--format", "vla-eval", "-p", "m", "--vad", "16,16,10",
                   "--results", on_disk), f"results store {on_disk}", "the disk is full", "intact")
    with closing(sqlite3.connect(f"{on_disk.as_uri()}?mode=ro", uri=True)) as conn:
        assert conn.execute("SELECT COUNT(*) FROM runs WHERE kind = 'import'").fetchone()[0] == 0
    disk.filler.unlink()
    for p in disk.root.glob("small.sqlite-*"):  # a reader on a full disk must make its -shm anew
        p.unlink()
    disk.fill()
    refused(invoke("results", "summary", "metaworld", "--results", on_disk), f"cannot read results store {on_disk}",
            "the disk is full")
    refused(invoke("results", "merge", on_disk, "--out", tmp_path / "all.sqlite"),
            f"cannot read results store {on_disk}", "the disk is full")
    assert not (tmp_path / "all.sqlite").exists()


def test_distil_on_a_full_disk_says_what_is_kept(disk, tiny_dataset):
    disk.fill(leave_kib=64)
    refused(invoke("distil", "--policy", "smolvla-tiny", "--dataset", tiny_dataset, "--out", disk.root / "run",
                   "--steps", "2", "--batch-size", "2", "--val-frames", "2", "--log-every", "1", "--save-every", "1",
                   "--results", disk.root.parent / "d.sqlite"),
            f"cannot write the distillation run {disk.root / 'run'}", "the disk is full", "run the same command again",
            progress=True)


def _vla_eval_doc(episodes: int) -> dict:
    return {"benchmark": "libero_spatial", "harness_version": "0.8.0",
            "config": {"benchmark": "vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark", "max_steps": 5},
            "tasks": [{"task": "t0", "episodes": [
                {"episode_id": i, "metrics": {"success": i % 2 == 0}, "steps": 5, "suite": "libero_spatial",
                 "task_id": 0} for i in range(episodes)]}]}


def test_profile_with_its_home_on_a_full_disk(disk, tmp_path):
    """EEBENCH_HOME (built presets, the FLOP cache) on a full disk: a write no command catches itself
    still ends in one line naming the file."""
    disk.fill()
    res = invoke("profile", "--policy", "smolvla-tiny", "--device", "meta", "--vad", "8,8,10", "--results",
                 tmp_path / "p.sqlite", env={"EEBENCH_HOME": str(disk.root / "home")})
    refused(res, f"cannot write under EEBENCH_HOME {disk.root / 'home'}", "the disk is full", "set EEBENCH_HOME")


def test_eval_to_a_new_store_on_a_full_disk(disk):
    disk.fill()
    res = invoke("eval", "--policy", "smolvla-tiny", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "2",
                 "--render", "fast", "--image-size", "16", "--results", disk.root / "e.sqlite")
    refused(res, f"cannot create results store {disk.root / 'e.sqlite'}", "the disk is full", "nothing was written",
            progress=True)
    assert disk.contents() == []
