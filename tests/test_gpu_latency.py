"""benchmarks/gpu_latency.py on CPU at the tiny size: the GPU script's own code path (eager and
torch.compile, a cast to bf16), so it cannot rot where no GPU is at hand. One dtype, two timed
calls per row, and budgets with few denoising steps: each torch.compile traces the whole policy,
every step unrolled, which is most of this test's time."""

from __future__ import annotations

import json
import subprocess

from helpers import CLI, ROOT, cli_env


def test_gpu_latency_runs_on_cpu_at_the_tiny_size(tmp_path):
    out = subprocess.run(
        [CLI[0], "benchmarks/gpu_latency.py", "--device", "cpu", "--policies", "smolvla-tiny", "--dtypes", "bfloat16",
         "--budgets", "8,8,2;4,6,1",
         "--repeats", "2", "--warmup", "0", "--compile-backend", "eager", "--out", str(tmp_path)],
        capture_output=True, text=True, env=cli_env(), cwd=ROOT, timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads((tmp_path / "gpu_latency.json").read_text())
    rows = doc["rows"]
    assert {(r["vad"], r["dtype"], r["compiled"]) for r in rows} == {
        (v, d, c) for v in ("8,8,2", "4,6,1") for d in ("bfloat16",) for c in (False, True)}
    for r in rows:
        lat = r["latency_ms"]
        assert 0 < lat["p10"] <= lat["median"] <= lat["p90"] and len(r["samples_ms"]) == 2
        assert r["max_abs_diff_vs_eager"] < 0.05  # the same computation traced (bf16 rounding at most)
        assert (r["compile_s"] is not None) == r["compiled"]
    assert doc["meta"]["device_name"].startswith("CPU")
    table = (tmp_path / "gpu_latency.md").read_text()
    assert "| smolvla-tiny | (4,6,1) / (8,8,2) |" in table and "bf16 compiled ms" in table
