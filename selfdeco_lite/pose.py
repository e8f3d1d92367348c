"""Relative pose between adjacent frames from keypoints, sparse depth and PnP-RANSAC (notebook 02).

SelfDeco does not learn a pose network: it matches keypoints between the target frame ``t`` and a
source frame ``s``, lifts the target keypoints to 3-D with the target's sparse depth and solves
Perspective-n-Point with RANSAC. The result is metric (the LiDAR fixes the scale).

Pipeline of :func:`estimate_pose`:

1. :func:`selfdeco_lite.keypoints.detect_and_describe` on both images, then
   :func:`selfdeco_lite.keypoints.match_features` (exact mutual nearest neighbours by default; FLANN and
   Lowe's ratio test as options).
2. :func:`lift_keypoints`: each matched target keypoint takes the depth of the nearest valid sparse
   pixel within ``radius`` pixels (default: the long image side / 45) and becomes
   ``X_t = z K^{-1} [u, v, 1]^T``.
3. :func:`pose_from_correspondences`: ``cv2.solvePnPRansac`` (USAC with MAGSAC++ by default, or
   classic RANSAC with EPnP / SQPnP hypotheses), then
   Levenberg-Marquardt refinement (``cv2.solvePnPRefineLM``) on the inliers, then sanity checks.

Failures are explicit: :class:`PoseEstimate` has ``ok=False``, ``T_s_t=None`` and a ``reason``
starting with one of :data:`FAILURE_REASONS`. A failed pose is never replaced by the identity (Ma et
al. 2019's loader does that and also swaps the target in as the source, so such a pair adds a zero loss:
silently dropped rather than flagged; here the photometric term skips it and the count is logged).

:func:`precompute_poses` caches the poses of a whole dataset (``python -m selfdeco_lite poses``) so that
training never recomputes them; :func:`read_pose_cache` reads them back.

Convention: ``T_s_t`` (4, 4) maps target-frame points into the source frame, ``X_s = T_s_t X_t``
(the paper's ``T_{t->s}``); pixels ``(u, v)`` with the top-left pixel centre at ``(0, 0)``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from . import keypoints as kp
from .geometry import validate_intrinsics
from .io import atomic_write, find_sequences, read_sequence

__all__ = [
    "FAILURE_REASONS",
    "RADIUS_DIVISOR",
    "PNP_METHODS",
    "PoseOptions",
    "PoseEstimate",
    "lift_keypoints",
    "pose_uncertainty_px",
    "pose_from_correspondences",
    "estimate_pose_from_features",
    "estimate_pose",
    "rotation_error_deg",
    "translation_error_m",
    "PoseStats",
    "evaluate_poses",
    "pose_cache_path",
    "sequence_fingerprint",
    "precompute_poses",
    "PoseCache",
    "read_pose_cache",
    "add_cli",
    "cli_poses",
]

FAILURE_REASONS = ("too few matches", "too few 3-D points", "too few inliers", "degenerate")
"""Prefixes of :attr:`PoseEstimate.reason`; details (counts, values) follow a colon."""

PNP_METHODS = ("epnp", "sqpnp", "magsac")
"""Robust PnP solvers of :attr:`PoseOptions.pnp`."""

RADIUS_DIVISOR = 45.0
"""Default lifting radius = long image side / this (see :attr:`PoseOptions.radius`)."""

CACHE_FORMAT = "selfdeco_lite.pose_cache"
CACHE_VERSION = 1


# ----------------------------------------------------------------------------- options and result


@dataclass(frozen=True)
class PoseOptions:
    """Every setting of :func:`estimate_pose` (stored in the pose cache, so a cache knows how it was made).

    Matching:
        max_keypoints: keypoints per image (best by score).
        ratio: Lowe's ratio (e.g. 0.8, Lowe 2004); ``None`` (default) disables the test.
        mutual: require mutual nearest neighbours (default; with ``ratio=None`` it keeps 1.5-2x more
            true matches than the ratio test on the real HoloLens frames, and MAGSAC copes with the
            extra outliers).
        exact_matching: exact brute-force nearest neighbours instead of FLANN (default; for a
            thousand XFeat descriptors it is also faster than FLANN).
        detector: extra method-specific options for :func:`~selfdeco_lite.keypoints.detect_and_describe`.

    Lifting to 3-D:
        radius: a target keypoint takes the depth of the nearest valid sparse pixel whose centre lies
            within ``radius`` pixels (Euclidean); without one it is dropped. ``None`` (default): the
            long image side / :data:`RADIUS_DIVISOR` (3.6 px at 160x120, 6 px at 270x180, 14 px at
            640x480), because a LiDAR's samples have a fixed angular spacing, so their pixel spacing
            grows with the image (with 500 sensor samples at 270x180, one per ~100 pixels, the old
            long side / 80 = 3.4 px left most matches without depth).
        max_depth_spread: drop a keypoint when the valid sparse depths within ``radius`` differ by more
            than this fraction, ``(max - min) / min`` (it sits on a depth edge and could take either
            side's depth); ``None`` keeps it.

    PnP-RANSAC (``cv2.solvePnPRansac``, fixed internal seed, so deterministic):
        pnp: the robust solver, one of :data:`PNP_METHODS`: ``"epnp"`` (classic RANSAC, EPnP on minimal
            sets), ``"sqpnp"`` (classic RANSAC, SQPnP hypotheses), ``"magsac"`` (OpenCV's USAC with
            MAGSAC++ scoring and local optimisation, ``cv2.USAC_MAGSAC``).
        ransac_threshold: inlier reprojection error in pixels (of this image size).
        ransac_iterations: maximum number of hypotheses.
        ransac_confidence: stop early once the best model is this likely to be right.
        refine: Levenberg-Marquardt refinement on the inliers (``cv2.solvePnPRefineLM``) and one
            re-selection of the inliers with the refined pose.

    Acceptance (otherwise ``ok=False`` with a reason):
        min_matches: matches after the ratio test.
        min_points_3d: matches whose target keypoint has depth (at least 6).
        min_inliers: inliers of the final pose (in front of the source camera and within
            ``ransac_threshold``).
        min_spread: the inliers' source keypoints, in normalised coordinates ``K^{-1} [u, v, 1]``,
            must have a smallest principal standard deviation of at least this (0.02 is about 1.1
            degrees): a tight cluster or a line of points does not determine a pose.
        max_pose_std_px: the pose's predicted standard deviation, as image motion in pixels, must be
            below this (see :func:`pose_uncertainty_px`): it catches inliers that fit a wrong pose as
            well as the right one, e.g. a strip of points under a textureless ceiling.
        max_translation: metres; a longer translation between two frames is taken as a wrong solution.
        max_rotation_deg: degrees; a larger rotation between two frames is taken as a wrong solution.
    """

    max_keypoints: int = kp.DEFAULT_MAX_KEYPOINTS
    ratio: float | None = None
    mutual: bool = True
    exact_matching: bool = True
    detector: dict = field(default_factory=dict)
    radius: float | None = None
    max_depth_spread: float | None = None
    pnp: str = "magsac"
    ransac_threshold: float = 1.0
    ransac_iterations: int = 1000
    ransac_confidence: float = 0.999
    refine: bool = True
    min_matches: int = 20
    min_points_3d: int = 12
    min_inliers: int = 12
    min_spread: float = 0.02
    max_pose_std_px: float = 1.5
    max_translation: float = 5.0
    max_rotation_deg: float = 45.0

    def __post_init__(self) -> None:
        checks = [
            ("max_keypoints", self.max_keypoints >= 1), ("radius", self.radius is None or self.radius >= 0),
            ("ransac_threshold", self.ransac_threshold > 0), ("ransac_iterations", self.ransac_iterations >= 1),
            ("ransac_confidence", 0 < self.ransac_confidence < 1), ("min_points_3d", self.min_points_3d >= 6),
            ("min_inliers", self.min_inliers >= 4), ("min_matches", self.min_matches >= 0),
            ("min_spread", self.min_spread >= 0), ("max_translation", self.max_translation > 0),
            ("max_pose_std_px", self.max_pose_std_px > 0),
            ("max_rotation_deg", 0 < self.max_rotation_deg <= 180),
            ("max_depth_spread", self.max_depth_spread is None or self.max_depth_spread >= 0),
            ("ratio", self.ratio is None or 0 < self.ratio <= 1), ("pnp", self.pnp in PNP_METHODS),
        ]
        for name, good in checks:
            if not good:
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r} (see PoseOptions)")

    @classmethod
    def make(cls, options: "PoseOptions | None" = None, **overrides) -> "PoseOptions":
        """``options`` (or the defaults) with ``overrides``; an unknown name is a ``ValueError``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown pose option(s) {unknown}; expected some of {sorted(names)}")
        base = asdict(options) if options is not None else {}
        return cls(**{**base, **overrides})

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class PoseEstimate:
    """Result of :func:`estimate_pose` / :func:`pose_from_correspondences`.

    Attributes:
        T_s_t: (4, 4) float64 target -> source pose when ``ok``, else ``None`` (never a fake identity).
        ok: whether the pose passed every check.
        n_matches: matches after the ratio / mutual test.
        n_points_3d: matches whose target keypoint got a depth.
        n_inliers: inliers of the final pose (0 when RANSAC failed).
        reason: ``""`` when ok, else ``"<one of FAILURE_REASONS>: details"``.
        reproj_error_px: median reprojection error of the inliers (NaN without a pose).
        pose_std_px: predicted pose uncertainty as image motion (:func:`pose_uncertainty_px`; NaN
            without a pose).
        inliers: indices into the 3-D correspondences of the final inliers (empty without a pose).
    """

    T_s_t: np.ndarray | None
    ok: bool
    n_matches: int
    n_points_3d: int
    n_inliers: int
    reason: str = ""
    reproj_error_px: float = float("nan")
    pose_std_px: float = float("nan")
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64), repr=False)


