"""Figures: depth colouring, sparse overlays, panels, atomic PNG saving."""

from __future__ import annotations

import cv2
import matplotlib
import numpy as np
import pytest
from matplotlib.figure import Figure

from selfdeco_lite import viz


def _depth() -> np.ndarray:
    d = np.tile(np.linspace(1.0, 10.0, 20), (8, 1))
    d[0, 0] = 0.0
    return d


def test_depth_range_ignores_invalid_pixels():
    a = np.array([[0.0, 2.0], [3.0, 4.0]])
    b = np.array([[10.0, 0.0]])
    lo, hi = viz.depth_range(a, b, percentile=100)
    assert (lo, hi) == (2.0, 10.0)
    assert viz.depth_range(np.zeros((2, 2))) == (0.0, 1.0)


def test_colorize_depth_near_blue_far_red_invalid_grey():
    rgb = viz.colorize_depth(_depth(), vmin=1.0, vmax=10.0)
    assert rgb.shape == (8, 20, 3) and rgb.min() >= 0 and rgb.max() <= 1
    np.testing.assert_array_equal(rgb[0, 0], viz.INVALID_GREY)
    near, far = rgb[1, 0], rgb[1, -1]
    assert near[2] > near[0] and far[0] > far[2]  # turbo: blue end near, red end far
    np.testing.assert_allclose(far, matplotlib.colormaps["turbo"](1.0)[:3])


def test_colorize_depth_clips_to_range_and_rejects_bad_shape():
    d = np.array([[0.5, 1.0, 10.0, 50.0]])
    rgb = viz.colorize_depth(d, vmin=1.0, vmax=10.0)
    np.testing.assert_allclose(rgb[0, 0], rgb[0, 1])
    np.testing.assert_allclose(rgb[0, 2], rgb[0, 3])
    with pytest.raises(ValueError, match=r"depth: expected \(H, W\), got \(2, 2, 3\)"):
        viz.colorize_depth(np.ones((2, 2, 3)))


def test_overlay_sparse_colours_only_the_points():
    rgb = np.full((6, 7, 3), 200, np.uint8)
    sparse = np.zeros((6, 7))
    sparse[2, 3], sparse[4, 5] = 2.0, 8.0
    out = viz.overlay_sparse(rgb, sparse, vmin=1.0, vmax=10.0)
    assert out.shape == (6, 7, 3)
    col = viz.colorize_depth(sparse, 1.0, 10.0)
    np.testing.assert_allclose(out[2, 3], col[2, 3])
    np.testing.assert_allclose(out[4, 5], col[4, 5])
    np.testing.assert_allclose(out[0, 0], [200 / 255 * 0.6] * 3)  # dimmed background


def test_overlay_sparse_radius_keeps_the_nearest_depth_and_nothing_else():
    rgb = np.full((9, 9, 3), 100, np.uint8)
    sparse = np.zeros((9, 9))
    sparse[4, 3], sparse[4, 5] = 9.0, 2.0  # both grow onto (4, 4)
    out = viz.overlay_sparse(rgb, sparse, vmin=1.0, vmax=10.0, radius=1)
    col = lambda d: viz.colorize_depth(np.array([[d]]), 1.0, 10.0)[0, 0]  # noqa: E731
    np.testing.assert_allclose(out[4, 4], col(2.0))
    np.testing.assert_allclose(out[3:6, 2], np.tile(col(9.0), (3, 1)))
    np.testing.assert_allclose(out[3:6, 6], np.tile(col(2.0), (3, 1)))
    painted = np.zeros((9, 9), bool)
    painted[3:6, 2:7] = True  # two 3x3 squares sharing column 4
    background = np.full(3, 100 / 255 * 0.6)
    np.testing.assert_allclose(out[~painted], np.tile(background, ((~painted).sum(), 1)),
                               err_msg="pixels away from every sparse point must stay background (image border too)")


def test_depth_panels_returns_a_figure():
    rgb = np.zeros((8, 20, 3), np.uint8)
    fig = viz.depth_panels([("rgb", rgb), ("sparse", _depth()), ("gt", _depth())])
    assert isinstance(fig, Figure)
    assert [ax.get_title() for ax in fig.axes[:3]] == ["rgb", "sparse", "gt"]
    assert fig.axes[3].get_ylabel() == "depth (m)", "one colorbar in metres after the panels"
    grid = viz.depth_panels([(str(i), _depth()) for i in range(4)], ncols=2)
    assert len(grid.axes) == 5
    assert grid.axes[2].get_subplotspec().rowspan.start == 1
    assert len(viz.depth_panels([("rgb", rgb)]).axes) == 1, "no colorbar without a depth panel"


