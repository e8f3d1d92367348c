"""Camera geometry: pinhole back-projection and projection, poses, intrinsics, LiDAR -> sparse depth.
Notebook: 01_lidar_projection.

Conventions (see ``docs/conventions.md``):

* Camera frame: OpenCV -- x right, y down, z forward. Units: metres.
* Pixel ``(u, v)`` = (column, row); the centre of the top-left pixel is ``(0, 0)``.
* A pose ``T_a_b`` (4x4) maps points from frame ``b`` into frame ``a``: ``X_a = T_a_b @ X_b``.
* Torch functions are batched and differentiable; NumPy functions work at the I/O boundary.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "check_shape",
    "pixel_grid",
    "backproject",
    "project",
    "transform_points",
    "inverse_pose",
    "compose",
    "relative_pose",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "make_pose",
    "resize_intrinsics",
    "crop_intrinsics",
    "validate_intrinsics",
    "lidar_to_sparse_depth",
    "zbuffer_scatter",
    "resize_sparse_depth",
    "accumulate_sweeps",
    "sample_sparse",
]


# ----------------------------------------------------------------------------- validation


def check_shape(x: Tensor, shape: Sequence[int | str], name: str) -> None:
    """Raise ``ValueError`` unless ``x`` is a tensor whose shape matches ``shape``.

    ``shape`` entries are ints (must match) or strings (any size, e.g. ``"B"``); the message names the
    argument ``name``, the expected and the actual shape. Every public entry point that takes tensors
    checks them with this one function (``warp``, ``losses``, ``sparse_conv``, ``pac``, ``model``).

    >>> check_shape(torch.zeros(2, 1, 4, 5), ["B", 1, "H", "W"], "depth")  # passes silently
    >>> check_shape(torch.zeros(2, 3, 4, 5), ["B", 1, "H", "W"], "depth")
    Traceback (most recent call last):
    ...
    ValueError: depth: expected shape (B, 1, H, W), got (2, 3, 4, 5)
    """
    want = "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    if not isinstance(x, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {want}, got {type(x).__name__}")
    ok = x.dim() == len(shape) and all(isinstance(s, str) or x.shape[i] == s for i, s in enumerate(shape))
    if not ok:
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


def _check_batch(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{name_a} has batch size {a.shape[0]} but {name_b} has {b.shape[0]}")


# ----------------------------------------------------------------------------- pinhole camera


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Homogeneous pixel coordinates of every pixel centre.

    Returns:
        (3, H, W): rows ``u`` (column index), ``v`` (row index) and ``1``.

    Convention: the centre of the top-left pixel is ``(0, 0)``.

    >>> pixel_grid(2, 3).shape
    torch.Size([3, 2, 3])
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """Lift every pixel to a 3-D point in the camera frame.

    .. math:: X = D(u, v) \\, K^{-1} [u, v, 1]^T

    Args:
        depth: (B, 1, H, W) depth in metres (z along the optical axis, not ray length).
        K: (B, 3, 3) intrinsics for this image size.

    Returns:
        (B, 3, H, W) points ``(x, y, z)`` in the camera frame, metres.

    Convention: pixel centres at integer coordinates, OpenCV camera frame.

    >>> backproject(torch.ones(2, 1, 4, 5), torch.eye(3).expand(2, 3, 3)).shape
    torch.Size([2, 3, 4, 5])
    """
    check_shape(depth, ["B", 1, "H", "W"], "depth")
    check_shape(K, ["B", 3, 3], "K")
    _check_batch("depth", depth, "K", K)
    b, _, h, w = depth.shape
    pix = pixel_grid(h, w, dtype=depth.dtype, device=depth.device).reshape(1, 3, h * w)  # 1x3xHW
    rays = torch.linalg.inv(K.to(depth.dtype)) @ pix  # Bx3xHW
    return (rays * depth.reshape(b, 1, h * w)).reshape(b, 3, h, w)


def project(points: Tensor, K: Tensor, eps: float = 1e-6) -> Tensor:
    """Project camera-frame points to pixel coordinates.

    .. math:: (u, v) = (f_x x / z + c_x, \\; f_y y / z + c_y)

    Args:
        points: (B, 3, H, W) points in the camera frame (metres).
        K: (B, 3, 3) intrinsics.
        eps: ``z`` is clamped to at least ``eps`` before division, so points behind the camera give
            finite (meaningless) coordinates; test ``points[:, 2] > 0`` to know which are valid.

    Returns:
        (B, 2, H, W) pixel coordinates ``(u, v)``.

    >>> project(torch.ones(2, 3, 4, 5), torch.eye(3).expand(2, 3, 3)).shape
    torch.Size([2, 2, 4, 5])
    """
    check_shape(points, ["B", 3, "H", "W"], "points")
    check_shape(K, ["B", 3, 3], "K")
    _check_batch("points", points, "K", K)
    b, _, h, w = points.shape
    cam = K.to(points.dtype) @ points.reshape(b, 3, h * w)  # Bx3xHW
    uv = cam[:, :2] / cam[:, 2:3].clamp(min=eps)
    return uv.reshape(b, 2, h, w)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply a rigid transform: ``X_a = R X_b + t`` for ``T = T_a_b``.

    Args:
        T: (B, 4, 4) pose ``T_a_b``.
        points: (B, 3, H, W) points in frame ``b``.

    Returns:
        (B, 3, H, W) points in frame ``a``.

    >>> transform_points(torch.eye(4)[None], torch.ones(1, 3, 4, 5)).shape
    torch.Size([1, 3, 4, 5])
    """
    check_shape(T, ["B", 4, 4], "T")
    check_shape(points, ["B", 3, "H", "W"], "points")
    _check_batch("T", T, "points", points)
    b, _, h, w = points.shape
    T = T.to(points.dtype)
    out = T[:, :3, :3] @ points.reshape(b, 3, h * w) + T[:, :3, 3:]
    return out.reshape(b, 3, h, w)