def _fail(reason: str, n_matches: int, n_points_3d: int, n_inliers: int = 0, **kw) -> PoseEstimate:
    return PoseEstimate(None, False, int(n_matches), int(n_points_3d), int(n_inliers), reason, **kw)


# ----------------------------------------------------------------------------- 2-D -> 3-D


def lift_keypoints(uv: np.ndarray, sparse: np.ndarray, K: np.ndarray, radius: float = 2.0,
                   max_depth_spread: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lift sub-pixel keypoints to 3-D with the nearest valid sparse-depth pixel.

    Keypoint ``(u, v)`` takes the depth ``z`` of the valid sparse pixel whose centre ``(i, j)``
    minimises ``sqrt((i - u)^2 + (j - v)^2) <= radius`` (ties: the first in row-major window order;
    the pixel containing the keypoint always qualifies, so ``radius=0`` reads just that pixel)
    and becomes

    .. math:: X = z \\, K^{-1} [u, v, 1]^T

    at the keypoint's own sub-pixel position (only the depth is borrowed). With
    ``max_depth_spread`` a keypoint whose valid neighbours within ``radius`` span
    ``(z_max - z_min) / z_min`` above that value is dropped: it lies on a depth edge.

    Args:
        uv: (N, 2) float keypoints ``(u, v)``.
        sparse: (H, W) float sparse depth in metres, 0 = none.
        K: (3, 3) intrinsics of this image size.
        radius: search radius in pixels (0: only the pixel the keypoint falls in).

    Returns:
        ``points`` (N, 3) float64 in the camera frame (NaN where not valid) and ``valid`` (N,) bool.

    Convention: pixel centres at integer coordinates; OpenCV camera frame.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(uv).all():
        raise ValueError("uv: keypoints contain NaN or inf")
    d = np.asarray(sparse)
    if d.ndim != 2:
        raise ValueError(f"sparse: expected an (H, W) depth map in metres, got shape {d.shape}")
    validate_intrinsics(K)
    if radius < 0:
        raise ValueError(f"radius: expected >= 0 pixels, got {radius}")
    n, (h, w) = len(uv), d.shape
    r = int(np.ceil(radius + 0.5))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1].reshape(2, 1, -1)
    base = np.floor(uv + 0.5).astype(np.int64)
    cu, cv = base[:, :1] + dx[0], base[:, 1:] + dy[0]  # (N, M) candidate pixel centres
    inside = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
    z = np.where(inside, d[np.clip(cv, 0, h - 1), np.clip(cu, 0, w - 1)], 0.0).astype(np.float64)
    dist = np.hypot(cu - uv[:, :1], cv - uv[:, 1:])
    ok = inside & np.isfinite(z) & (z > 0) & ((dist <= radius + 1e-9) | ((dx == 0) & (dy == 0)))
    best = np.argmin(np.where(ok, dist, np.inf), axis=1) if n else np.zeros(0, dtype=np.int64)
    valid = ok.any(axis=1) if n else np.zeros(0, dtype=bool)
    zb = z[np.arange(n), best]
    if max_depth_spread is not None and n:
        zmin = np.where(ok, z, np.inf).min(axis=1)
        zmax = np.where(ok, z, -np.inf).max(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            valid &= (zmax - zmin) <= max_depth_spread * zmin
    rays = np.concatenate([uv, np.ones((n, 1))], axis=1) @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    points = np.where(valid[:, None], rays * zb[:, None], np.nan)
    return points, valid


# ----------------------------------------------------------------------------- PnP


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _reprojection(pts3d: np.ndarray, pts2d: np.ndarray, K: np.ndarray, rvec, tvec) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection errors (px) and source-frame depths of every correspondence under ``(rvec, tvec)``."""
    R, _ = cv2.Rodrigues(rvec)
    z = (pts3d @ R.T + tvec.reshape(1, 3))[:, 2]
    proj, _ = cv2.projectPoints(pts3d, rvec, tvec, K, None)
    return np.linalg.norm(proj.reshape(-1, 2) - pts2d, axis=1), z


def _spread(pts2d: np.ndarray, K: np.ndarray) -> float:
    """Smallest principal standard deviation of points in normalised image coordinates ``K^{-1} x``."""
    xn = (np.concatenate([pts2d, np.ones((len(pts2d), 1))], 1) @ np.linalg.inv(K).T)[:, :2]
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(xn.T))[0], 0.0))) if len(xn) > 2 else 0.0


def pose_uncertainty_px(pts3d_t: np.ndarray, pts2d_s: np.ndarray, K: np.ndarray, T_s_t: np.ndarray) -> float:
    """Predicted standard deviation of a PnP pose, expressed as image motion in pixels.

    First-order covariance of the 6 pose parameters (Rodrigues vector ``r``, translation ``t``) from
    the reprojection Jacobian ``J`` (2N x 6) of the correspondences:

    .. math:: \\Sigma = \\hat\\sigma^2 (J^T J)^{-1}, \\quad \\hat\\sigma^2 = \\frac{\\|e\\|^2}{2N - 6}

    with ``e`` the reprojection residuals. The result is the larger of ``f sqrt(lambda_max(Sigma_r))``
    (a rotation's image motion) and ``f sqrt(lambda_max(Sigma_t)) / z_med`` (a translation's, at the
    median depth of the points), ``f = sqrt(fx fy)``. A well-spread set of inliers gives a few
    tenths of a pixel or less; a strip of points that fits several poses gives pixels.

    Args:
        pts3d_t: (N, 3) target-frame points (the inliers), N >= 4.
        pts2d_s: (N, 2) their source pixels.
        K: (3, 3) intrinsics; T_s_t: (4, 4) the pose.
    """
    X = np.asarray(pts3d_t, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(pts2d_s, dtype=np.float64).reshape(-1, 2)
    rvec, _ = cv2.Rodrigues(T_s_t[:3, :3])
    tvec = T_s_t[:3, 3].copy()
    proj, jac = cv2.projectPoints(X, rvec, tvec, K, None)  # rows u0, v0, u1, v1, ...; columns r, t, f, c, dist
    e = (proj.reshape(-1, 2) - x).reshape(-1)
    J = jac[:, :6]
    sigma2 = float(e @ e) / max(e.size - 6, 1)
    cov = sigma2 * np.linalg.pinv(J.T @ J)
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    z = float(np.median(X @ T_s_t[:3, :3].T[:, 2] + T_s_t[2, 3]))
    rot_px = f * np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0))
    tr_px = f * np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:])[-1], 0.0)) / max(z, 1e-9)
    return float(max(rot_px, tr_px))


_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12)
"""Levenberg-Marquardt stop: 50 iterations or a step below 1e-12 (OpenCV's default, 20 / FLT_EPSILON,
can stop a few 1e-5 degrees short of the optimum when started from MAGSAC's weighted solution)."""


def _ransac(X: np.ndarray, x: np.ndarray, K: np.ndarray, opt: PoseOptions):
    """``cv2.solvePnPRansac`` with the solver of ``opt.pnp``: ``(found, rvec, tvec, inliers or None)``."""
    cv2.setRNGSeed(0)
    if opt.pnp == "magsac":
        params = cv2.UsacParams()
        params.sampler, params.score = cv2.SAMPLING_UNIFORM, cv2.SCORE_METHOD_MAGSAC
        params.loMethod, params.final_polisher = cv2.LOCAL_OPTIM_SIGMA, cv2.MAGSAC
        params.threshold, params.confidence = opt.ransac_threshold, opt.ransac_confidence
        params.maxIterations, params.randomGeneratorState = opt.ransac_iterations, 0
        try:
            found, _, rvec, tvec, inl = cv2.solvePnPRansac(X, x, K, np.zeros(0), params=params)
        except cv2.error:  # USAC raises on hopeless inputs instead of returning False
            return False, None, None, None
        inl = None if inl is None else np.asarray(inl).reshape(-1)
        return bool(found), rvec, tvec, inl
    flag = cv2.SOLVEPNP_SQPNP if opt.pnp == "sqpnp" else cv2.SOLVEPNP_ITERATIVE
    found, rvec, tvec, inl = cv2.solvePnPRansac(
        X, x, K, None, iterationsCount=opt.ransac_iterations, reprojectionError=opt.ransac_threshold,
        confidence=opt.ransac_confidence, flags=flag)
    return found, rvec, tvec, inl


def pose_from_correspondences(pts3d_t: np.ndarray, pts2d_s: np.ndarray, K: np.ndarray,
                              options: PoseOptions | None = None, n_matches: int | None = None,
                              **overrides) -> PoseEstimate:
    """Pose ``T_s_t`` from 3-D points of the target frame and their pixels in the source image.

    Solves :math:`\\min_{R,t} \\sum_i \\rho(\\| \\pi(K (R X_i + t)) - x_i \\|)` robustly:
    ``cv2.solvePnPRansac`` (EPnP hypotheses from minimal sets, ``ransac_threshold`` px,
    ``ransac_iterations``, ``ransac_confidence``; OpenCV seeds its RANSAC RNG the same way every call,
    so equal inputs give equal outputs), then LM refinement on the inliers and one re-selection
    of inliers (within the threshold and in front of the camera), then the acceptance checks of
    :class:`PoseOptions` (counts, finite, plausible size, spread, :func:`pose_uncertainty_px`).

    Args:
        pts3d_t: (N, 3) points in the target camera frame, metres.
        pts2d_s: (N, 2) pixels ``(u, v)`` of the same points in the source image.
        K: (3, 3) intrinsics (both images share the camera).
        options: :class:`PoseOptions`; ``overrides`` replace single fields (e.g. ``ransac_threshold=1``).
        n_matches: reported in the result (default ``N``).

    Returns:
        :class:`PoseEstimate` (``n_points_3d = N``).
    """
    opt = PoseOptions.make(options, **overrides)
    X = np.asarray(pts3d_t, dtype=np.float64).reshape(-1, 3)
    x = np.asarray(pts2d_s, dtype=np.float64).reshape(-1, 2)
    if len(X) != len(x):
        raise ValueError(f"pts2d_s: expected {len(X)} points like pts3d_t, got {len(x)}")
    if not (np.isfinite(X).all() and np.isfinite(x).all()):
        raise ValueError("pts3d_t / pts2d_s: contain NaN or inf; pass only valid correspondences")
    validate_intrinsics(K)
    K = np.asarray(K, dtype=np.float64)
    n = len(X)
    nm = n if n_matches is None else int(n_matches)
    if n < opt.min_points_3d:
        return _fail(f"too few 3-D points: {n} < min_points_3d={opt.min_points_3d}", nm, n)
    found, rvec, tvec, inl = _ransac(X, x, K, opt)
    if not found or inl is None or len(inl) < opt.min_inliers:
        k = 0 if inl is None else len(inl)
        return _fail(f"too few inliers: RANSAC found {k} < min_inliers={opt.min_inliers}", nm, n, k)
    inliers = inl.reshape(-1)
    if opt.refine:
        rvec, tvec = cv2.solvePnPRefineLM(X[inliers], x[inliers], K, None, rvec, tvec, _LM_CRITERIA)
        err, z = _reprojection(X, x, K, rvec, tvec)
        inliers = np.flatnonzero((err < opt.ransac_threshold) & (z > 0))
        if len(inliers) >= opt.min_inliers:
            rvec, tvec = cv2.solvePnPRefineLM(X[inliers], x[inliers], K, None, rvec, tvec, _LM_CRITERIA)
    err, z = _reprojection(X, x, K, rvec, tvec)
    inliers = np.flatnonzero((err < opt.ransac_threshold) & (z > 0))
    med = float(np.median(err[inliers])) if len(inliers) else float("nan")
    if len(inliers) < opt.min_inliers:
        return _fail(f"too few inliers: {len(inliers)} < min_inliers={opt.min_inliers} after refinement", nm, n,
                     len(inliers), reproj_error_px=med, inliers=inliers)
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, tvec.reshape(3)
    kw = dict(reproj_error_px=med, inliers=inliers)
    if not np.isfinite(T).all():
        return _fail("degenerate: non-finite pose", nm, n, len(inliers), **kw)
    if np.linalg.norm(T[:3, 3]) > opt.max_translation:
        return _fail(f"degenerate: translation {np.linalg.norm(T[:3, 3]):.3g} m > max_translation="
                     f"{opt.max_translation}", nm, n, len(inliers), **kw)
    angle = _rotation_angle_deg(R)
    if angle > opt.max_rotation_deg:
        return _fail(f"degenerate: rotation {angle:.3g} deg > max_rotation_deg={opt.max_rotation_deg}", nm, n,
                     len(inliers), **kw)
    spread = _spread(x[inliers], K)
    if spread < opt.min_spread:
        return _fail(f"degenerate: inliers spread {spread:.3g} < min_spread={opt.min_spread} (clustered or on a "
                     "line)", nm, n, len(inliers), **kw)
    kw["pose_std_px"] = std = pose_uncertainty_px(X[inliers], x[inliers], K, T)
    if std > opt.max_pose_std_px:
        return _fail(f"degenerate: pose uncertainty {std:.3g} px > max_pose_std_px={opt.max_pose_std_px} (the inliers "
                     "do not pin the pose down)", nm, n, len(inliers), **kw)
    return PoseEstimate(T, True, nm, n, len(inliers), "", **kw)


def estimate_pose_from_features(feat_t: kp.Features, feat_s: kp.Features, sparse_t: np.ndarray, K: np.ndarray,
                                options: PoseOptions | None = None, **overrides) -> PoseEstimate:
    """:func:`estimate_pose` on features already computed (e.g. one detection per frame for two pairs)."""
    opt = PoseOptions.make(options, **overrides)
    matches = kp.match_features(feat_t, feat_s, ratio=opt.ratio, mutual=opt.mutual, exact=opt.exact_matching)
    nm = len(matches)
    if nm < opt.min_matches:
        return _fail(f"too few matches: {nm} < min_matches={opt.min_matches}", nm, 0)
    radius = opt.radius if opt.radius is not None else max(np.shape(sparse_t)) / RADIUS_DIVISOR
    X, valid = lift_keypoints(feat_t.keypoints[matches[:, 0]], sparse_t, K, radius, opt.max_depth_spread)
    if valid.sum() < opt.min_points_3d:
        return _fail(f"too few 3-D points: {int(valid.sum())} matches with sparse depth within {radius:g} px < "
                     f"min_points_3d={opt.min_points_3d}", nm, int(valid.sum()))
    return pose_from_correspondences(X[valid], feat_s.keypoints[matches[valid, 1]], K, opt, n_matches=nm)


def _check_pair(img_t: np.ndarray, img_s: np.ndarray, sparse_t: np.ndarray, K: np.ndarray) -> None:
    kp.check_image(img_t, "img_t")
    kp.check_image(img_s, "img_s")
    if img_t.shape != img_s.shape:
        raise ValueError(f"img_s: expected the shape of img_t {img_t.shape}, got {img_s.shape}")
    if np.shape(sparse_t) != img_t.shape[:2]:
        raise ValueError(f"sparse_t: expected shape {img_t.shape[:2]} (H, W) in metres, got {np.shape(sparse_t)}")
    validate_intrinsics(K, "K", image_size=img_t.shape[:2])


def estimate_pose(img_t: np.ndarray, img_s: np.ndarray, sparse_t: np.ndarray, K: np.ndarray,
                  method: str = kp.DEFAULT_METHOD, *, device: str = "cpu", weights: str | os.PathLike | None = None,
                  options: PoseOptions | None = None, **overrides) -> PoseEstimate:
    """Relative pose ``T_s_t`` of two frames from keypoints, the target's sparse depth and PnP-RANSAC.

    Args:
        img_t, img_s: (H, W, 3) uint8 RGB target and source images.
        sparse_t: (H, W) float sparse depth of the target frame, metres, 0 = none.
        K: (3, 3) intrinsics of this image size.
        method: keypoint method, one of :data:`selfdeco_lite.keypoints.METHODS` (default ``"xfeat"``).
        device, weights: for the networks (see :func:`~selfdeco_lite.keypoints.detect_and_describe`).
        options: :class:`PoseOptions`; ``overrides`` replace single fields (e.g. ``radius=3``).

    Returns:
        :class:`PoseEstimate`; ``ok=False`` with a reason (and ``T_s_t=None``) on failure.

    Convention: ``X_s = T_s_t X_t`` (target-frame points into the source frame).
    """
    opt = PoseOptions.make(options, **overrides)
    _check_pair(img_t, img_s, sparse_t, K)
    det = dict(device=device, weights=weights, **opt.detector)
    ft = kp.detect_and_describe(img_t, method, opt.max_keypoints, **det)
    fs = kp.detect_and_describe(img_s, method, opt.max_keypoints, **det)
    return estimate_pose_from_features(ft, fs, sparse_t, K, opt)


# ----------------------------------------------------------------------------- evaluation


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Angle of the residual rotation ``R_est^T R_gt``, degrees: ``arccos((tr - 1) / 2)``."""
    return _rotation_angle_deg(np.asarray(T_est)[:3, :3].T @ np.asarray(T_gt)[:3, :3])


def translation_error_m(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """``||t_est - t_gt||`` in metres (both ``T_s_t``: the source-frame position of the target origin)."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))


@dataclass
class PoseStats:
    """Summary of pose estimates against ground truth (errors over the pairs flagged ok).

    Attributes:
        n_pairs, n_ok: pairs evaluated and pairs flagged ok.
        ok_rate: ``n_ok / n_pairs``.
        success_rate: fraction of pairs that are ok **and** within ``max_rot_deg`` and ``max_trans_m``.
        n_wrong_ok: pairs flagged ok but outside those bounds (the dangerous kind of failure).
        rot_median_deg, rot_p90_deg: rotation errors.
        trans_median_m, trans_p90_m: translation errors.
        trans_median_pct: median of ``100 * error / ||t_gt||`` (error as a share of the motion).
    """

    n_pairs: int
    n_ok: int
    ok_rate: float
    success_rate: float
    n_wrong_ok: int
    rot_median_deg: float
    rot_p90_deg: float
    trans_median_m: float
    trans_p90_m: float
    trans_median_pct: float


def evaluate_poses(estimates: Sequence[PoseEstimate | np.ndarray | None], T_gt: np.ndarray,
                   max_rot_deg: float = 1.0, max_trans_m: float = 0.05) -> PoseStats:
    """Compare estimated ``T_s_t`` with ground truth ``T_s_t = inv(T_w_s) @ T_w_t``.

    Args:
        estimates: one :class:`PoseEstimate`, (4, 4) array (NaN = failed) or ``None`` per pair.
        T_gt: (N, 4, 4) ground-truth ``T_s_t``.
        max_rot_deg, max_trans_m: bounds for ``success_rate``.
    """
    T_gt = np.asarray(T_gt, dtype=np.float64).reshape(-1, 4, 4)
    if len(estimates) != len(T_gt):
        raise ValueError(f"T_gt: expected {len(estimates)} poses, one per estimate, got {len(T_gt)}")
    rot, tr, pct, good = [], [], [], 0
    for e, g in zip(estimates, T_gt):
        T = e.T_s_t if isinstance(e, PoseEstimate) else e
        if T is None or not np.isfinite(T).all():
            continue
        rot.append(rotation_error_deg(T, g))
        tr.append(translation_error_m(T, g))
        pct.append(100 * tr[-1] / max(np.linalg.norm(g[:3, 3]), 1e-12))
        good += rot[-1] <= max_rot_deg and tr[-1] <= max_trans_m
    n, k = len(T_gt), len(rot)

    def q(a, p):
        return float(np.percentile(a, p)) if a else float("nan")

    return PoseStats(n, k, k / max(n, 1), good / max(n, 1), k - good, q(rot, 50), q(rot, 90), q(tr, 50), q(tr, 90),
                     q(pct, 50))


# ----------------------------------------------------------------------------- pre-computation and cache


def pose_cache_path(seq_dir: str | os.PathLike, method: str = kp.DEFAULT_METHOD) -> Path:
    """``<seq_dir>/poses_pnp_<method>.json``."""
    if method not in kp.METHODS:
        raise ValueError(f"method: expected one of {kp.METHODS}, got {method!r}")
    return Path(seq_dir) / f"poses_pnp_{method}.json"


def _frame_files(folder: Path) -> list[tuple[str, int]]:
    return [(p.name, p.stat().st_size) for p in sorted(folder.iterdir())
            if p.suffix.lower() in (".png", ".jpg", ".jpeg") and not p.name.startswith(".")]


def sequence_fingerprint(seq_dir: str | os.PathLike) -> str:
    """sha256 over the names and byte sizes of ``rgb/`` and ``sparse/`` files and ``intrinsics.txt``'s text.

    It changes when frames are added, removed, renamed or re-encoded, or K changes, and survives
    copying the folder (no modification times). An in-place edit that keeps every size is not seen:
    use ``overwrite=True`` then.
    """
    root = Path(seq_dir)
    desc = {"rgb": _frame_files(root / "rgb"), "sparse": _frame_files(root / "sparse"),
            "intrinsics": (root / "intrinsics.txt").read_text().split()}
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()


def _progress_enabled(progress: bool) -> bool:
    return bool(progress) and os.environ.get("SELFDECO_PROGRESS", "1") != "0"


def _pair_key(stem: str, offset: int) -> str:
    return f"{stem}:{offset:+d}"


def _load_cache_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable pose cache ({e}); delete it or pass overwrite=True") from None
    if data.get("format") != CACHE_FORMAT or data.get("version") != CACHE_VERSION:
        raise ValueError(f"{path}: not a version-{CACHE_VERSION} {CACHE_FORMAT} file")
    return data


def _write_cache_json(path: Path, data: dict) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1))