def test_depth_panels_share_one_range_and_grey_out_invalid_pixels():
    a, b = _depth(), _depth() * 3
    fig = viz.depth_panels([("a", a), ("b", b)])
    images = [ax.images[0] for ax in fig.axes[:2]]
    assert images[0].get_clim() == images[1].get_clim() == pytest.approx(viz.depth_range(a, b))
    assert images[0].get_array().mask[a <= 0].all() and not images[0].get_array().mask[a > 0].any()
    fixed = viz.depth_panels([("a", a)], vmin=0.5, vmax=4.0)
    assert fixed.axes[0].images[0].get_clim() == (0.5, 4.0)


def test_error_panels_start_at_zero_keep_zero_errors_and_mask_nan():
    e = np.array([[0.0, 1.0, np.nan], [2.0, 0.5, 4.0]])
    fig = viz.error_panels([("e", e), ("2e", 2 * e)], vmax=3.0)
    im = fig.axes[0].images[0]
    assert im.get_clim() == (0.0, 3.0)
    assert im.get_array().mask.tolist() == [[False, False, True], [False, False, False]], "0 error is valid"
    assert fig.axes[-1].get_ylabel() == "|error| (m)"
    auto = viz.error_panels([("e", e)]).axes[0].images[0].get_clim()
    assert auto[0] == 0.0 and auto[1] == pytest.approx(np.nanpercentile(e, 99))


def test_save_figure_writes_a_png_atomically(tmp_path):
    fig = viz.depth_panels([("d", _depth())])
    path = viz.save_figure(fig, tmp_path / "figs" / "d.png", dpi=50)
    assert path == tmp_path / "figs" / "d.png"
    img = cv2.imread(str(path))
    assert img is not None and img.shape[2] == 3
    assert sorted(p.name for p in path.parent.iterdir()) == ["d.png"]


def test_training_curves_one_panel_per_logged_term_and_validation_only_when_logged(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("step,loss,photo,depth,smooth\n10,1.0,0.1,900.0,0.05\n20,0.9,0.09,800.0,0.04\n")
    fig = viz.training_curves(log, tmp_path / "missing.csv")
    assert [ax.get_title() for ax in fig.axes] == ["total loss", "photometric", "sparse depth (sum)", "smoothness"]
    val = tmp_path / "val.csv"
    val.write_text("step,rmse,mae\n10,1.2,0.8\n")
    with_val = viz.training_curves(log, val)
    assert with_val.axes[-1].get_title() == "validation (m)" and len(with_val.axes) == 5


def test_depth_panels_of_overlays_only_get_a_colorbar_for_the_given_range():
    rgb = np.zeros((8, 20, 3), np.uint8)
    over = viz.overlay_sparse(rgb, _depth(), vmin=1.0, vmax=10.0)
    fig = viz.depth_panels([("rgb", rgb), ("points", over)], vmin=1.0, vmax=10.0)
    bar = fig.axes[-1]
    assert bar.get_ylabel() == "depth (m)" and bar.get_ylim() == pytest.approx((1.0, 10.0))
    assert len(viz.depth_panels([("rgb", rgb)], colorbar=False).axes) == 1
    with pytest.raises(ValueError, match="vmin and vmax"):
        viz.depth_panels([("rgb", rgb)], colorbar=True)


def test_mark_sensor_top_draws_the_boundary_half_a_pixel_above_the_top_point():
    sparse = np.zeros((12, 16), np.float32)
    sparse[7, ::2] = 2.0
    sparse[5, 4] = 2.0
    fig = viz.depth_panels([("a", np.ones((12, 16))), ("b", np.ones((12, 16)))])
    viz.mark_sensor_top(fig, sparse, skip=1)
    panels = [a for a in fig.axes if a.images]
    assert len(panels[0].lines) == 0 and len(panels[1].lines) == 1
    y = panels[1].lines[0].get_ydata()
    assert y[4] == 4.5 and y[0] == 6.5 and y[3] == 5.5, "column 3 interpolates between rows 7 and 5"
