"""Relative pose between adjacent frames from keypoints, sparse depth and PnP-RANSAC.

Notebook: 02_keypoints_pnp_ransac.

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

:func:`selfdeco_lite.pose_cache.precompute_poses` caches the poses of a whole dataset (``python -m
selfdeco_lite poses``) so that training never recomputes them; ``pose_cache.read_pose_cache`` reads them back.

Convention: ``T_s_t`` (4, 4) maps target-frame points into the source frame, ``X_s = T_s_t X_t``
(the paper's ``T_{t->s}``); pixels ``(u, v)`` with the top-left pixel centre at ``(0, 0)``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields

import cv2
import numpy as np

from . import keypoints as kp
from .config import PNP_METHODS  # defined in config (torch-free, for the command line)
from .geometry import validate_intrinsics

__all__ = [
    "FAILURE_REASONS",
    "RADIUS_DIVISOR",
    "PNP_METHODS",
    "PoseOptions",
    "PoseEstimate",
    "lift_keypoints",
    "pose_uncertainty_px",
    "pose_from_correspondences",
    "refine_pose",
    "REFINE_ROUNDS",
    "LEGACY_OPTIONS",
    "estimate_pose_from_features",
    "estimate_pose",
    "rotation_error_deg",
    "translation_error_m",
    "PoseStats",
    "evaluate_poses",
]

FAILURE_REASONS = ("too few matches", "too few 3-D points", "too few inliers", "degenerate")
"""Prefixes of :attr:`PoseEstimate.reason`; details (counts, values) follow a colon."""


RADIUS_DIVISOR = 45.0
"""Default lifting radius = long image side / this (see :attr:`PoseOptions.radius`)."""



# ----------------------------------------------------------------------------- options and result


@dataclass(frozen=True)
class PoseOptions:
    """Every setting of :func:`estimate_pose` (stored in the pose cache, so a cache knows how it was made).

    Matching:
        max_keypoints: keypoints per image (best by score).
        ratio: Lowe's ratio (e.g. 0.8, Lowe 2004); ``None`` (default) disables the test.
        mutual: require mutual nearest neighbours (default; without a ratio test it keeps more true
            matches, and MAGSAC copes with the extra outliers: ``benchmarks/README.md``, ``pose``).
        exact_matching: exact brute-force nearest neighbours instead of FLANN (default; for a
            thousand XFeat descriptors it is also faster than FLANN).
        detector: extra method-specific options for :func:`~selfdeco_lite.keypoints.detect_and_describe`.

    Lifting to 3-D:
        radius: a target keypoint takes the depth of the nearest valid sparse pixel whose centre lies
            within ``radius`` pixels (Euclidean); without one it is dropped. ``None`` (default): the
            long image side / :data:`RADIUS_DIVISOR` (3.6 px at 160x120, 6 px at 270x180, 14 px at
            640x480), because a LiDAR's samples have a fixed angular spacing, so their pixel spacing
            grows with the image (the measurement behind the divisor: ``benchmarks/README.md``, ``pose``).
        max_depth_spread: drop a keypoint when the valid sparse depths within ``radius`` differ by more
            than this fraction, ``(max - min) / min`` (it sits on a depth edge and could take either
            side's depth); ``None`` keeps it.

    PnP-RANSAC (``cv2.solvePnPRansac``):
        pnp: the robust solver, one of :data:`PNP_METHODS`: ``"epnp"`` (classic RANSAC, EPnP on minimal
            sets), ``"sqpnp"`` (classic RANSAC, SQPnP hypotheses), ``"magsac"`` (OpenCV's USAC with
            MAGSAC++ scoring, ``cv2.USAC_MAGSAC``).
        local_optimisation: run MAGSAC++'s sigma-consensus local optimisation on every new best model
            (``"magsac"`` only). Off by default: it costs about as much as everything else after the
            matching, and the widened re-selection of ``refine`` recovers the same accuracy
            (``benchmarks/README.md``, ``pose``).
        ransac_threshold: inlier reprojection error in pixels (of this image size).
        ransac_iterations: maximum number of hypotheses.
        ransac_confidence: stop early once the best model is this likely to be right.
        seed: RANSAC's random seed. OpenCV's random generator is process-wide state, so every solve sets
            it (``cv2.setRNGSeed(seed)``, and USAC's ``randomGeneratorState``) right before sampling: the
            same inputs and seed give the same pose whatever ran before. This changes OpenCV's global RNG.
        refine: Levenberg-Marquardt refinement on the inliers (``cv2.solvePnPRefineLM``), alternated
            with re-selecting the inliers under the refined pose, at most :data:`REFINE_ROUNDS` times and
            until the set stops changing (:func:`refine_pose`).
        refine_widen: the first re-selection keeps correspondences within ``refine_widen x
            ransac_threshold`` (later ones within ``ransac_threshold``): a RANSAC pose from a minimal
            set is a little off, so inliers just beyond the threshold come back and pull it closer.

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
    local_optimisation: bool = False
    ransac_threshold: float = 1.0
    ransac_iterations: int = 1000
    ransac_confidence: float = 0.999
    seed: int = 0
    refine: bool = True
    refine_widen: float = 2.0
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
            ("max_pose_std_px", self.max_pose_std_px > 0), ("refine_widen", self.refine_widen >= 1),
            ("max_rotation_deg", 0 < self.max_rotation_deg <= 180),
            ("max_depth_spread", self.max_depth_spread is None or self.max_depth_spread >= 0),
            ("ratio", self.ratio is None or 0 < self.ratio <= 1), ("pnp", self.pnp in PNP_METHODS),
            ("seed", isinstance(self.seed, int) and 0 <= self.seed < 2**31),
        ]
        for name, good in checks:
            if not good:
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r} (see PoseOptions)")

    @classmethod
    def make(cls, options: PoseOptions | None = None, **overrides) -> PoseOptions:
        """``options`` (or the defaults) with ``overrides``; an unknown name is a ``ValueError``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"unknown pose option(s) {unknown}; expected some of {sorted(names)}")
        if not overrides:  # frozen: the options themselves serve
            return options if options is not None else cls()
        base = asdict(options) if options is not None else {}
        return cls(**{**base, **overrides})

    def to_json(self) -> dict:
        """The options as a JSON-ready dict (what the pose cache stores)."""
        return asdict(self)

    @classmethod
    def json_defaults(cls, stored: dict) -> dict:
        """``stored`` options (from a cache) completed for the fields added since: with the value that
        reproduces what the older code did where the behaviour changed (:data:`LEGACY_OPTIONS`), else
        with today's default. A cache from before a change in behaviour thus differs from today's
        options, and :func:`~selfdeco_lite.pose_cache.precompute_poses` asks to recompute it."""
        return {**cls().to_json(), **LEGACY_OPTIONS, **stored}


LEGACY_OPTIONS = {"local_optimisation": True, "refine_widen": 1.0}
"""The values of fields added in version 0.3 that reproduce the older behaviour, for caches that lack them
(0.3 also detects XFeat keypoints at x1.5 instead of x2 on 270x180 and 320x240 frames: see
:data:`~selfdeco_lite.keypoints.XFEAT_MIN_SIZE`)."""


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
    r = int(np.ceil(radius + 0.5))  # the window of pixels within radius of any point of the keypoint's pixel
    side = 2 * r + 1
    base = np.floor(uv + 0.5).astype(np.int64)  # (N, 2): the pixel containing the keypoint
    near = ((base >= -r) & (base < np.array([w, h]) + r)).all(axis=1)  # beyond: no pixel within radius
    base = np.clip(base, -r, np.array([w, h]) + r - 1)
    # index image of the valid sparse pixels (-1: none), padded so that every window fits
    ok_px = np.isfinite(d) & (d > 0)
    ys, xs = np.nonzero(ok_px)
    label = np.full((h + 4 * r, w + 4 * r), -1, dtype=np.int32)
    label[ys + 2 * r, xs + 2 * r] = np.arange(len(ys), dtype=np.int32)
    windows = np.lib.stride_tricks.sliding_window_view(label, (side, side))[base[:, 1] + r, base[:, 0] + r]
    windows = windows.reshape(n, side * side)
    kp_i, slot = np.nonzero(windows >= 0)  # the few (keypoint, valid pixel) pairs
    dy, dx = slot // side - r, slot % side - r
    dist = np.hypot(base[kp_i, 0] + dx - uv[kp_i, 0], base[kp_i, 1] + dy - uv[kp_i, 1])
    q = near[kp_i] & ((dist <= radius + 1e-9) | ((dx == 0) & (dy == 0)))
    kp_i, slot, dist = kp_i[q], slot[q], dist[q]
    z = d[ys, xs].astype(np.float64)[windows[kp_i, slot]]
    order = np.lexsort((slot, dist, kp_i))  # per keypoint: nearest first, ties in row-major window order
    kp_s, z_s = kp_i[order], z[order]
    first = np.flatnonzero(np.r_[True, kp_s[1:] != kp_s[:-1]]) if len(kp_s) else np.zeros(0, dtype=np.int64)
    valid = np.zeros(n, dtype=bool)
    zb = np.zeros(n)
    valid[kp_s[first]] = True
    zb[kp_s[first]] = z_s[first]
    if max_depth_spread is not None and len(first):
        zmin, zmax = np.minimum.reduceat(z_s, first), np.maximum.reduceat(z_s, first)
        with np.errstate(invalid="ignore", divide="ignore"):
            valid[kp_s[first]] &= (zmax - zmin) <= max_depth_spread * zmin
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
    cv2.setRNGSeed(opt.seed)  # see PoseOptions.seed: OpenCV's RNG is global; each solve reseeds it
    if opt.pnp == "magsac":
        params = cv2.UsacParams()
        params.sampler, params.score = cv2.SAMPLING_UNIFORM, cv2.SCORE_METHOD_MAGSAC
        params.loMethod = cv2.LOCAL_OPTIM_SIGMA if opt.local_optimisation else cv2.LOCAL_OPTIM_NULL
        params.final_polisher = cv2.MAGSAC
        params.threshold, params.confidence = opt.ransac_threshold, opt.ransac_confidence
        params.maxIterations, params.randomGeneratorState = opt.ransac_iterations, opt.seed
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


REFINE_ROUNDS = 4
"""At most this many Levenberg-Marquardt rounds in :func:`refine_pose` (it usually stops after 2-3)."""


def refine_pose(X: np.ndarray, x: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                inliers: np.ndarray, threshold: float, widen: float = 1.0, min_inliers: int = 4,
                rounds: int = REFINE_ROUNDS) -> tuple[np.ndarray, np.ndarray]:
    r"""Alternate Levenberg-Marquardt on the inliers with re-selecting them under the refined pose.

    Round ``k`` minimises :math:`\sum_{i \in I_k} \| \pi(K (R X_i + t)) - x_i \|^2` from the
    current pose (``cv2.solvePnPRefineLM``), then takes
    :math:`I_{k+1} = \{ i : e_i < \tau_k, z_i > 0 \}` with ``tau_0 = widen x threshold`` and
    ``tau_k = threshold`` after; it stops when the set repeats, when it would fall below
    ``min_inliers`` or after ``rounds`` rounds (the widened first set is always refined once more).

    Args:
        X: (N, 3) target-frame points; x: (N, 2) their source pixels; K: (3, 3) intrinsics.
        rvec, tvec: the starting pose (Rodrigues vector and translation, ``X_s = R X + t``).
        inliers: indices of the starting inliers (e.g. RANSAC's).
        threshold: inlier reprojection error in pixels; widen: >= 1, the first round's factor.

    Returns:
        The refined ``(rvec, tvec)``.
    """
    for k in range(rounds):
        rvec, tvec = cv2.solvePnPRefineLM(X[inliers], x[inliers], K, None, rvec, tvec, _LM_CRITERIA)
        err, z = _reprojection(X, x, K, rvec, tvec)
        new = np.flatnonzero((err < (widen if k == 0 else 1.0) * threshold) & (z > 0))
        if len(new) < min_inliers or (np.array_equal(new, inliers) and not (k == 0 and widen > 1)):
            break
        inliers = new
    return rvec, tvec


def pose_from_correspondences(pts3d_t: np.ndarray, pts2d_s: np.ndarray, K: np.ndarray,
                              options: PoseOptions | None = None, n_matches: int | None = None,
                              **overrides) -> PoseEstimate:
    """Pose ``T_s_t`` from 3-D points of the target frame and their pixels in the source image.

    Solves :math:`\\min_{R,t} \\sum_i \\rho(\\| \\pi(K (R X_i + t)) - x_i \\|)` robustly:
    ``cv2.solvePnPRansac`` (hypotheses from minimal sets as ``pnp`` says, ``ransac_threshold`` px,
    ``ransac_iterations``, ``ransac_confidence``; the RNG is reseeded with ``seed`` before every solve,
    so equal inputs give equal outputs), then :func:`refine_pose` (LM on the inliers alternated with
    re-selecting them: within the threshold, the first time ``refine_widen`` times it, and in front of
    the camera) and a last re-selection within the threshold, then the acceptance checks of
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
    if opt.refine:
        rvec, tvec = refine_pose(X, x, K, rvec, tvec, inl.reshape(-1), opt.ransac_threshold, opt.refine_widen,
                                 opt.min_inliers)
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
    matches = kp.match_features(feat_t, feat_s, ratio=opt.ratio, mutual=opt.mutual, exact=opt.exact_matching,
                                 seed=opt.seed)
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