def _pair_record(est: PoseEstimate, stem_t: str, stem_s: str, offset: int) -> dict:
    return {"target": stem_t, "source": stem_s, "offset": int(offset), "ok": bool(est.ok),
            "T_s_t": None if est.T_s_t is None else est.T_s_t.tolist(), "n_matches": est.n_matches,
            "n_points_3d": est.n_points_3d, "n_inliers": est.n_inliers, "reason": est.reason,
            "reproj_error_px": None if not np.isfinite(est.reproj_error_px) else round(est.reproj_error_px, 4),
            "pose_std_px": None if not np.isfinite(est.pose_std_px) else round(est.pose_std_px, 4)}


def _check_offsets(offsets: Sequence[int]) -> tuple[int, ...]:
    offs = tuple(int(o) for o in offsets)
    if not offs or any(o == 0 for o in offs) or len(set(offs)) != len(offs) or any(int(o) != o for o in offsets):
        raise ValueError(f"offsets: expected distinct non-zero integers such as (-1, 1), got {tuple(offsets)}")
    return offs


def precompute_poses(data_root: str | os.PathLike, method: str = kp.DEFAULT_METHOD, offsets: Sequence[int] = (-1, 1),
                     overwrite: bool = False, progress: bool = True, *, device: str = "cpu",
                     weights: str | os.PathLike | None = None, options: PoseOptions | None = None,
                     save_every: int = 50, **overrides) -> list[Path]:
    """Estimate and cache ``T_s_t`` for every frame ``t`` and offset of every sequence under ``data_root``.

    For each sequence folder (:func:`selfdeco_lite.io.find_sequences`) and each frame ``t`` with a
    source ``s = t + offset`` inside the sequence, runs :func:`estimate_pose` (one detection per
    frame, reused by its pairs) and writes ``<seq>/poses_pnp_<method>.json``
    (:func:`pose_cache_path`) holding the method, options, offsets, the inputs' fingerprint
    (:func:`sequence_fingerprint`) and one record per pair: stems, ``ok``, ``T_s_t`` (nested lists
    or ``null``), counts and reason.

    Resumable: the file is rewritten atomically every ``save_every`` pairs and at the end, and pairs
    already in a cache with the same method, options and fingerprint are skipped; new offsets are
    added to an existing cache. A cache made from other inputs or options is an error unless
    ``overwrite=True`` (which recomputes everything).

    Args:
        data_root: a sequence folder or a folder of them.
        method: keypoint method (default ``"xfeat"``).
        offsets: source offsets, e.g. ``(-1, 1)`` for the previous and next frames.
        overwrite: recompute and replace existing caches.
        progress: tqdm bar per sequence (also off when the environment has ``SELFDECO_PROGRESS=0``).
        device, weights, options, overrides: as in :func:`estimate_pose`.
        save_every: pairs between checkpoints.

    Returns:
        The cache files written, one per sequence.
    """
    from tqdm import tqdm

    offs = _check_offsets(offsets)
    opt = PoseOptions.make(options, **overrides)
    seqs = find_sequences(data_root)
    if not seqs:
        raise FileNotFoundError(f"data_root: no sequence folders (intrinsics.txt + rgb/) under {data_root}")
    written = []
    for seq_dir in seqs:
        seq = read_sequence(seq_dir)
        path = pose_cache_path(seq_dir, method)
        fp = sequence_fingerprint(seq_dir)
        header = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "method": method, "options": opt.to_json(),
                  "fingerprint": fp, "stems": list(seq.stems)}
        pairs: dict[str, dict] = {}
        if path.exists() and not overwrite:
            old = _load_cache_json(path)
            stale = [k for k in ("method", "options", "fingerprint") if old.get(k) != header[k]]
            if stale:
                raise ValueError(f"{path}: existing pose cache differs in {stale} from this run (the data or the "
                                 "options changed); pass overwrite=True (--overwrite) to recompute it")
            pairs = {_pair_key(p["target"], p["offset"]): p for p in old["pairs"]}
        all_offsets = sorted(set(offs) | {p["offset"] for p in pairs.values()})
        todo = [(t, o) for t in range(len(seq)) for o in offs
                if 0 <= t + o < len(seq) and _pair_key(seq.stems[t], o) not in pairs]

        def save(complete: bool) -> None:
            records = sorted(pairs.values(), key=lambda p: (p["target"], p["offset"]))
            _write_cache_json(path, {**header, "offsets": all_offsets, "complete": complete, "pairs": records})

        feats: dict[int, kp.Features] = {}
        frames: dict[int, object] = {}
        span = max(abs(o) for o in offs)
        bar = tqdm(todo, desc=f"poses {seq.name}", unit="pair", disable=not _progress_enabled(progress))
        for k, (t, o) in enumerate(bar):
            for i in (t, t + o):
                if i not in feats:
                    frames[i] = seq.frame(i)
                    feats[i] = kp.detect_and_describe(frames[i].rgb, method, opt.max_keypoints, device=device,
                                                      weights=weights, **opt.detector)
            est = estimate_pose_from_features(feats[t], feats[t + o], frames[t].sparse, seq.K, opt)
            pairs[_pair_key(seq.stems[t], o)] = _pair_record(est, seq.stems[t], seq.stems[t + o], o)
            for i in [i for i in feats if i < t - span]:  # frames no later pair needs
                feats.pop(i)
                frames.pop(i)
            if (k + 1) % save_every == 0:
                save(complete=False)
        bar.close()
        save(complete=True)
        written.append(path)
    return written


