"""benchmarks/gpu_latency.py on CPU at the tiny size: the GPU script's own code path (eager and
torch.compile, a cast to bf16), so it cannot rot where no GPU is at hand. One dtype, one budget,
two timed calls per row: tracing the whole policy for torch.compile is most of this test's time
(about a minute of CPU), so it traces once."""

from __future__ import annotations

import json
import subprocess

import pytest
from helpers import CLI, ROOT, cli_env


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 2 shared cores can be 10x slower than idle
def test_gpu_latency_runs_on_cpu_at_the_tiny_size(tmp_path):
    out = subprocess.run(
        [CLI[0], "benchmarks/gpu_latency.py", "--device", "cpu", "--policies", "smolvla-tiny", "--dtypes", "bfloat16",
         "--budgets", "4,6,1",
         "--repeats", "2", "--warmup", "0", "--compile-backend", "eager", "--out", str(tmp_path)],
        capture_output=True, text=True, env=cli_env(), cwd=ROOT, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads((tmp_path / "gpu_latency.json").read_text())
    rows = doc["rows"]
    assert {(r["vad"], r["dtype"], r["compiled"]) for r in rows} == {
        (v, d, c) for v in ("4,6,1",) for d in ("bfloat16",) for c in (False, True)}
    for r in rows:
        lat = r["latency_ms"]
        assert 0 < lat["p10"] <= lat["median"] <= lat["p90"] and len(r["samples_ms"]) == 2
        assert r["max_abs_diff_vs_eager"] < 0.05  # the same computation traced (bf16 rounding at most)
        assert (r["compile_s"] is not None) == r["compiled"]
    assert doc["meta"]["device_name"].startswith("CPU")
    table = (tmp_path / "gpu_latency.md").read_text()
    assert "| smolvla-tiny | (4,6,1) |" in table and "bf16 compiled ms" in table


def test_the_table_has_a_row_per_budget_and_joint_over_base_ratios():
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from gpu_latency import table

    def row(vad, dtype, compiled, ms):
        return {"policy": "smolvla-libero", "vad": vad, "dtype": dtype, "compiled": compiled,
                "latency_ms": {"median": ms, "p10": ms, "p90": ms}}

    rows = [
        row(v, d, c, ms * (2 if c else 1) * (0.5 if d == "bfloat16" else 1))
        for v, ms in (("32,32,10", 800.0), ("16,24,3", 200.0))
        for d in ("float32", "bfloat16")
        for c in (False, True)
    ]
    lines = table(rows)
    assert lines[0] == "| policy | (V,A,D) | fp32 ms | fp32 compiled ms | bf16 ms | bf16 compiled ms | paper ms |"
    assert lines[2] == "| smolvla-libero | (32,32,10) | 800.00 | 1600.00 | 400.00 | 800.00 | 798 |"
    assert lines[4] == "| smolvla-libero | (16,24,3) / (32,32,10) | 0.250 | 0.250 | 0.250 | 0.250 | 0.199 |"
