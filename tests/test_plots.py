"""Pareto and heatmap figures from a populated store: files written, not blank."""

from __future__ import annotations

import numpy as np
import pytest
from storedata import populate

from eebench.errors import EEBenchError
from eebench.plots.heatmap import heatmap_matrix, heatmap_plot
from eebench.plots.pareto import pareto_plot
from eebench.store import ResultsStore
from eebench.summary import cost_table, load_scope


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
        rows, columns, spans, rates, best = heatmap_matrix(scope, cost_table(store, scope))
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


# ---- content: what a reader of a paper needs ----------------------------------------------------


def _font_sizes(fig):
    from eebench.plots.style import text_artists

    fig.canvas.draw()
    return [t.get_fontsize() for t in text_artists(fig)]


def test_heatmap_content(small_store):
    from eebench.plots.heatmap import heatmap_figure
    from eebench.plots.style import MIN_FONT_PT, close

    with ResultsStore.open(small_store, create=False) as store:
        fig, (rows, columns, spans, rates, best), scope = heatmap_figure(store, "metaworld")
    try:
        fig.canvas.draw()
        ax = fig.axes[0]
        assert ax.images and ax.images[0].colorbar is not None  # a colorbar for the scale
        assert ax.images[0].colorbar.ax.get_ylabel() == "success rate (%)"
        assert ax.get_xlabel() == "task" and ax.get_ylabel() == "budget (V, A, D)"
        assert min(_font_sizes(fig)) >= MIN_FONT_PT
        title = ax.title
        assert title.get_text().startswith("smolvla-metaworld on metaworld") and "/" not in title.get_text()
        # the numbers in the cells are the table's rates
        from matplotlib.text import Annotation

        cells = {(round(t.get_position()[1]), round(t.get_position()[0])): t.get_text()
                 for t in ax.texts if not isinstance(t, Annotation)}
        for i in range(len(rows)):
            for j in range(len(columns)):
                assert cells[(i, j)] == f"{rates[i, j] * 100:.0f}"
        # group names above the cells, none overprinting the title or each other
        renderer = fig.canvas.get_renderer()
        groups = [t for t in ax.texts if t.get_text() in {s[0] for s in spans}]
        assert sorted(t.get_text() for t in groups) == sorted(s[0] for s in spans)
        title_box = title.get_window_extent(renderer)
        boxes = [t.get_window_extent(renderer) for t in groups]
        assert not any(b.overlaps(title_box) for b in boxes)
        assert not any(a.overlaps(b) for k, a in enumerate(boxes) for b in boxes[k + 1:])
    finally:
        close(fig)


def assert_no_empty_canvas(png, max_blank=0.2):
    """No wide white band: few image rows or columns are entirely background."""
    import matplotlib.image as mpimg

    white = (mpimg.imread(png)[..., :3] > 0.98).all(axis=-1)
    assert white.all(axis=1).mean() < max_blank and white.all(axis=0).mean() < max_blank


@pytest.mark.parametrize("n_tasks", [3, 8])
def test_figures_no_empty_canvas(tmp_path, n_tasks):
    path = populate(tmp_path / "s.sqlite", n_tasks=n_tasks, episodes=3)
    with ResultsStore.open(path, create=False) as store:
        heat = heatmap_plot(store, "metaworld", out_dir=tmp_path, formats=("png",))
        pareto = pareto_plot(store, "metaworld", out_dir=tmp_path, formats=("png",))
    assert_no_empty_canvas(heat[0])
    assert_no_empty_canvas(pareto[0])


def test_heatmap_title_names_checkpoint_not_path():
    from eebench.plots.heatmap import heatmap_title

    title = heatmap_title("/r/testbed/full/train/checkpoints/003000/pretrained_model", "metaworld")
    assert title.startswith("train step 3000 on metaworld")


def test_pareto_content(small_store):
    from matplotlib.lines import Line2D

    from eebench.plots.pareto import Z_CURVE, Z_FRONTIER, pareto_figure, pareto_front
    from eebench.plots.style import MIN_FONT_PT, close

    with ResultsStore.open(small_store, create=False) as store:
        fig, table, metrics, scope = pareto_figure(store, "metaworld", metric="both")
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        assert metrics == ["latency", "flops"]
        lat_ax, flops_ax = fig.axes[:2]
        assert lat_ax.get_xlabel() == "CPU latency per action chunk (ms)"  # the profiles' device
        assert flops_ax.get_xlabel() == "GFLOPs per action chunk"
        assert min(_font_sizes(fig)) >= MIN_FONT_PT
        assert "exits exits" not in fig._suptitle.get_text()
        legend = fig.legends[0]
        legend_box = legend.get_window_extent(renderer)
        for ax, col in ((lat_ax, "latency_ms"), (flops_ax, "gflops")):
            assert not legend_box.overlaps(ax.get_window_extent(renderer))  # legend off the data
            frontier = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
            assert len(frontier) == 1 and frontier[0].get_zorder() > Z_CURVE
            assert all(ln.get_zorder() < Z_FRONTIER for ln in ax.get_lines() if ln.get_linestyle() == "-")
            front = table.loc[pareto_front(table, col)]
            np.testing.assert_allclose(frontier[0].get_xdata(), front[col])
            np.testing.assert_allclose(frontier[0].get_ydata(), front["rate"] * 100)
            # each axis curve plots the table's values (its points plus the full policy)
            for axis, name in (("V", "V (VLM exit)"), ("A", "A (expert exit)"), ("D", "D (denoising steps)")):
                data_lines = [
                    ln for ln in ax.get_lines() if isinstance(ln, Line2D) and ln.get_color() == lines_color(axis)
                ]
                pts = table[table["axis"].isin([axis, "full"])].sort_values(col)
                assert any(np.allclose(ln.get_xdata(), pts[col]) and np.allclose(ln.get_ydata(), pts["rate"] * 100)
                           for ln in data_lines), name
            # labels: one per non-full budget, no two overlapping
            labels = [t for t in ax.texts]
            assert sorted(t.get_text() for t in labels) == sorted(table[table["axis"] != "full"]["label"])
            boxes = [t.get_window_extent(renderer) for t in labels]
            assert not any(a.overlaps(b) for k, a in enumerate(boxes) for b in boxes[k + 1:])
            # y range fitted to the intervals, not fixed at 0-100
            low, high = ax.get_ylim()
            assert low <= table["ci_low"].min() * 100 and high >= table["ci_high"].max() * 100
            assert (low, high) != (-3, 103) and high - low <= 100
    finally:
        close(fig)


def lines_color(axis):
    from eebench.plots.style import AXIS_STYLE

    return AXIS_STYLE[axis][0]


def test_pareto_with_a_budget_that_never_succeeds(tmp_path):
    """0/n and n/n rates sit exactly on their Wilson bounds: error bars are never negative."""
    from analysis_data import FULL, make_store

    cells = [((16, 16, 10), "exits"), ((4, 16, 10), "exits"), ((16, 16, 1), "exits")]
    path = make_store(tmp_path / "s.sqlite", cells, profiles=cells,
                      wins=lambda ti, b, mode, seed: b == FULL)  # full always wins, every other budget never
    with ResultsStore.open(path, create=False) as store:
        paths = pareto_plot(store, "metaworld", metric="flops", out_dir=tmp_path / "plots")
    assert paths and paths[0].stat().st_size > 0