@dataclass
class PoseCache:
    """Poses of one sequence read from its cache (:func:`read_pose_cache`); arrays for training.

    Attributes:
        stems: (N,) frame stems.
        offsets: (M,) source offsets; column ``j`` of the arrays is source ``t + offsets[j]``.
        T_s_t: (N, M, 4, 4) float64 target -> source poses, NaN where not valid.
        valid: (N, M) bool: the pair exists (source inside the sequence) and its pose is ok.
        n_inliers: (N, M) int (0 where there is no pair).
        reasons: ``{(t, offset): reason}`` of the failed pairs.
        method, options: how the poses were made.
    """

    stems: list[str]
    offsets: tuple[int, ...]
    T_s_t: np.ndarray
    valid: np.ndarray
    n_inliers: np.ndarray
    reasons: dict
    method: str
    options: dict

    def pose(self, t: int, offset: int) -> np.ndarray | None:
        """``T_s_t`` (4, 4) of frame ``t`` and ``offset``, or ``None`` when that pose failed or does not exist."""
        j = self.offsets.index(offset)
        return self.T_s_t[t, j].copy() if self.valid[t, j] else None


def read_pose_cache(seq_dir: str | os.PathLike, method: str = kp.DEFAULT_METHOD, offsets: Sequence[int] | None = None,
                    check_fingerprint: bool = True) -> PoseCache:
    """Read the cached poses of one sequence folder (written by :func:`precompute_poses`).

    Args:
        seq_dir: the sequence folder.
        method: which cache (``poses_pnp_<method>.json``).
        offsets: the offsets to return (default: every offset in the cache).
        check_fingerprint: recompute :func:`sequence_fingerprint` and refuse a stale cache.

    Raises:
        FileNotFoundError: no cache (the message says how to make one).
        ValueError: stale (inputs changed), incomplete, or lacking a requested offset.
    """
    path = pose_cache_path(seq_dir, method)
    if not path.is_file():
        raise FileNotFoundError(f"pose cache not found: {path}; make it with "
                                f"`python -m selfdeco_lite poses {Path(seq_dir).parent} --method {method}`")
    data = _load_cache_json(path)
    if check_fingerprint and data["fingerprint"] != sequence_fingerprint(seq_dir):
        raise ValueError(f"{path}: stale pose cache: the frames or intrinsics of {seq_dir} changed since it was written; "
                         "recompute it with `python -m selfdeco_lite poses ... --overwrite`")
    offs = tuple(data["offsets"]) if offsets is None else _check_offsets(offsets)
    missing = sorted(set(offs) - set(data["offsets"]))
    if missing:
        raise ValueError(f"{path}: no poses for offsets {missing} (the cache has {data['offsets']}); run "
                         f"`python -m selfdeco_lite poses ... --offsets {' '.join(map(str, offs))}`")
    stems = list(data["stems"])
    n, m = len(stems), len(offs)
    T = np.full((n, m, 4, 4), np.nan)
    valid = np.zeros((n, m), dtype=bool)
    n_inl = np.zeros((n, m), dtype=np.int64)
    index = {s: i for i, s in enumerate(stems)}
    col = {o: j for j, o in enumerate(offs)}
    seen = np.zeros((n, m), dtype=bool)
    reasons = {}
    for p in data["pairs"]:
        if p["offset"] not in col:
            continue
        i, j = index[p["target"]], col[p["offset"]]
        seen[i, j] = True
        n_inl[i, j] = p["n_inliers"]
        if p["ok"]:
            T[i, j], valid[i, j] = np.asarray(p["T_s_t"], dtype=np.float64), True
        else:
            reasons[(i, p["offset"])] = p["reason"]
    expected = np.array([[0 <= i + o < n for o in offs] for i in range(n)]).reshape(n, m)
    if (expected & ~seen).any():
        i, j = np.argwhere(expected & ~seen)[0]
        raise ValueError(f"{path}: incomplete pose cache ({int((expected & ~seen).sum())} pairs missing, e.g. frame "
                         f"{stems[i]} offset {offs[j]:+d}); resume it with `python -m selfdeco_lite poses ...`")
    return PoseCache(stems, offs, T, valid, n_inl, reasons, data["method"], data["options"])


