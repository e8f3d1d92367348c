"""Classical depth completion: the rows every learned model must beat. CPU only, any image size.
Notebook: 08_evaluation_nyuv2_kitti.

* :func:`nearest_fill` -- every pixel takes the depth of the nearest measured pixel (a Voronoi fill).
* :func:`linear_fill` -- piecewise-linear interpolation over the Delaunay triangulation of the measured
  pixels (nearest fill outside their convex hull): the classical fill that the learned model's prior
  starts from (``SelfDeco(prior="linear")``), so it is also a row every learned model must beat.
* :func:`ip_basic` -- morphological completion after Ku, Harakeh and Waslander, "In Defense of Classical
  Image Processing: Fast Depth Completion on the CPU" (CRV 2018), re-implemented from the paper's
  description of its fast variant: invert, dilate with a diamond kernel, close, fill holes, extend to
  the top, median + Gaussian (or bilateral) blur, invert back.

Both are also *predictors* (:func:`make_baseline`): callables ``(rgb (H, W, 3) uint8, sparse (H, W) m,
K (3, 3)) -> depth (H, W) m`` that :mod:`selfdeco_lite.evaluate` runs exactly like a trained network.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from .config import BASELINES, FILLS  # defined in config (torch-free, for the CLI)

__all__ = ["DIAMOND_KERNEL_5", "nearest_fill", "linear_fill", "fill", "prior_maps", "FILLS", "ip_basic", "Baseline",
           "make_baseline", "BASELINES"]

DIAMOND_KERNEL_5 = np.array(
    [[0, 0, 1, 0, 0],
     [0, 1, 1, 1, 0],
     [1, 1, 1, 1, 1],
     [0, 1, 1, 1, 0],
     [0, 0, 1, 0, 0]], dtype=np.uint8)
"""IP-Basic's custom 5x5 diamond: grows each LiDAR point into a blob that fills the gap between
neighbouring scan lines without the blocky corners of a square kernel."""

_EMPTY = -1.0  # below every inverted depth (which is >= 0), so max-filters never pick it


def _check_sparse(sparse: np.ndarray) -> np.ndarray:
    s = np.asarray(sparse)
    if s.ndim != 2:
        raise ValueError(f"sparse: expected an (H, W) depth map in metres, got shape {s.shape}")
    s = s.astype(np.float32)
    if not np.isfinite(s).all():
        raise ValueError("sparse: contains NaN or inf; use 0 for 'no measurement'")
    if (s < 0).any():
        raise ValueError(f"sparse: negative depths (min {s.min():.3f} m); use 0 for 'no measurement'")
    if not (s > 0).any():
        raise ValueError("sparse: no measured pixel (all zeros); nothing to complete from")
    return s


# ----------------------------------------------------------------------------- nearest neighbour


def _nearest_index(valid: np.ndarray, max_iter: int = 64, chunk: int = 4096) -> np.ndarray:
    """For every pixel, the flat index of a valid pixel nearest in Euclidean distance, (H, W) int64.

    OpenCV's labelled distance transform gives a Voronoi labelling under a chamfer (approximate
    Euclidean) metric; its exact transform (``DIST_MASK_PRECISE``, Felzenszwalb-Huttenlocher) gives the
    true nearest distances but no labels. Pixels whose label is farther than the exact distance are
    corrected by letting them adopt a 3x3 neighbour's label when that is nearer (repeated), and any
    pixel still wrong after ``max_iter`` rounds is solved by brute force. The result is exact; among
    equidistant points the choice is deterministic but arbitrary.
    """
    h, w = valid.shape
    invalid = (~valid).astype(np.uint8)
    _, labels = cv2.distanceTransformWithLabels(invalid, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    exact2 = cv2.distanceTransform(invalid, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64).ravel() ** 2
    points = np.flatnonzero(valid)  # OpenCV numbers the zero pixels 1, 2, ... in raster order
    py, px = points // w, points % w
    lab = labels.ravel().astype(np.int64) - 1  # index into points
    pix = np.arange(h * w)
    y, x = pix // w, pix % w
    d2 = (y - py[lab]) ** 2 + (x - px[lab]) ** 2
    wrong = np.flatnonzero(d2 > exact2 + 0.5)  # squared pixel distances are integers
    for _ in range(max_iter):
        if wrong.size == 0:
            break
        wy, wx = y[wrong], x[wrong]
        best_l, best_d = lab[wrong], d2[wrong]
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                c = lab[np.clip(wy + dy, 0, h - 1) * w + np.clip(wx + dx, 0, w - 1)]
                dd = (wy - py[c]) ** 2 + (wx - px[c]) ** 2
                better = dd < best_d
                best_l, best_d = np.where(better, c, best_l), np.where(better, dd, best_d)
        lab[wrong], d2[wrong] = best_l, best_d
        wrong = wrong[best_d > exact2[wrong] + 0.5]
    for i in range(0, wrong.size, chunk):  # rarely reached: brute force over all points
        sel = wrong[i:i + chunk]
        lab[sel] = ((y[sel, None] - py[None]) ** 2 + (x[sel, None] - px[None]) ** 2).argmin(axis=1)
    return points[lab].reshape(h, w)


def nearest_fill(sparse: np.ndarray) -> np.ndarray:
    """Fill every pixel with the depth of the nearest measured pixel (Euclidean distance in pixels).

    .. math:: \\hat D(x) = S(x^*), \\quad x^* = \\arg\\min_{y : S(y) > 0} \\lVert x - y \\rVert_2

    Measured pixels keep their value exactly; among equidistant measured pixels the choice is
    deterministic but arbitrary.

    Args:
        sparse: (H, W) depth in metres, 0 = no measurement; at least one measured pixel.

    Returns:
        (H, W) float32 dense depth in metres.

    Convention: pixel centres at integer ``(u, v)``; distances between centres.
    """
    s = _check_sparse(sparse)
    return s.reshape(-1)[_nearest_index(s > 0)]


# ----------------------------------------------------------------------------- linear (Delaunay)


def _delaunay(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation over the Delaunay triangulation of the measured pixels of ``s`` (checked).

    Returns ``(values (H, W) float64, inside (H, W) bool)``; ``inside`` marks the pixels in some
    triangle (the convex hull of the points); all false with fewer than three non-collinear points.
    """
    import matplotlib.tri as mtri

    h, w = s.shape
    v, u = np.nonzero(s)
    if len(u) < 3:
        return np.zeros((h, w)), np.zeros((h, w), dtype=bool)
    try:
        tri = mtri.Triangulation(u.astype(np.float64), v.astype(np.float64))
    except (RuntimeError, ValueError):  # all points collinear: Qhull finds no triangle
        return np.zeros((h, w)), np.zeros((h, w), dtype=bool)
    gu, gv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = mtri.LinearTriInterpolator(tri, s[v, u].astype(np.float64))(gu, gv)
    return np.ma.getdata(z), ~np.ma.getmaskarray(z)