# ----------------------------------------------------------------------------- poses


def _check_pose(T: Tensor, name: str) -> None:
    if not isinstance(T, Tensor) or T.shape[-2:] != (4, 4):
        got = tuple(T.shape) if isinstance(T, Tensor) else type(T).__name__
        raise ValueError(f"{name}: expected a (..., 4, 4) pose tensor, got {got}")


def inverse_pose(T: Tensor) -> Tensor:
    """Invert rigid transforms: ``T_b_a = inverse_pose(T_a_b)``, using ``R^T`` and ``-R^T t``.

    Args:
        T: (..., 4, 4) rigid transforms.

    Returns:
        (..., 4, 4) inverses.

    >>> inverse_pose(torch.eye(4).expand(2, 7, 4, 4)).shape
    torch.Size([2, 7, 4, 4])
    """
    _check_pose(T, "T")
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def compose(T_a_b: Tensor, T_b_c: Tensor) -> Tensor:
    """Chain transforms: ``T_a_c = T_a_b @ T_b_c``. Shapes (..., 4, 4), broadcast."""
    _check_pose(T_a_b, "T_a_b")
    _check_pose(T_b_c, "T_b_c")
    return T_a_b @ T_b_c


def relative_pose(T_w_a: Tensor, T_w_b: Tensor) -> Tensor:
    """Relative pose between two camera-to-world poses: ``T_a_b = T_w_a^{-1} T_w_b``.

    With ``a`` the source and ``b`` the target frame this gives the paper's ``T_{t->s}`` = ``T_s_t``
    (maps target-frame points into the source frame).
    """
    return compose(inverse_pose(T_w_a), T_w_b)