# ----------------------------------------------------------------------------- command line


def add_cli(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``poses DATA [--method xfeat] [--offsets -1 1] ...`` to a CLI; its handler is :func:`cli_poses`."""
    p = subparsers.add_parser(
        "poses", help="pre-compute relative poses (keypoints + PnP-RANSAC on sparse depth) for training",
        description="Estimate T_s_t for every frame and offset of every sequence folder under DATA and cache them in "
                    "<seq>/poses_pnp_<method>.json (resumable; training reads the cache).")
    p.add_argument("data", type=Path, help="a sequence folder or a folder of them")
    p.add_argument("--method", choices=kp.METHODS, default=kp.DEFAULT_METHOD, help="keypoints (default: %(default)s)")
    p.add_argument("--offsets", type=int, nargs="+", default=[-1, 1], help="source offsets (default: -1 1)")
    p.add_argument("--max-keypoints", type=int, default=kp.DEFAULT_MAX_KEYPOINTS, help="per image (default: %(default)s)")
    p.add_argument("--weights", type=Path, default=None, help="weights file (required for r2d2: r2d2_WASF_N16.pt)")
    p.add_argument("--device", default="cpu", help="torch device for xfeat / r2d2 (default: cpu)")
    p.add_argument("--overwrite", action="store_true", help="recompute existing caches")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cli_poses)
    return p


def cli_poses(args: argparse.Namespace) -> int:
    """Handler of ``poses``: runs :func:`precompute_poses` and prints one summary line per sequence."""
    t0 = time.perf_counter()
    paths = precompute_poses(args.data, method=args.method, offsets=args.offsets, overwrite=args.overwrite,
                             progress=not args.quiet, device=args.device, weights=args.weights,
                             max_keypoints=args.max_keypoints)
    for path in paths:
        cache = read_pose_cache(path.parent, args.method, check_fingerprint=False)
        exists = np.array([[0 <= i + o < len(cache.stems) for o in cache.offsets] for i in range(len(cache.stems))])
        print(f"{path}: {int(cache.valid.sum())}/{int(exists.sum())} poses ok")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
