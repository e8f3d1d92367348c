"""Geometry: pinhole back-projection/projection, poses, quaternions, intrinsics, LiDAR -> sparse depth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from selfdeco_lite import geometry as g

K_NP = np.array([[100.0, 0.0, 50.0], [0.0, 80.0, 40.0], [0.0, 0.0, 1.0]])


def _K(batch: int = 1, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor(K_NP, dtype=dtype).expand(batch, 3, 3).clone()


def _random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return g.quaternion_to_matrix(torch.randn(n, 4, generator=gen, dtype=torch.float64))


def _random_poses(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed + 100)
    return g.make_pose(_random_rotations(n, seed), torch.randn(n, 3, generator=gen, dtype=torch.float64))


# ----------------------------------------------------------------------------- pinhole camera


def test_pixel_grid_pixel_centres_at_integers():
    grid = g.pixel_grid(3, 4)
    assert grid.shape == (3, 3, 4)
    assert grid[:, 0, 0].tolist() == [0, 0, 1]
    assert grid[:, 2, 3].tolist() == [3, 2, 1]  # (u, v) = (column, row)


def test_backproject_hand_computed_point():
    depth = torch.zeros(1, 1, 5, 6, dtype=torch.float64)
    depth[0, 0, 2, 3] = 4.0  # pixel (u=3, v=2)
    X = g.backproject(depth, _K())
    expected = [(3 - 50) / 100 * 4.0, (2 - 40) / 80 * 4.0, 4.0]
    torch.testing.assert_close(X[0, :, 2, 3], torch.tensor(expected, dtype=torch.float64))
    assert X[0, :, 0, 0].abs().max() == 0  # zero depth -> the camera centre


def test_project_hand_computed_point():
    pts = torch.tensor([1.0, -2.0, 4.0], dtype=torch.float64).reshape(1, 3, 1, 1)
    uv = g.project(pts, _K())
    torch.testing.assert_close(uv.reshape(2), torch.tensor([100 * 1 / 4 + 50, 80 * -2 / 4 + 40], dtype=torch.float64))


def test_project_of_backproject_is_the_pixel_grid():
    gen = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 1, 7, 9, generator=gen, dtype=torch.float64) * 10 + 0.1
    K = _K(2)
    K[1, 0, 1] = 3.0  # a skewed second camera: the inverse must be the full K^{-1}
    K[1, 0, 0] = 60.0
    uv = g.project(g.backproject(depth, K), K)
    grid = g.pixel_grid(7, 9, dtype=torch.float64)[:2].expand(2, 2, 7, 9)
    torch.testing.assert_close(uv, grid)


def test_backproject_depth_is_z_not_ray_length():
    depth = torch.full((1, 1, 4, 4), 3.0, dtype=torch.float64)
    X = g.backproject(depth, _K())
    torch.testing.assert_close(X[:, 2], depth[:, 0])


def test_backproject_and_project_are_batched_per_camera():
    depth = torch.full((2, 1, 3, 3), 2.0)
    K = _K(2, torch.float32)
    K[1, 0, 2] += 10.0
    X = g.backproject(depth, K)
    uv = g.project(X, K[:1].expand(2, 3, 3))  # camera 1's points seen by camera 0: shifted 10 px left
    torch.testing.assert_close(uv[1, 0] + 10.0, g.pixel_grid(3, 3)[0], atol=1e-4, rtol=0)
    torch.testing.assert_close(uv[0], g.pixel_grid(3, 3)[:2], atol=1e-4, rtol=0)


def test_backproject_and_project_gradcheck():
    gen = torch.Generator().manual_seed(0)
    depth = (torch.rand(1, 1, 3, 4, generator=gen, dtype=torch.float64) + 0.5).requires_grad_()
    K = _K().requires_grad_()
    assert torch.autograd.gradcheck(g.backproject, (depth, K))
    pts = torch.rand(1, 3, 3, 4, generator=gen, dtype=torch.float64)
    pts[:, 2] += 1.0
    assert torch.autograd.gradcheck(g.project, (pts.requires_grad_(), K))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: g.backproject(torch.ones(1, 3, 3), _K()), r"depth: expected shape \(B, 1, H, W\), got \(1, 3, 3\)"),
        (lambda: g.backproject(torch.ones(1, 1, 3, 3), torch.eye(3)), r"K: expected shape \(B, 3, 3\)"),
        (lambda: g.backproject(torch.ones(2, 1, 3, 3), _K(3)), r"depth has batch size 2 but K has 3"),
        (lambda: g.project(torch.ones(1, 2, 3, 3), _K()), r"points: expected shape \(B, 3, H, W\)"),
        (lambda: g.project(np.ones((1, 3, 3, 3)), _K()), r"points: expected a torch.Tensor"),
        (lambda: g.transform_points(torch.eye(4)[None], torch.ones(2, 3, 1, 1)),
         r"T has batch size 1 but points has 2"),
        (lambda: g.check_shape(torch.ones(3), [2], "bias"), r"bias: expected shape \(2,\), got \(3,\)"),
        (lambda: g.check_shape([1.0], ["N"], "bias"), r"bias: expected a torch.Tensor of shape \(N,\), got list"),
    ],
)
def test_shape_errors_name_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_project_behind_camera_is_finite():
    pts = torch.tensor([1.0, 1.0, -2.0]).reshape(1, 3, 1, 1)
    assert torch.isfinite(g.project(pts, _K(1, torch.float32))).all()


# ----------------------------------------------------------------------------- poses


def test_transform_points_matches_matrix_product():
    T = _random_poses(2)
    pts = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    out = g.transform_points(T, pts)
    hom = torch.cat([pts.reshape(2, 3, 20), torch.ones(2, 1, 20, dtype=torch.float64)], 1)
    torch.testing.assert_close(out, (T @ hom)[:, :3].reshape(2, 3, 4, 5))


def test_inverse_pose_identities():
    T = _random_poses(5)
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    torch.testing.assert_close(g.compose(g.inverse_pose(T), T), eye)
    torch.testing.assert_close(g.compose(T, g.inverse_pose(T)), eye)
    torch.testing.assert_close(g.inverse_pose(T), torch.linalg.inv(T))
    torch.testing.assert_close(g.inverse_pose(g.inverse_pose(T)), T)


def test_compose_is_associative_and_broadcasts():
    A, B, C = _random_poses(3, seed=0), _random_poses(3, seed=1), _random_poses(3, seed=2)
    torch.testing.assert_close(g.compose(g.compose(A, B), C), g.compose(A, g.compose(B, C)))
    assert g.compose(A[:1], B).shape == (3, 4, 4)


def test_relative_pose_maps_target_points_into_source_frame():
    T_w_a, T_w_b = _random_poses(1, seed=3), _random_poses(1, seed=4)
    T_a_b = g.relative_pose(T_w_a, T_w_b)
    torch.testing.assert_close(T_a_b, torch.linalg.inv(T_w_a) @ T_w_b)
    X_b = torch.randn(1, 3, 2, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    via_world = g.transform_points(g.inverse_pose(T_w_a), g.transform_points(T_w_b, X_b))
    torch.testing.assert_close(g.transform_points(T_a_b, X_b), via_world)
    torch.testing.assert_close(g.relative_pose(T_w_a, T_w_a)[0], torch.eye(4, dtype=torch.float64))


def test_pose_shape_errors():
    with pytest.raises(ValueError, match=r"T: expected a \(\.\.\., 4, 4\) pose tensor, got \(3, 3\)"):
        g.inverse_pose(torch.eye(3))
    with pytest.raises(ValueError, match=r"T_b_c: expected a \(\.\.\., 4, 4\)"):
        g.compose(torch.eye(4), torch.eye(3))
    with pytest.raises(ValueError, match=r"make_pose: expected R \(\.\.\.,3,3\) and t \(\.\.\.,3\)"):
        g.make_pose(torch.eye(3), torch.zeros(4))


def test_make_pose_layout():
    R, t = _random_rotations(2), torch.tensor([[1.0, 2, 3], [4, 5, 6]], dtype=torch.float64)
    T = g.make_pose(R, t)
    torch.testing.assert_close(T[:, :3, :3], R)
    torch.testing.assert_close(T[:, :3, 3], t)
    assert T[:, 3].tolist() == [[0, 0, 0, 1]] * 2


# ----------------------------------------------------------------------------- quaternions

S45 = math.sqrt(0.5)


@pytest.mark.parametrize(
    ("q", "R"),
    [
        ((0, 0, 0, 1), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ((0, 0, S45, S45), [[0, -1, 0], [1, 0, 0], [0, 0, 1]]),  # +90 deg about z
        ((S45, 0, 0, S45), [[1, 0, 0], [0, 0, -1], [0, 1, 0]]),  # +90 deg about x
        ((0, S45, 0, S45), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),  # +90 deg about y
        ((1, 0, 0, 0), [[1, 0, 0], [0, -1, 0], [0, 0, -1]]),  # 180 deg about x
        ((0, 1, 0, 0), [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]),  # 180 deg about y
        ((0, 0, 1, 0), [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]),  # 180 deg about z
        ((S45, S45, 0, 0), [[0, 1, 0], [1, 0, 0], [0, 0, -1]]),  # 180 deg about (1,1,0)/sqrt2
    ],
)
def test_quaternion_matrix_hand_computed(q, R):
    q = torch.tensor(q, dtype=torch.float64)
    R = torch.tensor(R, dtype=torch.float64)
    torch.testing.assert_close(g.quaternion_to_matrix(q), R)
    q2 = g.matrix_to_quaternion(R)
    assert abs(float(q2 @ q)) == pytest.approx(1.0, abs=1e-12)  # q and -q are the same rotation
    assert q2[3] >= 0


def test_quaternion_matches_rodrigues():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(-np.pi, np.pi)
        q = np.r_[axis * np.sin(angle / 2), np.cos(angle / 2)]
        R_cv, _ = cv2.Rodrigues(axis * angle)
        np.testing.assert_allclose(g.quaternion_to_matrix(torch.from_numpy(q)).numpy(), R_cv, atol=1e-12)


def test_quaternion_round_trip_sign_and_normalisation():
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(200, 4, generator=gen, dtype=torch.float64)
    R = g.quaternion_to_matrix(q)
    torch.testing.assert_close(R, g.quaternion_to_matrix(-q))  # sign does not matter
    torch.testing.assert_close(R, g.quaternion_to_matrix(3.7 * q))  # normalised inside
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(200, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(200, dtype=torch.float64))
    q2 = g.matrix_to_quaternion(R)
    assert (q2[:, 3] >= 0).all()
    torch.testing.assert_close(q2.norm(dim=-1), torch.ones(200, dtype=torch.float64))
    qn = q / q.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(q2, qn * torch.sign(qn[:, 3:]))
    torch.testing.assert_close(g.quaternion_to_matrix(q2), R)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 2, 3)])
@pytest.mark.parametrize("angle_deg", [179.9999, 180.0, -179.9999])
def test_matrix_to_quaternion_near_180_degrees(axis, angle_deg):
    n = np.array(axis, dtype=np.float64) / np.linalg.norm(axis)
    R, _ = cv2.Rodrigues(n * np.radians(angle_deg))
    q = g.matrix_to_quaternion(torch.from_numpy(R))
    np.testing.assert_allclose(g.quaternion_to_matrix(q).numpy(), R, atol=1e-10)
    np.testing.assert_allclose(abs(q[:3].numpy() @ n), 1.0, atol=1e-8)


def test_matrix_to_quaternion_keeps_batch_shape():
    R = _random_rotations(6).reshape(2, 3, 3, 3)
    assert g.matrix_to_quaternion(R).shape == (2, 3, 4)


def test_quaternion_errors():
    with pytest.raises(ValueError, match=r"q: expected \(\.\.\., 4\) quaternions"):
        g.quaternion_to_matrix(torch.zeros(3))
    with pytest.raises(ValueError, match="zero-norm quaternion"):
        g.quaternion_to_matrix(torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"R: expected \(\.\.\., 3, 3\)"):
        g.matrix_to_quaternion(torch.eye(4))


# ----------------------------------------------------------------------------- intrinsics


def _ramp(h: int, w: int) -> tuple[np.ndarray, callable]:
    f = lambda u, v: 0.37 * u + 1.3 * v + 5.0  # noqa: E731 - a linear image: bilinear resampling is exact
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return f(u, v).astype(np.float32), f


@pytest.mark.parametrize("new_size", [(75, 100), (45, 64), (300, 400), (120, 50)])
def test_resize_intrinsics_matches_cv2_resize(new_size):
    """Pixel (u', v') of the resized image shows what the old image shows where K' ray hits it under K."""
    h, w = 120, 160
    K = np.array([[150.0, 0.0, 77.3], [0.0, 140.0, 61.9], [0.0, 0.0, 1.0]])
    img, f = _ramp(h, w)
    h2, w2 = new_size
    K2 = g.resize_intrinsics(K, (h, w), (h2, w2))
    small = cv2.resize(img, (w2, h2), interpolation=cv2.INTER_LINEAR)
    v2, u2 = np.mgrid[0:h2, 0:w2].astype(np.float64)
    rays = np.stack([u2, v2, np.ones_like(u2)], -1) @ np.linalg.inv(K2).T  # any depth: the ray suffices
    uvw = rays @ K.T
    u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)  # cv2 clamps at the border
    assert inside.mean() > 0.9
    np.testing.assert_allclose(small[inside], f(u, v)[inside], atol=2e-3)
    np.testing.assert_allclose(np.diag(K2)[:2], [150.0 * w2 / w, 140.0 * h2 / h])