def make_pose(R: Tensor, t: Tensor) -> Tensor:
    """Assemble (..., 4, 4) poses from rotations (..., 3, 3) and translations (..., 3)."""
    if R.shape[-2:] != (3, 3) or t.shape[-1] != 3 or R.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"make_pose: expected R (...,3,3) and t (...,3), got {tuple(R.shape)} and {tuple(t.shape)}")
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions ``(qx, qy, qz, qw)`` (TUM order, Hamilton) to rotation matrices.

    Args:
        q: (..., 4). Normalised here; a zero-norm quaternion is an error.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"q: expected (..., 4) quaternions (qx, qy, qz, qw), got {tuple(q.shape)}")
    norm = q.norm(dim=-1, keepdim=True)
    if bool((norm < 1e-12).any()):
        raise ValueError("q: zero-norm quaternion")
    x, y, z, w = (q / norm).unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) to unit quaternions ``(qx, qy, qz, qw)`` with ``qw >= 0``.

    Uses the numerically stable branch on the largest of ``(trace, R00, R11, R22)`` (Shepperd).
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected (..., 3, 3), got {tuple(R.shape)}")
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    s01, s02, s12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]  # symmetric parts
    d10, d02, d21 = m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] - m[:, 2, 0], m[:, 2, 1] - m[:, 1, 2]  # antisymmetric
    # Four candidate (unnormalised) quaternions, each well conditioned when its pivot is large.
    cands = torch.stack(
        [
            torch.stack([d21, d02, d10, 1 + m00 + m11 + m22], -1),
            torch.stack([1 + m00 - m11 - m22, s01, s02, d21], -1),
            torch.stack([s01, 1 - m00 + m11 - m22, s12, d02], -1),
            torch.stack([s02, s12, 1 - m00 - m11 + m22, d10], -1),
        ],
        dim=1,
    )  # Nx4x4
    pivot = torch.stack([m00 + m11 + m22, m00, m11, m22], -1).argmax(-1)
    q = cands[torch.arange(m.shape[0]), pivot]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, 3:] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


# ----------------------------------------------------------------------------- intrinsics


