"""Depth metrics against hand-computed values, units, and per-image versus pixel-pooled averaging."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from selfdeco_lite import metrics as M

# gt 0 = no measurement; the three valid pixels have errors 1, 0, 1 m and ratios 2, 1, 1.25.
GT = np.array([[1.0, 2.0], [4.0, 0.0]])
PRED = np.array([[2.0, 2.0], [5.0, 7.0]])


def test_depth_metrics_by_hand():
    m = M.depth_metrics(PRED, GT)
    assert m["n_valid"] == 3
    assert m["rmse"] == pytest.approx(math.sqrt(2 / 3))
    assert m["mae"] == pytest.approx(2 / 3)
    # 1/p - 1/g = (0.5 - 1, 0, 0.2 - 0.25)
    assert m["irmse"] == pytest.approx(math.sqrt((0.25 + 0.0025) / 3))
    assert m["imae"] == pytest.approx(0.55 / 3)
    assert m["abs_rel"] == pytest.approx((1 / 1 + 0 + 1 / 4) / 3)
    # max(p/g, g/p) = (2, 1, 1.25): 1.25 is not < 1.25 (strict), but < 1.25**2
    assert m["delta1"] == pytest.approx(1 / 3)
    assert m["delta2"] == pytest.approx(2 / 3)
    assert m["delta3"] == pytest.approx(2 / 3)


def test_range_limits_the_valid_set():
    m = M.depth_metrics(PRED, GT, max_depth=3.0)  # drops g = 4
    assert m["n_valid"] == 2 and m["rmse"] == pytest.approx(math.sqrt(1 / 2))
    m = M.depth_metrics(PRED, GT, min_depth=1.5)  # drops g = 1
    assert m["n_valid"] == 2 and m["mae"] == pytest.approx(0.5)
    np.testing.assert_array_equal(M.valid_mask(GT, 1.5, 3.0), [[False, True], [False, False]])


def test_torch_and_numpy_agree():
    a = M.depth_metrics(PRED, GT)
    b = M.depth_metrics(torch.tensor(PRED, dtype=torch.float32), torch.tensor(GT, dtype=torch.float32))
    for k in M.METRIC_KEYS:
        assert b[k] == pytest.approx(a[k], rel=1e-6)


def test_kitti_units_mm_and_inverse_km():
    m = M.depth_metrics(np.array([10.0]), np.array([20.0]))
    k = M.to_units(m, "kitti")
    assert k["rmse"] == pytest.approx(10_000.0)  # 10 m = 10000 mm
    assert m["irmse"] == pytest.approx(0.05)  # |1/10 - 1/20| per metre ...
    assert k["irmse"] == pytest.approx(50.0)  # ... = 50 per kilometre
    assert k["delta1"] == 0.0 and k["n_valid"] == 1
    n = M.to_units(m, "nyuv2")
    assert n["rmse"] == pytest.approx(10.0) and n["irmse"] == pytest.approx(0.05)
    assert M.unit_labels("kitti")["irmse"] == "1/km" and M.unit_labels("m")["rmse"] == "m"
    with pytest.raises(ValueError, match="units"):
        M.to_units(m, "furlongs")


def test_per_image_mean_differs_from_pixel_pooling():
    # image A: one pixel off by 1 m; image B: 99 perfect pixels.
    a = M.depth_metrics(np.array([2.0]), np.array([1.0]))
    b = M.depth_metrics(np.full(99, 3.0), np.full(99, 3.0))
    img = M.aggregate_metrics([a, b])
    assert img["rmse"] == pytest.approx(0.5) and img["mae"] == pytest.approx(0.5)
    assert img["n_images"] == 2 and img["n_valid"] == 100
    pix = M.aggregate_metrics([a, b], weighting="pixel")
    assert pix["rmse"] == pytest.approx(math.sqrt(1 / 100)) and pix["mae"] == pytest.approx(1 / 100)


def test_pixel_pooling_equals_metrics_over_all_pixels():
    rng = np.random.default_rng(0)
    gts = [rng.uniform(0.5, 9.0, size=n) for n in (5, 40, 300)]
    preds = [g * rng.uniform(0.7, 1.4, size=g.size) for g in gts]
    pooled = M.aggregate_metrics([M.depth_metrics(p, g) for p, g in zip(preds, gts)], weighting="pixel")
    direct = M.depth_metrics(np.concatenate(preds), np.concatenate(gts))
    for k in M.METRIC_KEYS:
        assert pooled[k] == pytest.approx(direct[k], rel=1e-9)


@pytest.mark.parametrize("pred, gt, msg", [
    (np.ones(3), np.zeros(3), "no valid"),
    (np.array([np.nan, 1.0]), np.ones(2), "NaN/inf"),
    (np.array([0.0, 1.0]), np.ones(2), "non-positive"),
    (np.ones((2, 2)), np.ones(4), "shape"),
])
def test_errors(pred, gt, msg):
    with pytest.raises(ValueError, match=msg):
        M.depth_metrics(pred, gt)


def test_invalid_pixels_may_hold_anything():
    m = M.depth_metrics(np.array([np.nan, 0.0, 2.0]), np.array([0.0, np.nan, 2.0]))
    assert m["n_valid"] == 1 and m["rmse"] == 0.0


def test_aggregate_errors():
    with pytest.raises(ValueError, match="no images"):
        M.aggregate_metrics([])
    with pytest.raises(ValueError, match="missing"):
        M.aggregate_metrics([{"rmse": 1.0}])
    with pytest.raises(ValueError, match="weighting"):
        M.aggregate_metrics([M.depth_metrics(PRED, GT)], weighting="median")
    with pytest.raises(ValueError, match="min_depth"):
        M.depth_metrics(PRED, GT, min_depth=5.0, max_depth=1.0)


# ----------------------------------------------------------------------------- regions


def test_beyond_sensor_is_above_the_top_measured_pixel_of_each_column():
    s = np.zeros((10, 6), np.float32)
    s[6, 0], s[4, 0] = 2.0, 3.0  # column 0: top measured row 4
    s[8, 2] = 1.0  # column 2: row 8
    s[2, 5] = 1.0  # column 5: row 2
    b = M.beyond_sensor(s)
    top = [4, 6, 8, 6, 4, 2]  # columns 1, 3, 4 interpolate (and round up) between their measured neighbours
    for u, t in enumerate(top):
        assert b[:, u].tolist() == [v < t for v in range(10)], u
    assert not (b & (s > 0)).any(), "a measured pixel is never beyond the sensor"
    assert M.beyond_sensor(np.zeros((3, 4))).all()
    edge = np.zeros((5, 7), np.float32)
    edge[3, 2] = edge[1, 4] = 1.0
    assert M.beyond_sensor(edge)[:, 0].tolist() == [True, True, True, False, False], "constant past the ends"
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        M.beyond_sensor(np.zeros((1, 3, 4)))


def test_beyond_sensor_of_a_lidar_scan_is_the_band_above_the_top_beam():
    s = np.zeros((40, 30), np.float32)
    rows = np.arange(18, 40, 3)  # beams from row 18 down, every second column
    s[np.ix_(rows, np.arange(0, 30, 2))] = 2.0
    b = M.beyond_sensor(s)
    assert b[:18].all() and not b[18:].any()


def test_region_metrics_score_each_region_and_say_when_one_is_empty():
    gt = np.full((10, 8), 2.0, np.float32)
    s = np.zeros_like(gt)
    s[5:, ::2] = 2.0  # rows 5-9 measured: rows 0-4 are beyond the sensor
    pred = gt.copy()
    pred[:5] = 3.0  # 1 m wrong beyond the sensor, exact elsewhere
    r = M.region_metrics(pred, gt, s, far_radius=2.0)
    assert set(r) == set(M.REGIONS)
    assert r["beyond"]["rmse"] == pytest.approx(1.0) and r["beyond"]["n_valid"] == 40
    assert r["all"]["rmse"] == pytest.approx(np.sqrt(0.5)) and r["all"]["n_valid"] == 80
    assert r["far"]["n_valid"] == int(M.far_from_points(s, 2.0).sum()) and r["far"]["rmse"] == pytest.approx(1.0)
    gt_low = np.where(np.arange(10)[:, None] >= 5, gt, 0.0)  # no gt beyond the sensor
    assert M.region_metrics(pred, gt_low, s)["beyond"] is None
    agg = M.aggregate_regions([r, M.region_metrics(pred, gt_low, s, far_radius=2.0)])
    assert agg["all"]["n_images"] == 2 and agg["beyond"]["n_images"] == 1
    assert agg["beyond"]["rmse"] == pytest.approx(1.0), "an image without gt in a region is not averaged in"