def test_resize_intrinsics_matches_interpolate_align_corners_false():
    h, w, h2, w2 = 12, 16, 9, 20
    img, f = _ramp(h, w)
    K = torch.tensor([[30.0, 0, 7.5], [0, 25.0, 5.5], [0, 0, 1]], dtype=torch.float64)
    K2 = g.resize_intrinsics(K, (h, w), (h2, w2))
    assert isinstance(K2, torch.Tensor)
    out = F.interpolate(torch.from_numpy(img)[None, None].double(), size=(h2, w2), mode="bilinear", align_corners=False)
    uv = g.project(g.backproject(torch.ones(1, 1, h2, w2, dtype=torch.float64), K2[None]), K[None])[0]
    u, v = uv[0].numpy(), uv[1].numpy()
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    np.testing.assert_allclose(out[0, 0].numpy()[inside], f(u, v)[inside], atol=1e-9)


def test_resize_intrinsics_point_projection_equals_blob_centroid():
    """A point rendered as a blob at its projection, box-downsampled 2x, has its centroid at K' x."""
    h, w = 64, 96
    K = np.array([[80.0, 0.0, 47.5], [0.0, 80.0, 31.5], [0.0, 0.0, 1.0]])
    X = np.array([0.31, -0.17, 2.0])
    u0, v0 = (K @ X)[:2] / X[2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    blob = np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * 2.0**2)).astype(np.float32)
    small = cv2.resize(blob, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    v2, u2 = np.mgrid[0 : h // 2, 0 : w // 2].astype(np.float64)
    centroid = np.array([(small * u2).sum(), (small * v2).sum()]) / small.sum()
    K2 = g.resize_intrinsics(K, (h, w), (h // 2, w // 2))
    np.testing.assert_allclose(centroid, (K2 @ X)[:2] / X[2], atol=1e-4)
    np.testing.assert_allclose(centroid, [(u0 + 0.5) / 2 - 0.5, (v0 + 0.5) / 2 - 0.5], atol=1e-4)


def test_resize_intrinsics_identity_and_batch():
    K = torch.tensor(K_NP).expand(3, 3, 3)
    torch.testing.assert_close(g.resize_intrinsics(K, (80, 100), (80, 100)), K)
    assert g.resize_intrinsics(K, (80, 100), (40, 50)).shape == (3, 3, 3)
    with pytest.raises(ValueError, match="sizes must be positive"):
        g.resize_intrinsics(K_NP, (80, 100), (0, 50))


def test_crop_intrinsics_matches_array_slicing():
    h, w, top, left = 40, 60, 7, 11
    img, f = _ramp(h, w)
    crop = img[top:, left:]
    for K in (K_NP, torch.tensor(K_NP)):
        K2 = np.asarray(g.crop_intrinsics(K, top=top, left=left))
        X = np.array([0.2, -0.1, 1.5])
        u0, v0 = (K_NP @ X)[:2] / X[2]
        u1, v1 = (K2 @ X)[:2] / X[2]
        assert (u1, v1) == pytest.approx((u0 - left, v0 - top))
        np.testing.assert_allclose(K2[[0, 1], [0, 1]], K_NP[[0, 1], [0, 1]])
    v, u = np.mgrid[0 : h - top, 0 : w - left]
    np.testing.assert_allclose(crop, f(u + left, v + top), rtol=1e-6)
    assert K_NP[0, 2] == 50.0  # input untouched


@pytest.mark.parametrize(
    ("K", "size", "match"),
    [
        ([[100, 0, 50], [0, 80, 40], [0, 0, 2]], None, "not a pinhole matrix"),
        ([[100, 0, 50], [1, 80, 40], [0, 0, 1]], None, "not a pinhole matrix"),
        ([[0, 0, 50], [0, 80, 40], [0, 0, 1]], None, "focal lengths must be positive"),
        ([[100, 0, 50], [0, -80, 40], [0, 0, 1]], None, "focal lengths must be positive"),
        ([[np.nan, 0, 50], [0, 80, 40], [0, 0, 1]], None, "NaN or inf"),
        ([[100, 0, 50], [0, 80, np.inf], [0, 0, 1]], None, "NaN or inf"),
        ([[100, 0, 50], [0, 80, 40], [0, 0, 1]], (40, 30), r"principal point .* outside a 30x40 image"),
        ([[100, 0, -1], [0, 80, 40], [0, 0, 1]], (100, 100), "principal point"),
        (np.eye(4), None, r"expected a \(3, 3\) or \(B, 3, 3\) intrinsics matrix"),
    ],
)
def test_validate_intrinsics_errors(K, size, match):
    with pytest.raises(ValueError, match=match):
        g.validate_intrinsics(np.array(K, dtype=np.float64), image_size=size)


def test_validate_intrinsics_accepts_tensors_batches_and_skew():
    g.validate_intrinsics(torch.tensor(K_NP).expand(2, 3, 3), image_size=(80, 100))
    g.validate_intrinsics(np.array([[100, 2.0, 50], [0, 80, 40], [0, 0, 1]]), image_size=(80, 100))


# ----------------------------------------------------------------------------- LiDAR -> sparse depth

H, W = 6, 8
K_SMALL = np.array([[10.0, 0.0, 3.5], [0.0, 10.0, 2.5], [0.0, 0.0, 1.0]])


def _point_at(u: float, v: float, z: float) -> np.ndarray:
    """Camera-frame point that projects to (u, v) under K_SMALL at depth z."""
    return np.array([(u - 3.5) * z / 10.0, (v - 2.5) * z / 10.0, z])


def _sparse(points, T=None, K=K_SMALL, size=(H, W), **kw) -> np.ndarray:
    T = np.eye(4) if T is None else T
    return g.lidar_to_sparse_depth(np.asarray(points, dtype=np.float64), T, K, size, **kw)


def test_lidar_to_sparse_depth_hand_computed_pixel():
    d = _sparse([_point_at(2.0, 4.0, 3.0)])
    assert d.dtype == np.float32 and d.shape == (H, W)
    assert d[4, 2] == pytest.approx(3.0)
    assert np.count_nonzero(d) == 1


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_zbuffer_keeps_nearest_regardless_of_order(order):
    pts = [_point_at(5.0, 1.0, 2.0), _point_at(5.2, 0.9, 7.0)]  # both round to pixel (5, 1)
    d = _sparse([pts[i] for i in order])
    assert d[1, 5] == pytest.approx(2.0)
    assert np.count_nonzero(d) == 1


def test_zbuffer_many_points_per_pixel_random_order():
    rng = np.random.default_rng(0)
    z = rng.uniform(1, 20, size=50)
    pts = np.stack([_point_at(3 + rng.uniform(-0.4, 0.4), 2 + rng.uniform(-0.4, 0.4), zi) for zi in z])
    d = _sparse(pts)
    assert d[2, 3] == pytest.approx(z.min())
    assert np.count_nonzero(d) == 1


def test_points_behind_or_on_camera_are_dropped():
    behind = _point_at(3.0, 2.0, 1.0) * np.array([1, 1, -1])  # would land inside the image if mirrored
    on_plane = np.array([0.0, 0.0, 0.0])
    too_close = _point_at(3.0, 2.0, 5e-4)
    assert np.count_nonzero(_sparse([behind, on_plane, too_close])) == 0
    assert np.count_nonzero(_sparse([too_close], min_depth=1e-4)) == 1


@pytest.mark.parametrize(
    ("u", "v", "pixel"),
    [
        (3.49, 2.0, (2, 3)),
        (2.51, 2.0, (2, 3)),
        (3.0, 2.49, (2, 3)),
        (3.0, 1.51, (2, 3)),
        (3.51, 2.0, (2, 4)),
        (3.0, 2.51, (3, 3)),
        (-0.49, 0.0, (0, 0)),
        (W - 0.51, H - 0.51, (H - 1, W - 1)),
        (-0.51, 0.0, None),
        (W - 0.49, 0.0, None),
        (0.0, H - 0.49, None),
    ],
)
def test_nearest_pixel_centre_rounding(u, v, pixel):
    d = _sparse([_point_at(u, v, 2.0)])
    if pixel is None:
        assert np.count_nonzero(d) == 0
    else:
        assert np.flatnonzero(d).tolist() == [pixel[0] * W + pixel[1]]


def test_lidar_to_sparse_depth_applies_extrinsics():
    R, _ = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.1, 0.2]
    X_cam = _point_at(4.0, 3.0, 5.0)
    X_lidar = R.T @ (X_cam - T[:3, 3])
    extra = np.r_[X_lidar, 0.7]  # a reflectance column is ignored
    d = _sparse([extra], T=T)
    assert d[3, 4] == pytest.approx(5.0, rel=1e-6)
    assert np.count_nonzero(d) == 1


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_lidar_to_sparse_depth_ignores_non_finite_points():
    d = _sparse([[np.nan, 0, 1], [0, np.inf, 2], _point_at(1.0, 1.0, 2.0)])
    assert np.count_nonzero(d) == 1 and d[1, 1] == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((4, 2))}, r"points: expected an \(N, 3\) array"),
        ({"T_cam_lidar": np.eye(3)}, r"T_cam_lidar: expected a finite \(4, 4\) rigid transform"),
        ({"T_cam_lidar": np.full((4, 4), np.nan)}, "T_cam_lidar"),
        ({"T_cam_lidar": 2 * np.eye(4)}, "last row"),
        ({"K": np.diag([10.0, 10.0, 2.0])}, "not a pinhole matrix"),
        ({"image_size": (0, 8)}, r"image_size: expected positive \(H, W\)"),
    ],
)
def test_lidar_to_sparse_depth_errors(kwargs, match):
    args = {"points": np.ones((3, 3)), "T_cam_lidar": np.eye(4), "K": K_SMALL, "image_size": (H, W)} | kwargs
    with pytest.raises(ValueError, match=match):
        g.lidar_to_sparse_depth(**args)