def linear_fill(sparse: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of the measured depths over their Delaunay triangulation.

    .. math:: \\hat D(x) = \\sum_{i=1}^{3} \\beta_i(x)\\, S(x_i), \\quad x \\in \\triangle(x_1, x_2, x_3)

    with ``beta`` the barycentric coordinates of ``x`` in the Delaunay triangle that contains it.
    Pixels outside the convex hull of the measurements (and every pixel when fewer than three
    non-collinear points exist) take the :func:`nearest_fill` value. Measured pixels keep their value
    (up to float32 rounding). Interpolation is in depth, not inverse depth, which was the more accurate
    of the two on the real indoor validation frames (``benchmarks/README.md``).

    Args:
        sparse: (H, W) depth in metres, 0 = no measurement; at least one measured pixel.

    Returns:
        (H, W) float32 dense depth in metres.

    Convention: pixel centres at integer ``(u, v)``. Uses matplotlib's triangulation (Qhull) and
    triangle finder (its speed is in ``benchmarks/README.md``).
    """
    return _linear_and_hull(_check_sparse(sparse))[0]


def _linear_and_hull(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`linear_fill` of checked ``s`` (H, W) float32, the convex-hull mask (H, W) bool)."""
    values, inside = _delaunay(s)
    near = s.reshape(-1)[_nearest_index(s > 0)].reshape(s.shape)
    return np.where(inside, values, near).astype(np.float32), inside


def fill(sparse: np.ndarray, method: str = "linear") -> np.ndarray:
    """A dense classical fill of ``sparse`` (H, W) metres by ``method`` (one of :data:`FILLS`)."""
    if method == "nearest":
        return nearest_fill(sparse)
    if method == "linear":
        return linear_fill(sparse)
    raise ValueError(f"method: expected one of {FILLS}, got {method!r}")


def prior_maps(sparse: np.ndarray, method: str = "linear", reach: float = 0.15) -> np.ndarray:
    """The network prior's inputs: ``(2, H, W)`` float32 = (the fill in metres, its trust weight ``w``).

    ``w = 1`` inside the convex hull of the measured pixels, where a classical fill *interpolates*
    between measurements. Outside it the fill only extrapolates the nearest point, and ``w`` falls off
    with the distance ``delta`` to the nearest measured pixel: ``w = max(0, 1 - delta / r)`` with
    ``r = reach * sqrt(H^2 + W^2)`` (``reach = 0`` gives the bare hull mask); where ``w = 0`` (far from
    every measurement, e.g. a ceiling above the LiDAR's top scan line) a model with a prior predicts depth
    freely.
    """
    if method not in FILLS:
        raise ValueError(f"method: expected one of {FILLS}, got {method!r}")
    if not reach >= 0:
        raise ValueError(f"reach: expected a fraction of the image diagonal >= 0, got {reach}")
    s = _check_sparse(sparse)
    dense, inside = _linear_and_hull(s)
    if method == "nearest":
        dense = nearest_fill(s)
    w = inside.astype(np.float32)
    if reach > 0:
        dist = cv2.distanceTransform((s <= 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        r = reach * float(np.hypot(*s.shape))
        w = np.where(inside, 1.0, np.clip(1.0 - dist / r, 0.0, 1.0))
    return np.stack([dense, w]).astype(np.float32)


# ----------------------------------------------------------------------------- IP-Basic


def _fill_empty(inv: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    return np.where(inv < 0, candidate, inv).astype(np.float32)


def _square(k: int) -> np.ndarray:
    return np.ones((k, k), dtype=np.uint8)


def ip_basic(sparse: np.ndarray, max_depth: float = 100.0, extrapolate: bool = True, blur: str = "gaussian",
             fill_remaining: bool = True) -> np.ndarray:
    """Classical morphological depth completion (IP-Basic, fast variant), written from the paper.

    Steps, on the inverted depth ``d' = max_depth - d`` (so near surfaces have *large* values and a
    max-filter -- OpenCV's dilation -- lets the nearest surface win at occlusion edges):

    1. dilate with the 5x5 diamond :data:`DIAMOND_KERNEL_5`;
    2. morphological closing with a full 5x5 kernel (joins blobs, closes small holes);
    3. fill remaining empty pixels with a 7x7 dilation;
    4. ``extrapolate``: extend each column's top-most value to the top of the image (the LiDAR sees
       nothing up there), then fill what is still empty with a 31x31 dilation;
    5. 5x5 median blur (removes outliers), then a 5x5 Gaussian blur (default; the lower RMSE) or a
       bilateral filter (``blur="bilateral"``: diameter 5, sigma_colour 1.5 m, sigma_space 2 px; edge
       preserving; ``"none"`` skips it), each applied only to filled pixels;
    6. invert back, ``d = max_depth - d'``.

    Beyond the paper: with ``fill_remaining`` the pixels the morphology cannot reach (far from every
    point, e.g. below the lowest scan line or between 200 NYUv2 samples) take the value of the nearest
    filled pixel before step 5, so the result is dense and the blurs never mix in empty pixels. Empty
    pixels are tracked with a mask, not by a value threshold.

    Args:
        sparse: (H, W) depth in metres, 0 = no measurement.
        max_depth: the inversion constant, metres: the paper's (and KITTI's) 100 m; about 10 m indoors
            (NYUv2's cap). Input depths beyond it are ignored, as in the paper, where they invert to
            negative values and count as empty. Otherwise the morphology does not depend on it.
        extrapolate: step 4 (extend to the top + large fill).
        blur: ``"gaussian"`` (default), ``"bilateral"`` or ``"none"``.
        fill_remaining: nearest-fill whatever is still empty after step 4.

    Returns:
        (H, W) float32 depth in metres (0 only where nothing could be filled and ``fill_remaining`` is off).
    """
    s = _check_sparse(sparse)
    if not (np.isfinite(max_depth) and max_depth > 0):
        raise ValueError(f"max_depth: expected a positive number of metres, got {max_depth!r}")
    s = np.where(s <= max_depth, s, np.float32(0.0))  # as in the paper: beyond max_depth inverts to < 0 = empty
    if not (s > 0).any():
        raise ValueError(f"max_depth: every input depth exceeds max_depth={max_depth} m; "
                         "use 100 m for KITTI, about 10 m indoors")
    if blur not in ("bilateral", "gaussian", "none"):
        raise ValueError(f"blur: expected 'bilateral', 'gaussian' or 'none', got {blur!r}")
    inv = np.where(s > 0, np.float32(max_depth) - s, np.float32(_EMPTY)).astype(np.float32)
    inv = cv2.dilate(inv, DIAMOND_KERNEL_5)                                   # 1
    inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, _square(5))                  # 2
    inv = _fill_empty(inv, cv2.dilate(inv, _square(7)))                      # 3
    if extrapolate:                                                           # 4
        filled = inv >= 0
        has, top = filled.any(axis=0), filled.argmax(axis=0)
        cols = np.arange(inv.shape[1])
        above = (np.arange(inv.shape[0])[:, None] < top[None, :]) & has[None, :]
        inv = np.where(above, inv[top, cols][None, :], inv).astype(np.float32)
        inv = _fill_empty(inv, cv2.dilate(inv, _square(31)))
    filled = inv >= 0
    if fill_remaining and not filled.all():  # beyond the paper: so that the blurs never see empty pixels
        inv = inv.reshape(-1)[_nearest_index(filled)]
        filled = np.ones_like(filled)
    inv = np.where(filled, cv2.medianBlur(inv, 5), inv)                       # 5
    if blur == "bilateral":
        inv = np.where(filled, cv2.bilateralFilter(inv, 5, 1.5, 2.0), inv)
    elif blur == "gaussian":
        inv = np.where(filled, cv2.GaussianBlur(inv, (5, 5), 0), inv)
    return np.where(filled, np.float32(max_depth) - inv, 0.0).astype(np.float32)  # 6


# ----------------------------------------------------------------------------- predictors


@dataclass
class Baseline:
    """A classical method as a predictor ``(rgb, sparse, K) -> depth``; ``rgb`` and ``K`` are unused."""

    name: str
    fn: Callable[..., np.ndarray]
    kwargs: dict = field(default_factory=dict)

    def __call__(self, rgb: np.ndarray, sparse: np.ndarray, K: np.ndarray) -> np.ndarray:
        return self.fn(sparse, **self.kwargs)

    def describe(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self.kwargs.items())
        return f"{self.name}({args})" if args else self.name


def make_baseline(name: str, max_depth: float = 100.0, **kwargs) -> Baseline:
    """The predictor for a baseline name: ``"nn"`` (:func:`nearest_fill`), ``"linear"`` (:func:`linear_fill`)
    or ``"ipbasic"`` (:func:`ip_basic`).

    Args:
        max_depth: IP-Basic's inversion constant (100 for KITTI, 10 for NYUv2); ignored by ``"nn"``.
        kwargs: further :func:`ip_basic` options.
    """
    if name == "nn":
        return Baseline("nn", nearest_fill)
    if name == "linear":
        return Baseline("linear", linear_fill)
    if name == "ipbasic":
        return Baseline("ipbasic", ip_basic, {"max_depth": float(max_depth), **kwargs})
    raise ValueError(f"baseline: expected one of {BASELINES}, got {name!r}")
