"""Synthetic indoor sequences: determinism, shapes, ground-truth consistency, LiDAR, ceiling, moving object."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from selfdeco_lite import io, synthetic

SEED = 0
N, H, W = 6, 120, 160


@pytest.fixture(scope="module")
def seq() -> synthetic.SyntheticSequence:
    return synthetic.generate_sequence(frames=N, width=W, height=H, seed=SEED)


@pytest.fixture(scope="module")
def scene() -> synthetic.Scene:
    """The same room as ``seq`` (the scene is the first draw from the seed's generator)."""
    return synthetic.make_scene(SEED)


def _backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) camera-frame points, written independently of the library."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = depth.astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)


def _to_world(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    return _backproject(depth, K) @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


# ----------------------------------------------------------------------------- determinism, shapes


def test_same_seed_gives_identical_arrays():
    a = synthetic.generate_sequence(frames=2, width=48, height=36, seed=3)
    b = synthetic.generate_sequence(frames=2, width=48, height=36, seed=3)
    for name in ("rgb", "sparse", "gt", "poses", "K", "T_cam_lidar", "moving_mask", "ceiling_mask", "timestamps"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_different_seeds_differ():
    a = synthetic.generate_sequence(frames=2, width=48, height=36, seed=3)
    b = synthetic.generate_sequence(frames=2, width=48, height=36, seed=4)
    for name in ("rgb", "sparse", "gt", "poses"):
        assert not np.array_equal(getattr(a, name), getattr(b, name)), name


def test_shapes_and_dtypes(seq):
    assert seq.rgb.shape == (N, H, W, 3) and seq.rgb.dtype == np.uint8
    assert seq.sparse.shape == (N, H, W) and seq.sparse.dtype == np.float32
    assert seq.gt.shape == (N, H, W) and seq.gt.dtype == np.float32
    assert seq.poses.shape == (N, 4, 4) and seq.K.shape == (3, 3) and seq.T_cam_lidar.shape == (4, 4)
    assert seq.moving_mask.shape == (N, H, W) and seq.moving_mask.dtype == bool
    assert seq.ceiling_mask.shape == (N, H, W) and seq.ceiling_mask.dtype == bool
    np.testing.assert_allclose(seq.timestamps, np.arange(N) / seq.config.fps)
    np.testing.assert_allclose(seq.K[:2, 2], [(W - 1) / 2, (H - 1) / 2])
    R = seq.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (N, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_config_errors():
    with pytest.raises(ValueError, match="size: expected at least 8x8 pixels, got 4x120"):
        synthetic.generate_sequence(width=4)
    with pytest.raises(ValueError, match="frames: expected >= 1, got 0"):
        synthetic.generate_sequence(frames=0)
    with pytest.raises(ValueError, match="hfov_deg: expected 10..150 degrees"):
        synthetic.generate_sequence(hfov_deg=170.0)
    with pytest.raises(ValueError, match="lidar.beams"):
        synthetic.generate_sequence(lidar=synthetic.LidarConfig(beams=0))


# ----------------------------------------------------------------------------- depth ground truth


def test_gt_depth_positive_and_inside_the_room(seq, scene):
    assert np.isfinite(seq.gt).all() and (seq.gt > 0).all()
    for t in range(N):
        P = _to_world(seq.gt[t], seq.K, seq.poses[t]).reshape(-1, 3)
        assert (P >= scene.room_lo - 1e-4).all() and (P <= scene.room_hi + 1e-4).all()
        c = seq.poses[t, :3, 3]
        assert (c > scene.room_lo).all() and (c < scene.room_hi).all()  # the camera is inside the room


def test_gt_consistency_warp_next_frame_into_current(seq):
    """Backproject frame t with gt depth, move it with T_{t+1,t} = inv(T_w_{t+1}) T_w_t, sample frame t+1."""
    h, w = H, W
    for t in range(N - 1):
        X = _backproject(seq.gt[t], seq.K)
        T = np.linalg.inv(seq.poses[t + 1]) @ seq.poses[t]
        Y = X @ T[:3, :3].T + T[:3, 3]
        uvw = Y @ seq.K.T
        u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
        warped = cv2.remap(seq.rgb[t + 1].astype(np.float32), u.astype(np.float32), v.astype(np.float32),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        static = ~seq.moving_mask[t] & ~seq.moving_mask[t + 1]
        ok = static & (Y[..., 2] > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        assert ok.mean() > 0.5
        cur = seq.rgb[t].astype(np.float32)
        err_warped = np.abs(warped - cur).mean(-1)[ok].mean()
        err_unwarped = np.abs(seq.rgb[t + 1].astype(np.float32) - cur).mean(-1)[static].mean()
        assert err_unwarped > 5.0  # the camera really moves
        assert err_warped < 0.4 * err_unwarped, (t, err_warped, err_unwarped)


def test_gt_consistency_identity_warp_is_exact(seq):
    """Warping a frame into itself with the same machinery returns it (checks the test's own warp)."""
    X = _backproject(seq.gt[0], seq.K)
    uvw = X @ seq.K.T
    u, v = (uvw[..., 0] / uvw[..., 2]).astype(np.float32), (uvw[..., 1] / uvw[..., 2]).astype(np.float32)
    same = cv2.remap(seq.rgb[0].astype(np.float32), u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    assert np.abs(same - seq.rgb[0]).max() < 0.05


# ----------------------------------------------------------------------------- LiDAR sparse depth


def test_sparse_depth_agrees_with_gt_where_lidar_hits(seq):
    assert np.isfinite(seq.sparse).all() and (seq.sparse >= 0).all()
    hit = seq.sparse > 0
    density = hit.mean(axis=(1, 2))
    assert (density > 0.01).all() and (density < 0.5).all()
    diff = np.abs(seq.sparse[hit] - seq.gt[hit])
    assert np.median(diff) < 0.01  # metres; only LiDAR/camera parallax and sub-pixel offsets
    assert (diff < 0.02).mean() > 0.75
    assert (diff < 0.10).mean() > 0.9


def test_sparse_points_lie_on_the_lidar_beams(seq):
    """Sparse pixels, back in the LiDAR frame, sit at the configured beam elevations (16 rings, +-15 deg)."""
    cfg = seq.config.lidar
    beams = np.linspace(cfg.elevation_deg[0], cfg.elevation_deg[1], cfg.beams)
    T_lidar_cam = np.linalg.inv(seq.T_cam_lidar)
    for t in range(N):
        hit = seq.sparse[t] > 0
        X = _backproject(seq.sparse[t], seq.K)[hit] @ T_lidar_cam[:3, :3].T + T_lidar_cam[:3, 3]
        elev = np.degrees(np.arctan2(X[:, 2], np.hypot(X[:, 0], X[:, 1])))
        off = np.abs(elev[:, None] - beams).min(axis=1)
        assert (off < 0.5).mean() > 0.95  # half a pixel is about 0.2 deg here
        used = np.unique(np.abs(elev[:, None] - beams).argmin(axis=1))
        assert len(used) >= cfg.beams // 2


def test_more_sweeps_and_beams_give_denser_sparse_depth():
    kw = dict(frames=2, width=64, height=48, seed=1)
    base = (synthetic.generate_sequence(**kw).sparse[1] > 0).sum()
    sweeps = (synthetic.generate_sequence(**kw, lidar=synthetic.LidarConfig(sweeps=3)).sparse[1] > 0).sum()
    beams = (synthetic.generate_sequence(**kw, lidar=synthetic.LidarConfig(beams=32)).sparse[1] > 0).sum()
    assert sweeps > 1.2 * base and beams > 1.5 * base


# ----------------------------------------------------------------------------- ceiling


def test_ceiling_has_no_sparse_points(seq):
    """The paper's ceiling is a region "which LiDAR sensors are not able to measure".

    Only at the ceiling's edge may a wall return land on a ceiling pixel (LiDAR/camera parallax).
    """
    assert seq.ceiling_mask.any()
    hit = seq.sparse > 0
    interior = np.stack([cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for m in seq.ceiling_mask])
    per_frame = (hit & seq.ceiling_mask).sum(axis=(1, 2)).tolist()
    assert (hit & interior).sum() == 0, f"sparse points inside the ceiling region, per frame: {per_frame}"
    assert (hit & seq.ceiling_mask).sum() <= 0.002 * hit.sum(), per_frame


def test_ceiling_is_textureless(seq):
    kernel = np.ones((5, 5), np.uint8)
    ceil_grads, other_grads = [], []
    for t in range(N):
        grey = cv2.cvtColor(seq.rgb[t], cv2.COLOR_RGB2GRAY).astype(np.float64)
        gy, gx = np.gradient(grey)
        mag = np.hypot(gx, gy)  # grey levels per pixel
        inner = cv2.erode(seq.ceiling_mask[t].astype(np.uint8), kernel) > 0  # away from the ceiling's edges
        outer = cv2.erode((~seq.ceiling_mask[t]).astype(np.uint8), kernel) > 0
        ceil_grads.append(mag[inner])
        other_grads.append(mag[outer])
    ceil, other = np.concatenate(ceil_grads), np.concatenate(other_grads)
    assert ceil.size > 1000
    assert ceil.mean() < 1.5 and np.percentile(ceil, 99) < 3.0
    assert ceil.mean() < 0.2 * other.mean()


# ----------------------------------------------------------------------------- moving object


def test_moving_object_is_visible_and_its_mask_changes(seq):
    area = seq.moving_mask.sum(axis=(1, 2))
    assert (area > 50).sum() >= 2
    assert any(not np.array_equal(seq.moving_mask[t], seq.moving_mask[t + 1]) for t in range(N - 1))


def test_moving_object_moves_in_the_world(seq, scene):
    """Fit a circle to the moving pixels' world (x, y): an upright cylinder whose axis moves."""
    centres = []
    for t in range(N):
        m = seq.moving_mask[t]
        if m.sum() < 50:
            continue
        P = _to_world(seq.gt[t], seq.K, seq.poses[t])[m]
        P = P[P[:, 2] < scene.person_height - 0.01]  # the side, not the top cap
        A = np.c_[2 * P[:, :2], np.ones(len(P))]
        sol = np.linalg.lstsq(A, (P[:, :2] ** 2).sum(1), rcond=None)[0]
        c, r = sol[:2], np.sqrt(sol[2] + sol[:2] @ sol[:2])
        assert np.abs(np.linalg.norm(P[:, :2] - c, axis=1) - r).max() < 1e-3  # a cylinder, seen consistently
        np.testing.assert_allclose(c, scene.person_centre(seq.timestamps[t]), atol=1e-3)
        centres.append(c)
    assert len(centres) >= 2
    assert np.linalg.norm(centres[-1] - centres[0]) > 0.05  # metres


def test_moving_object_breaks_the_static_warp(seq):
    """Where the object moves, the gt-pose warp cannot explain the image (the auto-mask's job)."""
    errs = {"moving": [], "static": []}
    for t in range(N - 1):
        X = _backproject(seq.gt[t], seq.K)
        T = np.linalg.inv(seq.poses[t + 1]) @ seq.poses[t]
        Y = X @ T[:3, :3].T + T[:3, 3]
        uvw = Y @ seq.K.T
        u, v = (uvw[..., 0] / uvw[..., 2]).astype(np.float32), (uvw[..., 1] / uvw[..., 2]).astype(np.float32)
        ids = cv2.remap(seq.moving_mask[t + 1].astype(np.float32), u, v, cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_REPLICATE)
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        errs["moving"].append((seq.moving_mask[t] != (ids > 0.5))[inside & seq.moving_mask[t]].mean())
        errs["static"].append((ids > 0.5)[inside & ~seq.moving_mask[t]].mean())
    assert max(errs["moving"]) > 0.05  # part of the object is not where a static object would be
    assert max(errs["static"]) < max(errs["moving"])


# ----------------------------------------------------------------------------- writing


def test_write_synthetic_round_trip(tmp_path):
    out = synthetic.write_synthetic(tmp_path / "s", frames=3, width=48, height=36, seed=2)
    mem = synthetic.generate_sequence(frames=3, width=48, height=36, seed=2)
    seq = io.read_sequence(out)
    assert len(seq) == 3 and seq.has_gt and seq.image_size == (36, 48)
    np.testing.assert_allclose(seq.K, mem.K, rtol=1e-9)
    np.testing.assert_allclose(seq.poses, mem.poses, atol=1e-8)
    np.testing.assert_allclose(seq.timestamps, mem.timestamps, atol=1e-9)
    for i, f in enumerate(seq):
        np.testing.assert_array_equal(f.rgb, mem.rgb[i])
        np.testing.assert_allclose(f.sparse, mem.sparse[i], atol=0.5 / 256 + 1e-6)
        np.testing.assert_allclose(f.gt, mem.gt[i], atol=0.5 / 256 + 1e-6)
        assert ((f.sparse > 0) == (mem.sparse[i] > 0)).all()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["seed"] == 2 and meta["config"]["frames"] == 3
    np.testing.assert_allclose(meta["T_cam_lidar"], mem.T_cam_lidar)
    assert meta["sparse_density"] == pytest.approx(float((mem.sparse > 0).mean()))


def test_write_synthetic_dataset(tmp_path):
    paths = synthetic.write_synthetic_dataset(tmp_path, 2, seed=5, frames=1, width=32, height=24)
    assert paths == [tmp_path / "seq_000", tmp_path / "seq_001"]
    assert io.find_sequences(tmp_path) == paths
    a, b = (io.read_sequence(p).frame(0).rgb for p in paths)
    assert not np.array_equal(a, b)
    meta = [json.loads((p / "meta.json").read_text())["config"]["seed"] for p in paths]
    assert meta == [5, 6]


def test_textured_ceiling_changes_only_the_ceiling_and_gives_it_texture():
    plain = synthetic.generate_sequence(frames=4, seed=7, width=64, height=48)
    tex = synthetic.generate_sequence(frames=4, seed=7, width=64, height=48, ceiling="textured")
    for name in ("sparse", "gt", "poses", "ceiling_mask"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(tex, name), err_msg=name)
    ceil = plain.ceiling_mask
    assert ceil.mean() > 0.2, "seed 7 looks at the ceiling"
    shifts = [(1, 1), (-1, 1), (1, 2), (-1, 2)]  # the 4-neighbours (supersampled pixels mix across an edge)
    inner = np.logical_and.reduce([ceil, *(np.roll(ceil, k, a) for k, a in shifts)])
    outside = ~np.logical_or.reduce([ceil, *(np.roll(ceil, k, a) for k, a in shifts)])
    np.testing.assert_array_equal(plain.rgb[outside], tex.rgb[outside])
    grad = lambda rgb: np.abs(np.diff(rgb.astype(np.float64).mean(-1), axis=2))[inner[..., 1:]].mean()  # noqa: E731
    assert grad(tex.rgb) > 2 * grad(plain.rgb), "the textured ceiling has edges for the photometric term"
    with pytest.raises(ValueError, match="ceiling"):
        synthetic.generate_sequence(frames=1, width=16, height=12, ceiling="wood")
