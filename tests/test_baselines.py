"""Classical baselines: nearest fill (exact) and IP-Basic on toy inputs and on the real KITTI frame."""

from __future__ import annotations

import numpy as np
import pytest

from selfdeco_lite import baselines as B
from selfdeco_lite import io, metrics


def _brute_force_sq_dist(valid: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(valid)
    yy, xx = np.mgrid[:valid.shape[0], :valid.shape[1]]
    return ((yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2).min(axis=-1)


def test_nearest_fill_toy_by_hand():
    row = np.array([[0, 3, 0, 0, 0, 0, 8]], dtype=np.float32)
    np.testing.assert_array_equal(B.nearest_fill(row), [[3, 3, 3, 3, 8, 8, 8]])
    s = np.zeros((4, 5), np.float32)
    s[0, 0], s[3, 4] = 1.0, 2.0
    # squared distances r^2 + c^2 versus (3 - r)^2 + (4 - c)^2, e.g. (0, 3): 9 < 10, (3, 1): 10 > 9
    expected = np.array([[1, 1, 1, 1, 2], [1, 1, 1, 2, 2], [1, 1, 2, 2, 2], [1, 2, 2, 2, 2]], np.float32)
    got = B.nearest_fill(s)
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.float32


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("max_iter", [64, 0])  # 0 forces the brute-force correction path
def test_nearest_index_is_exact(seed, max_iter):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 70)), int(rng.integers(1, 90))
    valid = rng.random((h, w)) < rng.choice([0.002, 0.02, 0.2])
    valid.flat[rng.integers(valid.size)] = True
    idx = B._nearest_index(valid, max_iter=max_iter)
    got = (np.arange(h)[:, None] - idx // w) ** 2 + (np.arange(w)[None, :] - idx % w) ** 2
    np.testing.assert_array_equal(got, _brute_force_sq_dist(valid))
    assert valid.reshape(-1)[idx].all()


def test_nearest_fill_keeps_measurements():
    rng = np.random.default_rng(1)
    s = np.where(rng.random((30, 40)) < 0.05, rng.uniform(1, 50, (30, 40)), 0).astype(np.float32)
    out = B.nearest_fill(s)
    np.testing.assert_array_equal(out[s > 0], s[s > 0])
    assert (out > 0).all()


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((4, 4)), "no measured"),
    (np.full((2, 2), np.nan), "NaN"),
    (-np.ones((2, 2)), "negative"),
    (np.ones((2, 2, 1)), "shape"),
])
@pytest.mark.parametrize("fn", [B.nearest_fill, B.ip_basic])
def test_input_validation(fn, bad, msg):
    with pytest.raises(ValueError, match=msg):
        fn(bad)


def _scan_lines(h: int, w: int, every: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A slanted plane 8..20 m sampled on every ``every``-th row with random drop-outs (LiDAR-like)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:h, :w]
    dense = (8.0 + 12.0 * xx / w + 2.0 * yy / h).astype(np.float32)
    keep = (yy % every == 0) & (yy > h // 3) & (rng.random((h, w)) < 0.7)
    return dense, np.where(keep, dense, 0).astype(np.float32)


@pytest.mark.parametrize("blur", ["gaussian", "bilateral", "none"])
def test_ip_basic_fills_everything_and_keeps_measurements(blur):
    dense, sparse = _scan_lines(60, 90)
    out = B.ip_basic(sparse, max_depth=100.0, blur=blur)
    assert out.shape == sparse.shape and out.dtype == np.float32
    assert (out > 0).all() and np.isfinite(out).all()
    m = sparse > 0
    assert np.abs(out[m] - sparse[m]).max() < 0.05 * sparse[m].max()
    # where there is data the completion follows the plane; above the top scan line it extends upwards
    assert metrics.depth_metrics(out, dense)["abs_rel"] < 0.05


def test_ip_basic_nearest_surface_wins():
    far = np.zeros((40, 40), np.float32)
    far[::3, ::3] = 20.0
    far[12:28:3, 12:28:3] = 5.0  # a near box, sampled on the same grid
    out = B.ip_basic(far, max_depth=100.0, blur="none")
    assert np.median(out[13:26, 13:26]) == pytest.approx(5.0, abs=0.01)
    assert np.median(out[:6, :6]) == pytest.approx(20.0, abs=0.01)


def test_ip_basic_max_depth_handling():
    s = np.zeros((10, 10), np.float32)
    s[5, 5], s[2, 2] = 10.0, 150.0
    out = B.ip_basic(s, max_depth=10.0)  # 150 m is beyond max_depth: ignored as in the paper
    np.testing.assert_allclose(out, 10.0, rtol=1e-6)
    with pytest.raises(ValueError, match="exceeds max_depth"):
        B.ip_basic(np.where(s > 100, s, 0), max_depth=100.0)
    with pytest.raises(ValueError, match="blur"):
        B.ip_basic(s, max_depth=200.0, blur="box")


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (7, 3), (33, 47)])
def test_ip_basic_any_size(shape):
    s = np.zeros(shape, np.float32)
    s.flat[::5] = np.linspace(2.0, 9.0, s.flat[::5].size)
    out = B.ip_basic(s, max_depth=10.0)
    assert out.shape == shape and (out > 0).all()
    sparse_fill = B.ip_basic(s, max_depth=10.0, fill_remaining=False, extrapolate=False)
    assert sparse_fill.shape == shape


def test_make_baseline_predictors():
    dense, sparse = _scan_lines(24, 32)
    rgb, K = np.zeros((24, 32, 3), np.uint8), np.eye(3)
    np.testing.assert_array_equal(B.make_baseline("nn")(rgb, sparse, K), B.nearest_fill(sparse))
    ip = B.make_baseline("ipbasic", max_depth=50.0)
    np.testing.assert_array_equal(ip(rgb, sparse, K), B.ip_basic(sparse, max_depth=50.0))
    assert ip.describe() == "ipbasic(max_depth=50.0)"
    with pytest.raises(ValueError, match="baseline"):
        B.make_baseline("median")


def test_real_kitti_frame(shared_dir):
    """Both baselines on the real KITTI depth-completion frame (velodyne_raw -> groundtruth), in mm."""
    d = shared_dir / "data" / "kitti_dc_sample" / "depth_completion"
    sparse, gt = io.read_depth_png(d / "velodyne_raw_image_02.png"), io.read_depth_png(d / "groundtruth_image_02.png")
    res = {name: metrics.to_units(metrics.depth_metrics(fn(sparse), gt), "kitti")
           for name, fn in (("nn", B.nearest_fill), ("ipbasic", B.ip_basic))}
    for name, m in res.items():
        print(f"KITTI sample {name}: RMSE {m['rmse']:.1f} mm, MAE {m['mae']:.1f} mm, "
              f"iRMSE {m['irmse']:.2f} 1/km, iMAE {m['imae']:.2f} 1/km over {m['n_valid']} pixels")
        assert 300.0 < m["rmse"] < 3000.0 and 100.0 < m["mae"] < m["rmse"]
    assert res["ipbasic"]["rmse"] < res["nn"]["rmse"] and res["ipbasic"]["mae"] < res["nn"]["mae"]
