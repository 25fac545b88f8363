"""Pareto and heatmap figures from a populated store: files written, not blank."""

from __future__ import annotations

import numpy as np
import pytest

from eebench.errors import EEBenchError
from eebench.plots.heatmap import heatmap_matrix, heatmap_plot
from eebench.plots.pareto import pareto_plot
from eebench.store import ResultsStore
from eebench.summary import cost_table, load_scope
from storedata import populate


def assert_not_blank(png, min_bytes=20_000):
    import matplotlib.image as mpimg

    assert png.stat().st_size > min_bytes
    pixels = mpimg.imread(png)[..., :3]
    assert pixels.std() > 0.05  # a blank or single-colour canvas has ~0 variance
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50


@pytest.mark.parametrize("metric", ["both", "latency", "flops"])
def test_pareto_files(small_store, tmp_path, metric):
    with ResultsStore.open(small_store, create=False) as store:
        formats = ("png", "pdf") if metric == "both" else ("png",)
        paths = pareto_plot(store, "metaworld", metric=metric, out_dir=tmp_path / "plots", formats=formats)
    assert [p.suffix[1:] for p in paths] == list(formats)
    assert all(p.parent == tmp_path / "plots" for p in paths)
    assert_not_blank(paths[0])
    if metric == "both":
        assert paths[1].read_bytes().startswith(b"%PDF")


def test_pareto_without_profiles(tmp_path):
    store = ResultsStore.open(populate(tmp_path / "s.sqlite", n_tasks=3, profile=False), create=False)
    with pytest.raises(EEBenchError, match="no flops"):
        pareto_plot(store, "metaworld", metric="flops", out_dir=tmp_path)
    # latency falls back to the episodes' per-chunk latency; "both" draws what it has
    paths = pareto_plot(store, "metaworld", metric="both", out_dir=tmp_path, formats=("png",))
    assert paths[0].name.endswith("_latency.png")
    assert_not_blank(paths[0])


def test_heatmap_fifty_tasks(tmp_path):
    path = populate(tmp_path / "mt50.sqlite", episodes=3)
    with ResultsStore.open(path, create=False) as store:
        scope = load_scope(store, "metaworld")
        rows, columns, spans, rates, best = heatmap_matrix(scope, cost_table(store, scope.policy, scope.exits_id))
        paths = heatmap_plot(store, "metaworld", out_dir=tmp_path / "plots", formats=("png",))
    assert rows[0] == (16, 16, 10) and len(rows) == 8
    assert len(columns) == 50 and rates.shape == (8, 50) and not np.isnan(rates).any()
    assert [s[0] for s in spans] == ["easy", "medium", "hard", "very_hard"]
    assert [s[2] - s[1] + 1 for s in spans] == [28, 11, 6, 5]
    assert set(best) == set(columns)
    for task, b in best.items():  # the boxed budget is a maximum of its column
        assert rates[rows.index(b), columns.index(task)] == rates[:, columns.index(task)].max()
    import matplotlib.image as mpimg

    assert_not_blank(paths[0])
    height, width = mpimg.imread(paths[0]).shape[:2]
    assert width > 2.5 * height  # the figure widens with 50 columns
