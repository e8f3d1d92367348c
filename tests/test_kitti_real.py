"""Real KITTI frame (../shared/data/kitti_dc_sample): raw scan + calibration -> the official velodyne_raw PNG.

See the sample's MANIFEST.md: use P_rect_02 (not the bundled cropped ``intrinsics.txt``); the official
map was made with a slightly different pipeline, so agreement is near, not exact.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from selfdeco_lite import geometry, io
from selfdeco_lite.datasets import kitti as kitti_ds


@pytest.fixture(scope="module")
def kitti(shared_dir: Path) -> Path:
    root = shared_dir / "data" / "kitti_dc_sample"
    if not (root / "raw" / "lidar_data.bin").is_file():
        pytest.skip(f"real-data test: KITTI sample not found at {root}")
    return root


@pytest.fixture(scope="module")
def calib(kitti: Path) -> kitti_ds.KittiCalib:
    return kitti_ds.read_kitti_calib(kitti / "raw" / "calib_cam_to_cam.txt", kitti / "raw" / "calib_velo_to_cam.txt")


@pytest.fixture(scope="module")
def projected(kitti: Path, calib: kitti_ds.KittiCalib) -> tuple[np.ndarray, np.ndarray]:
    """(ours, official) sparse depth maps, (375, 1242) metres."""
    scan = kitti_ds.read_kitti_velodyne(kitti / "raw" / "lidar_data.bin")
    ours = geometry.lidar_to_sparse_depth(scan, calib.T_cam2_velo, calib.K, calib.image_size)
    official = io.read_depth_png(kitti / "depth_completion" / "velodyne_raw_image_02.png")
    return ours, official


def _p_rect_02(kitti: Path) -> np.ndarray:
    for line in (kitti / "raw" / "calib_cam_to_cam.txt").read_text().splitlines():
        if line.startswith("P_rect_02:"):
            return np.array(line.split(":", 1)[1].split(), dtype=np.float64).reshape(3, 4)
    raise AssertionError("P_rect_02 not in calib_cam_to_cam.txt")


def test_read_real_velodyne_scan(kitti):
    scan = kitti_ds.read_kitti_velodyne(kitti / "raw" / "lidar_data.bin")
    assert scan.dtype == np.float32 and scan.shape == (121948, 4)  # N from MANIFEST.md
    rng = np.linalg.norm(scan[:, :3], axis=1)
    assert 1.0 < rng.min() and rng.max() < 81.0  # MANIFEST: 1.47-79.99 m
    assert scan[:, 3].min() >= 0 and scan[:, 3].max() <= 1  # reflectance


def test_read_real_calibration(kitti, calib):
    np.testing.assert_array_equal(calib.K, _p_rect_02(kitti)[:, :3])
    assert calib.image_size == (375, 1242)
    rgb = io.read_rgb(kitti / "raw" / "sync_rect" / "cam_02.png")
    assert rgb.shape == (375, 1242, 3)
    geometry.validate_intrinsics(calib.K, image_size=calib.image_size)
    R = calib.T_cam2_velo[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)


def test_projection_matches_official_velodyne_raw(projected):
    ours, official = projected
    assert ours.shape == official.shape == (375, 1242)
    cov_ours, cov_official = (ours > 0).mean(), (official > 0).mean()
    assert abs(cov_ours - cov_official) / cov_official < 0.05, (cov_ours, cov_official)

    both = (ours > 0) & (official > 0)
    assert both.sum() > 1000
    diff = np.abs(ours[both] - official[both])
    assert np.median(diff) < 0.1, np.median(diff)
    assert (diff < 0.1).mean() > 0.8

    # Distance from every official pixel to the nearest pixel we filled.
    dist = cv2.distanceTransform((ours == 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    assert np.median(dist[official > 0]) <= 1.5
    assert dist[official > 0].mean() < 1.5


def test_projection_depth_is_in_the_official_range(projected):
    ours, official = projected
    lo, hi = official[official > 0].min(), official.max()  # MANIFEST: 5.28-78.02 m
    assert 5.0 < lo and hi < 80.0
    valid = ours[ours > 0]
    assert np.median(valid) == pytest.approx(np.median(official[official > 0]), rel=0.05)