def test_accumulate_sweeps_hand_computed():
    a = np.array([[1.0, 0, 0], [0, 1, 0]])
    b = np.array([[0.0, 0, 1, 0.5]])  # with a reflectance column
    T_a = np.eye(4)
    T_b = np.eye(4)
    T_b[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 deg about z
    T_b[:3, 3] = [10, 20, 30]
    out = g.accumulate_sweeps([a, b], [T_a, T_b])
    np.testing.assert_allclose(out, [[1, 0, 0], [0, 1, 0], [10, 20, 31]])
    assert out.dtype == np.float64


def test_accumulate_sweeps_static_point_seen_from_two_poses_coincides():
    rng = np.random.default_rng(0)
    X_w = rng.normal(size=(20, 3))
    poses = []
    for _ in range(3):
        R, _ = cv2.Rodrigues(rng.normal(size=3) * 0.3)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        poses.append(T)  # T_world_lidar_i
    sweeps = [(X_w - T[:3, 3]) @ T[:3, :3] for T in poses]  # X_i = R^T (X_w - t)
    T_ref = [np.linalg.inv(poses[0]) @ T for T in poses]
    out = g.accumulate_sweeps(sweeps, T_ref).reshape(3, 20, 3)
    for i in range(3):
        np.testing.assert_allclose(out[i], sweeps[0], atol=1e-12)


def test_accumulate_sweeps_errors():
    with pytest.raises(ValueError, match="2 sweeps but 1 poses"):
        g.accumulate_sweeps([np.zeros((1, 3))] * 2, [np.eye(4)])
    with pytest.raises(ValueError, match="no sweeps given"):
        g.accumulate_sweeps([], [])
    with pytest.raises(ValueError, match=r"sweeps\[1\]: expected an \(N, 3\) array"):
        g.accumulate_sweeps([np.zeros((1, 3)), np.zeros(3)], [np.eye(4)] * 2)
    with pytest.raises(ValueError, match=r"T_ref_sweeps\[0\]"):
        g.accumulate_sweeps([np.zeros((1, 3))], [np.eye(3)])


# ----------------------------------------------------------------------------- sample_sparse


def _dense(seed: int = 0, shape=(30, 40), invalid: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.5, 10, size=shape).astype(np.float32)
    d[rng.random(shape) < invalid] = 0.0
    return d


@pytest.mark.parametrize("n", [0, 1, 200, 500])
def test_sample_sparse_exact_count_and_values(n):
    d = _dense()
    d[0, :5] = np.nan  # never sampled
    s = g.sample_sparse(d, n, seed=0)
    assert s.dtype == np.float32 and s.shape == d.shape
    assert np.count_nonzero(s) == n
    kept = s > 0
    np.testing.assert_array_equal(s[kept], d[kept])
    assert np.isfinite(s).all()


def test_sample_sparse_all_valid_pixels():
    d = _dense()
    n = int(np.count_nonzero(d))
    np.testing.assert_array_equal(g.sample_sparse(d, n, seed=3), d)


def test_sample_sparse_determinism_and_seeds():
    d = _dense()
    a, b = g.sample_sparse(d, 200, seed=7), g.sample_sparse(d, 200, seed=7)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a > 0, g.sample_sparse(d, 200, seed=8) > 0)
    gen_a, gen_b = np.random.default_rng(7), np.random.default_rng(7)
    np.testing.assert_array_equal(g.sample_sparse(d, 50, gen_a), g.sample_sparse(d, 50, gen_b))