def validate_intrinsics(K: np.ndarray | Tensor, name: str = "K", image_size: tuple[int, int] | None = None) -> None:
    """Raise ``ValueError`` unless ``K`` is a finite pinhole matrix ``[[fx,s,cx],[0,fy,cy],[0,0,1]]``.

    Args:
        K: (3, 3) or (B, 3, 3).
        image_size: optional ``(H, W)``; then the principal point must lie inside the image.
    """
    k = K.detach().cpu().numpy() if isinstance(K, Tensor) else np.asarray(K)
    if k.shape[-2:] != (3, 3) or k.ndim not in (2, 3):
        raise ValueError(f"{name}: expected a (3, 3) or (B, 3, 3) intrinsics matrix, got shape {k.shape}")
    k = k.reshape(-1, 3, 3)
    if not np.isfinite(k).all():
        raise ValueError(f"{name}: intrinsics contain NaN or inf")
    if not (np.allclose(k[:, 2], [0, 0, 1]) and np.allclose(k[:, 1, 0], 0)):
        raise ValueError(f"{name}: not a pinhole matrix; expected rows [fx s cx], [0 fy cy], [0 0 1], "
                         f"got {k[0].tolist()}")
    if (k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any():
        raise ValueError(f"{name}: focal lengths must be positive (pixels), got fx={k[:, 0, 0]}, fy={k[:, 1, 1]}")
    if image_size is not None:
        h, w = image_size
        cx, cy = k[:, 0, 2], k[:, 1, 2]
        if ((cx < 0) | (cx > w) | (cy < 0) | (cy > h)).any():
            raise ValueError(
                f"{name}: principal point (cx={cx.tolist()}, cy={cy.tolist()}) lies outside a {w}x{h} image; "
                "are these intrinsics for another image size?"
            )


def _float_copy(K: Tensor | np.ndarray) -> Tensor | np.ndarray:
    """A floating-point copy of ``K``: a tensor keeps its float dtype (integers become float64), arrays float64."""
    if isinstance(K, Tensor):
        return K.clone() if K.is_floating_point() else K.double()
    return np.array(K, dtype=np.float64, copy=True)


def resize_intrinsics(K: Tensor | np.ndarray, old_size: tuple[int, int], new_size: tuple[int, int]):
    """Intrinsics after resizing an image from ``old_size`` to ``new_size`` (both ``(H, W)``).

    .. math:: f_x' = s_x f_x, \\quad c_x' = s_x (c_x + 0.5) - 0.5, \\quad s_x = W'/W \\; (\\text{same for } y)

    The ``+0.5 / -0.5`` keeps pixel *centres* at integer coordinates: it is exactly the geometry of
    ``cv2.resize`` and ``F.interpolate(..., align_corners=False)``, which align pixel *corners*.

    Args:
        K: (..., 3, 3) tensor or array.

    Returns:
        The same type and shape as ``K``.
    """
    (h, w), (h2, w2) = old_size, new_size
    if min(h, w, h2, w2) <= 0:
        raise ValueError(f"resize_intrinsics: sizes must be positive, got {old_size} -> {new_size}")
    sx, sy = w2 / w, h2 / h
    K2 = _float_copy(K)
    K2[..., 0, 0] = K[..., 0, 0] * sx
    K2[..., 0, 1] = K[..., 0, 1] * sx
    K2[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 1] = K[..., 1, 1] * sy
    K2[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K2


def crop_intrinsics(K: Tensor | np.ndarray, top: int, left: int):
    """Intrinsics after cropping ``image[top:, left:]``: ``c_x' = c_x - left``, ``c_y' = c_y - top``."""
    K2 = _float_copy(K)
    K2[..., 0, 2] = K[..., 0, 2] - left
    K2[..., 1, 2] = K[..., 1, 2] - top
    return K2


# ----------------------------------------------------------------------------- LiDAR -> sparse depth


def _as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"{name}: expected an (N, 3) array of x, y, z in metres, got shape {p.shape}")
    return p[:, :3].astype(np.float64)


def _as_transform(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: expected a finite (4, 4) rigid transform with last row [0 0 0 1], got {T.shape}")
    return T


def lidar_to_sparse_depth(
    points: np.ndarray,
    T_cam_lidar: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    min_depth: float = 1e-3,
) -> np.ndarray:
    """Project a LiDAR point cloud into a sparse depth image with a z-buffer.

    Each point ``X_l`` goes to the camera frame ``X_c = T_cam_lidar X_l``; points with
    ``z <= min_depth`` (behind or on the camera) are dropped; the rest land on the pixel whose centre is
    nearest to ``(u, v) = (fx x/z + cx, fy y/z + cy)``, i.e. ``(floor(u + 0.5), floor(v + 0.5))``;
    where several points hit one pixel the **nearest** (smallest ``z``) is kept.

    Args:
        points: (N, 3) or (N, >=3) LiDAR points in the LiDAR frame, metres (extra columns such as
            reflectance are ignored).
        T_cam_lidar: (4, 4) LiDAR-to-camera transform.
        K: (3, 3) camera intrinsics for ``image_size``.
        image_size: ``(H, W)``.
        min_depth: points closer than this (metres, along z) are dropped.

    Returns:
        (H, W) float32 depth in metres, 0 where no point landed.
    """
    p = _as_points(points)
    T = _as_transform(T_cam_lidar, "T_cam_lidar")
    validate_intrinsics(K)
    h, w = (int(s) for s in image_size)
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size: expected positive (H, W), got {image_size}")
    with np.errstate(invalid="ignore", over="ignore"):
        cam = p @ T[:3, :3].T + T[:3, 3]
    cam = cam[np.isfinite(cam).all(axis=1) & (cam[:, 2] > min_depth)]
    z = cam[:, 2]
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    u = np.floor(uvw[:, 0] / z + 0.5).astype(np.int64)
    v = np.floor(uvw[:, 1] / z + 0.5).astype(np.int64)
    return zbuffer_scatter(u, v, z, (h, w))


def zbuffer_scatter(u: np.ndarray, v: np.ndarray, z: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Scatter depths onto integer pixels, keeping the nearest where several land on one pixel.

    Args:
        u, v: (N,) integer pixel columns and rows (any out of the image are dropped).
        z: (N,) depths in metres (> 0).
        image_size: ``(H, W)``.

    Returns:
        (H, W) float32 depth, 0 where nothing landed.
    """
    h, w = image_size
    u, v, z = np.asarray(u), np.asarray(v), np.asarray(z)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat, z = v[inside].astype(np.int64) * w + u[inside], z[inside]
    order = np.lexsort((z, flat))  # by pixel, then nearest first
    flat, z = flat[order], z[order]
    first = np.ones(flat.shape, dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    depth = np.zeros(h * w, dtype=np.float32)
    depth[flat[first]] = z[first]
    return depth.reshape(h, w)


def resize_sparse_depth(sparse: np.ndarray, new_size: tuple[int, int]) -> np.ndarray:
    """Resize a sparse depth map without mixing depths: every measurement moves to its new pixel.

    A measured pixel ``(u, v)`` goes to ``(floor(s_x (u + 0.5)), floor(s_y (v + 0.5)))`` -- the pixel of
    the new grid that contains its centre, the same geometry as :func:`resize_intrinsics` -- and where
    several land on one pixel the nearest is kept. No interpolation, so no depth is ever averaged
    across an edge, and when downscaling almost no measurement is lost.

    Args:
        sparse: (H, W) depth in metres, 0 = none.
        new_size: ``(H', W')``.

    Returns:
        (H', W') float32.
    """
    s = np.asarray(sparse)
    if s.ndim != 2:
        raise ValueError(f"sparse: expected an (H, W) depth map, got shape {s.shape}")
    h2, w2 = (int(x) for x in new_size)
    if h2 <= 0 or w2 <= 0:
        raise ValueError(f"new_size: expected positive (H, W), got {new_size}")
    v, u = np.nonzero(s > 0)
    sx, sy = w2 / s.shape[1], h2 / s.shape[0]
    return zbuffer_scatter(np.floor((u + 0.5) * sx).astype(np.int64), np.floor((v + 0.5) * sy).astype(np.int64),
                           s[v, u], (h2, w2))


def accumulate_sweeps(sweeps: Sequence[np.ndarray], T_ref_sweeps: Sequence[np.ndarray]) -> np.ndarray:
    """Merge several LiDAR sweeps into one cloud in a reference LiDAR frame.

    .. math:: \\mathcal{P}_{ref} = \\bigcup_i T_{ref,i} \\, \\mathcal{P}_i

    The paper accumulates 0.3 s (sparse input) or 1 s (training ground truth) of sweeps. Moving
    objects leave trails in the result; that is the physics, not a bug.

    Args:
        sweeps: sequence of (N_i, 3) (or (N_i, >=3)) point arrays, each in its own LiDAR frame.
        T_ref_sweeps: one (4, 4) transform per sweep, mapping sweep ``i`` into the reference frame
            (``T_ref_lidar_i = inverse(T_world_lidar_ref) @ T_world_lidar_i``).

    Returns:
        (sum N_i, 3) float64 points in the reference frame.
    """
    if len(sweeps) != len(T_ref_sweeps):
        raise ValueError(f"accumulate_sweeps: {len(sweeps)} sweeps but {len(T_ref_sweeps)} poses")
    if len(sweeps) == 0:
        raise ValueError("accumulate_sweeps: no sweeps given")
    out = []
    for i, (p, T) in enumerate(zip(sweeps, T_ref_sweeps)):
        p = _as_points(p, f"sweeps[{i}]")
        T = _as_transform(T, f"T_ref_sweeps[{i}]")
        out.append(p @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(out, axis=0)


def sample_sparse(depth: np.ndarray, n: int, seed: int | np.random.Generator) -> np.ndarray:
    """Keep exactly ``n`` uniformly drawn valid pixels of a dense depth map (NYUv2 protocol).

    Draws ``n`` distinct pixels among those with ``depth > 0`` (finite), without replacement, all
    valid pixels equally likely, so the result has exactly ``n`` non-zero pixels. Deterministic for a
    given integer ``seed``. (Ma et al.'s Bernoulli sampler keeps N only on average and is unseeded.)

    Args:
        depth: (H, W) depth in metres, 0 = invalid.
        n: number of samples to keep (e.g. 200 or 500).
        seed: integer seed or a ``numpy.random.Generator``.

    Returns:
        (H, W) float32 sparse depth with exactly ``n`` non-zero pixels.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) depth map, got shape {d.shape}")
    if int(n) != n or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    valid = np.flatnonzero(np.isfinite(d) & (d > 0))
    if valid.size < n:
        raise ValueError(f"sample_sparse: asked for n={n} samples but depth has only {valid.size} valid pixels")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    keep = rng.choice(valid, size=int(n), replace=False)
    out = np.zeros(d.size, dtype=np.float32)
    out[keep] = d.reshape(-1)[keep]
    return out.reshape(d.shape)