def test_sample_sparse_is_uniform_over_valid_pixels():
    d = _dense(shape=(6, 8), invalid=0.25)
    valid = d > 0
    counts = np.zeros(d.shape)
    rng = np.random.default_rng(0)
    draws, n = 2000, 8
    for _ in range(draws):
        counts += g.sample_sparse(d, n, rng) > 0
    assert counts[~valid].sum() == 0
    expected = draws * n / valid.sum()
    p = n / valid.sum()
    sd = math.sqrt(draws * p * (1 - p))
    assert np.abs(counts[valid] - expected).max() < 5 * sd


def test_sample_sparse_errors():
    d = _dense(shape=(4, 4), invalid=0.5)
    nvalid = int(np.count_nonzero(d))
    with pytest.raises(ValueError, match=rf"asked for n={nvalid + 1} samples but depth has only {nvalid} valid pixels"):
        g.sample_sparse(d, nvalid + 1, seed=0)
    with pytest.raises(ValueError, match=r"depth: expected an \(H, W\) depth map"):
        g.sample_sparse(d[None], 1, seed=0)
    with pytest.raises(ValueError, match="n: expected a non-negative integer"):
        g.sample_sparse(d, -1, seed=0)
    with pytest.raises(ValueError, match="n: expected a non-negative integer"):
        g.sample_sparse(d, 2.5, seed=0)
