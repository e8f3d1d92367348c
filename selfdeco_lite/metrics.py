"""Depth-completion metrics: one image at a time, averaged per image, reported in the benchmark's units.
Notebook: 08_evaluation_nyuv2_kitti.

For one image with prediction ``p`` and ground truth ``g`` (metres) over the valid pixels ``V``
(``g > 0``, finite, optionally ``min_depth <= g <= max_depth``), ``n = |V|``:

.. math::

    \\mathrm{RMSE} = \\sqrt{\\tfrac1n \\sum (p-g)^2}, \\quad
    \\mathrm{MAE} = \\tfrac1n \\sum |p-g|, \\quad
    \\mathrm{iRMSE} = \\sqrt{\\tfrac1n \\sum (1/p - 1/g)^2}, \\quad
    \\mathrm{iMAE} = \\tfrac1n \\sum |1/p - 1/g|,

    \\mathrm{AbsRel} = \\tfrac1n \\sum |p-g|/g, \\quad
    \\delta_k = \\tfrac1n \\#\\{\\max(p/g, g/p) < 1.25^k\\}.

:func:`depth_metrics` returns them in SI units (m, 1/m, fractions). A data set's score is the **mean
over images** of the per-image values (:func:`aggregate_metrics`, the KITTI devkit's ``statMean``),
not the value over all pixels pooled; the two differ (pooling lets the pixel-rich images dominate).
:func:`to_units` converts for reporting: KITTI reports mm and 1/km, NYUv2 metres; both give delta
in percent (unit systems ``"mm"`` and ``"m"``, :data:`UNITS`).

:func:`photometric_regions` scores a depth map without gt: the photometric error of the neighbouring views
warped onto the target with it, per region -- the training's own signal, used to compare models (or one run's
weights over time) on frames that have no gt.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import torch

__all__ = ["METRIC_KEYS", "REGIONS", "UNITS", "UNIT_ALIASES", "valid_mask", "far_from_points", "sensor_top",
           "beyond_sensor", "blind_top", "region_masks", "depth_metrics", "region_metrics", "photometric_regions",
           "aggregate_metrics", "aggregate_regions", "to_units", "unit_labels"]

METRIC_KEYS = ("rmse", "mae", "irmse", "imae", "abs_rel", "delta1", "delta2", "delta3")
"""The metrics of one image, in this order in tables and JSON."""

REGIONS = ("all", "far", "beyond")
"""The evaluation regions of :func:`region_masks`: every gt pixel, pixels far from every sparse point, and
pixels beyond the sensor (above the top measured pixel of their column)."""

_SQUARED = ("rmse", "irmse")  # pooled as root of the weighted mean square

_PERCENT = {"delta1": ("%", 100.0), "delta2": ("%", 100.0), "delta3": ("%", 100.0)}
UNITS: dict[str, dict[str, tuple[str, float]]] = {
    "si": {"rmse": ("m", 1.0), "mae": ("m", 1.0), "irmse": ("1/m", 1.0), "imae": ("1/m", 1.0),
           "abs_rel": ("1", 1.0), "delta1": ("fraction", 1.0), "delta2": ("fraction", 1.0),
           "delta3": ("fraction", 1.0)},
    "m": {"rmse": ("m", 1.0), "mae": ("m", 1.0), "irmse": ("1/m", 1.0), "imae": ("1/m", 1.0),
          "abs_rel": ("1", 1.0), **_PERCENT},
    "mm": {"rmse": ("mm", 1e3), "mae": ("mm", 1e3), "irmse": ("1/km", 1e3), "imae": ("1/km", 1e3),
           "abs_rel": ("1", 1.0), **_PERCENT},
}
"""Reporting unit systems: metric -> (label, factor applied to the SI value). ``"si"`` is what
:func:`depth_metrics` returns; ``"m"`` is NYUv2's (metres, delta in %); ``"mm"`` is KITTI's server (mm and
1/km, delta in %). An inverse depth of x per metre is 1000 x per kilometre, so RMSE/MAE and iRMSE/iMAE
are all multiplied by 1000 (the devkit computes in m and 1/m)."""

UNIT_ALIASES = {"kitti": "mm", "nyuv2": "m"}
"""Benchmark names accepted wherever a unit system is: ``"kitti"`` -> ``"mm"``, ``"nyuv2"`` -> ``"m"``."""


def _units(units: str) -> str:
    key = UNIT_ALIASES.get(units, units)
    if key not in UNITS:
        raise ValueError(f"units: expected one of {sorted(UNITS) + sorted(UNIT_ALIASES)}, got {units!r}")
    return key


def _as_numpy(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a NumPy array or torch tensor of depths, got {type(x).__name__}") from None


def _check_range(min_depth: float | None, max_depth: float | None) -> None:
    for name, v in (("min_depth", min_depth), ("max_depth", max_depth)):
        if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected None or a finite non-negative number of metres, got {v!r}")
    if min_depth is not None and max_depth is not None and min_depth >= max_depth:
        raise ValueError(f"min_depth ({min_depth}) must be smaller than max_depth ({max_depth})")


def valid_mask(gt, min_depth: float | None = None, max_depth: float | None = None) -> np.ndarray:
    """Pixels that count: ``g`` finite, ``g > 0`` and ``min_depth <= g <= max_depth`` where given.

    Args:
        gt: (...) ground-truth depth in metres, 0 = no measurement (array or tensor).

    Returns:
        Boolean array of ``gt``'s shape.
    """
    _check_range(min_depth, max_depth)
    g = _as_numpy(gt, "gt")
    m = np.isfinite(g) & (g > 0)
    if min_depth is not None:
        m &= g >= min_depth
    if max_depth is not None:
        m &= g <= max_depth
    return m


def far_from_points(sparse, radius: float = 5.0) -> np.ndarray:
    """(H, W) bool: pixels farther than ``radius`` px (Euclidean, pixel centres) from every measured pixel
    (``sparse > 0``) -- where a completion must interpolate or extrapolate, and where blob or lattice
    artefacts around the input points would show. ``gt`` masked with it gives the "far-pixel" metrics."""
    import cv2

    s = _as_numpy(sparse, "sparse")
    if s.ndim != 2:
        raise ValueError(f"sparse: expected (H, W), got {s.shape}")
    if not (s > 0).any():
        return np.ones(s.shape, bool)
    return cv2.distanceTransform((s <= 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) > radius


def sensor_top(sparse) -> np.ndarray:
    """(W,) int: per column ``u``, the first row that is *not* beyond the sensor (see :func:`beyond_sensor`).

    ``top(u) = min {v : sparse(v, u) > 0}`` for a measured column; a column without a measurement takes
    ``top`` linearly interpolated between the nearest measured columns on each side (constant beyond the
    outermost ones), rounded up, so a scan pattern that samples every second column does not make every
    other column "beyond". With no measurement at all, ``top = H`` everywhere.
    """
    s = _as_numpy(sparse, "sparse")
    if s.ndim != 2:
        raise ValueError(f"sparse: expected (H, W), got {s.shape}")
    h, w = s.shape
    measured = s > 0
    cols = np.flatnonzero(measured.any(0))
    if cols.size == 0:
        return np.full(w, h, dtype=np.int64)
    top_measured = measured.argmax(0)[cols].astype(np.float64)
    return np.ceil(np.interp(np.arange(w), cols, top_measured) - 1e-9).astype(np.int64)


def beyond_sensor(sparse) -> np.ndarray:
    """(H, W) bool: pixels **above the top measured pixel of their column** -- what a LiDAR whose beams
    all point below some elevation never sees (the paper's ceiling case, Sec. V-A and Fig. 7).

    A pixel ``(u, v)`` is beyond the sensor when ``v < top(u)`` (:func:`sensor_top`: the top measured row,
    interpolated across columns without a measurement). With no measurement at all, every pixel is.
    Convention: rows grow downwards, pixel centres at integers.

    >>> s = np.zeros((4, 3), np.float32); s[2, 0] = s[1, 2] = 1.0
    >>> beyond_sensor(s).astype(int)
    array([[1, 1, 1],
           [1, 1, 0],
           [0, 0, 0],
           [0, 0, 0]])
    """
    top = sensor_top(sparse)
    h = _as_numpy(sparse, "sparse").shape[0]
    return np.arange(h)[:, None] < top[None, :]


def blind_top(sparse) -> float:
    """The fraction of the image's rows above the top sparse point: ``min {v : sparse(v, u) > 0 for some u} / H``,
    NaN without a point. A sensor whose beams all point below some elevation leaves the top rows blind (a
    16-beam LiDAR 1-31 degrees below the optical axis: about half the rows); points drawn uniformly over the image
    reach the top row (500 points in 180 rows: 0 in most frames).

    >>> s = np.zeros((4, 3), np.float32); s[2, 0] = s[3, 2] = 1.0
    >>> blind_top(s)
    0.5
    """
    s = _as_numpy(sparse, "sparse")
    if s.ndim != 2:
        raise ValueError(f"sparse: expected (H, W), got {s.shape}")
    rows = np.flatnonzero((s > 0).any(1))
    return float(rows[0]) / s.shape[0] if rows.size else float("nan")


def region_masks(sparse, far_radius: float = 5.0) -> dict[str, np.ndarray]:
    """``{region: (H, W) bool}`` for :data:`REGIONS`: ``"all"`` (every pixel), ``"far"``
    (:func:`far_from_points` with ``far_radius`` px) and ``"beyond"`` (:func:`beyond_sensor`). The metrics of a
    region are those of the ground truth masked by it (:func:`region_metrics`)."""
    s = _as_numpy(sparse, "sparse")
    return {"all": np.ones(s.shape, bool), "far": far_from_points(s, far_radius), "beyond": beyond_sensor(s)}


def region_metrics(pred, gt, sparse, far_radius: float = 5.0, min_depth: float | None = None,
                   max_depth: float | None = None) -> dict[str, dict[str, float] | None]:
    """:func:`depth_metrics` of one image on each region of :func:`region_masks` of its sparse input.

    Args:
        pred, gt: (H, W) metres, as for :func:`depth_metrics`.
        sparse: (H, W) the sparse input the prediction was made from (metres, 0 = none).
        far_radius: pixels farther than this from every sparse point form the ``"far"`` region.
        min_depth, max_depth: evaluation range on the ground truth.

    Returns:
        ``{region: metrics}``, ``None`` for a region with no valid ground-truth pixel in this image (e.g. no
        gt above the top beam); ``"all"`` raises like :func:`depth_metrics` when the image has none.
    """
    g = _as_numpy(gt, "gt")
    out: dict[str, dict[str, float] | None] = {}
    for name, mask in region_masks(sparse, far_radius).items():
        if mask.shape != g.shape:
            raise ValueError(f"sparse has shape {mask.shape} but gt has shape {g.shape}; they must match")
        g_r = np.where(mask, g, 0.0)
        has = valid_mask(g_r, min_depth, max_depth).any()
        out[name] = depth_metrics(pred, g_r, min_depth, max_depth) if has or name == "all" else None
    return out


def photometric_regions(depth: torch.Tensor, rgb: torch.Tensor, sources: torch.Tensor, T_s_t: torch.Tensor,
                        pose_valid: torch.Tensor, K: torch.Tensor, sparse, far_radius: float = 5.0,
                        alpha: float = 0.85) -> dict[str, float | None]:
    """The gt-free score of one depth map: how well it warps the neighbouring views onto the target, per region.

    .. math:: e(p) = \\min_{s \\,:\\, p \\text{ usable in } s}
              L_{ph}\\big(I_t, I_s\\langle \\pi(K T_{s\\_t} D(p) K^{-1} p) \\rangle\\big)(p), \\qquad
              E_R = \\frac{1}{|R \\cap U|} \\sum_{p \\in R \\cap U} e(p)

    with ``L_ph`` the training's photometric error (:func:`selfdeco_lite.losses.photometric`, SSIM + L1 with
    weight ``alpha``), the per-pixel minimum over the sources whose pose is valid and where the warp lands inside
    the source (``U``: pixels usable in at least one source), and ``R`` a region of
    :func:`region_masks` of the sparse input. No auto-mask: it depends on the depth map
    being scored, and the score must compare depth maps on the same pixels. Lower is better; a depth map that
    reproduces the views' geometry scores lower than one that does not, wherever the image has texture.

    Args:
        depth: (H, W) or (1, 1, H, W) metres, > 0 (a tensor or an array).
        rgb: (3, H, W) target image in [0, 1].
        sources: (S, 3, H, W) source images in [0, 1].
        T_s_t: (S, 4, 4) target-to-source poses (metres); pose_valid: (S,) bool.
        K: (3, 3) intrinsics at this size.
        sparse: (H, W) the sparse input (metres, 0 = none): defines the regions.

    Returns:
        ``{region: mean error}`` for :data:`REGIONS`, ``None`` where no pixel of the region
        is usable in any source.
    """
    from .losses import min_reprojection, photometric
    from .warp import inverse_warp

    d = torch.as_tensor(depth)
    if d.shape not in (rgb.shape[-2:], (1, 1, *rgb.shape[-2:])):
        raise ValueError(f"depth: expected (H, W) = {tuple(rgb.shape[-2:])} like rgb, got {tuple(d.shape)}")
    d = d.to(rgb.dtype).reshape(1, 1, *rgb.shape[-2:])
    if not bool((d > 0).all()) or not bool(torch.isfinite(d).all()):
        raise ValueError("depth: expected positive, finite metres everywhere")
    if sources.dim() != 4 or sources.shape[1:] != rgb.shape or T_s_t.shape != (sources.shape[0], 4, 4):
        raise ValueError(f"sources / T_s_t: expected (S, 3, H, W) like rgb {tuple(rgb.shape)} and (S, 4, 4), got "
                         f"{tuple(sources.shape)} and {tuple(T_s_t.shape)}")
    target = rgb[None]
    errors, valid = [], []
    for s in range(sources.shape[0]):
        warped, ok = inverse_warp(sources[s][None], d, T_s_t[s][None].to(rgb.dtype), K[None].to(rgb.dtype))
        errors.append(photometric(warped, target, alpha))
        valid.append(ok & bool(pose_valid[s]))
    err = min_reprojection(errors, None, valid=valid).loss[0, 0]
    usable = torch.stack(valid).any(0)[0, 0]
    out: dict[str, float | None] = {}
    for name, mask in region_masks(sparse, far_radius).items():
        m = torch.from_numpy(mask) & usable
        out[name] = float(err[m].mean()) if bool(m.any()) else None
    return out


def depth_metrics(pred, gt, min_depth: float | None = None, max_depth: float | None = None) -> dict[str, float]:
    """All metrics of one image in SI units (see the module docstring for the formulas).

    Args:
        pred: predicted depth in metres, any shape (e.g. (H, W)), NumPy array or torch tensor.
        gt: ground truth of the same shape, metres, 0 (or NaN) = no measurement.
        min_depth, max_depth: optional evaluation range on the ground truth (NYUv2: ``max_depth=10``).

    Returns:
        ``{"rmse", "mae" (m), "irmse", "imae" (1/m), "abs_rel", "delta1", "delta2", "delta3" (fractions),
        "n_valid" (int)}``, computed in float64.

    Raises:
        ValueError: shapes differ; no valid pixel; the prediction is NaN/inf or not positive at a valid
            pixel (fill holes first, e.g. with :func:`selfdeco_lite.baselines.nearest_fill`, as the KITTI
            devkit does before it evaluates).
    """
    p, g = _as_numpy(pred, "pred"), _as_numpy(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred has shape {p.shape} but gt has shape {g.shape}; they must match")
    m = valid_mask(g, min_depth, max_depth)
    n = int(m.sum())
    if n == 0:
        rng = f" inside [{min_depth}, {max_depth}] m" if min_depth is not None or max_depth is not None else ""
        raise ValueError(f"gt: no valid ground-truth pixel (gt > 0{rng}); cannot evaluate an empty set")
    p, g = p[m], g[m]
    if not np.isfinite(p).all():
        raise ValueError(f"pred: {int((~np.isfinite(p)).sum())} NaN/inf values at valid ground-truth pixels")
    if (p <= 0).any():
        raise ValueError(f"pred: {int((p <= 0).sum())} non-positive depths at valid ground-truth pixels; "
                         "every evaluated pixel needs a positive prediction (fill holes before evaluating)")
    e, ie = p - g, 1.0 / p - 1.0 / g
    ratio = np.maximum(p / g, g / p)
    out = {"rmse": float(np.sqrt(np.mean(e * e))), "mae": float(np.mean(np.abs(e))),
           "irmse": float(np.sqrt(np.mean(ie * ie))), "imae": float(np.mean(np.abs(ie))),
           "abs_rel": float(np.mean(np.abs(e) / g))}
    for k in (1, 2, 3):
        out[f"delta{k}"] = float(np.mean(ratio < 1.25 ** k))
    out["n_valid"] = n
    return out


def aggregate_metrics(per_image: Iterable[Mapping[str, float]], weighting: str = "image") -> dict[str, float]:
    """Combine per-image metrics into one score per metric.

    ``weighting="image"`` (the benchmarks, KITTI devkit ``statMean``): the plain mean over images,
    ``\\bar{m} = \\frac1N \\sum_i m_i``.

    ``weighting="pixel"`` (what some third-party code does; for comparison only): every valid pixel of
    every image weighs the same, ``\\sum_i n_i m_i / \\sum_i n_i``, and for RMSE / iRMSE the root of the
    pooled mean square, ``\\sqrt{\\sum_i n_i m_i^2 / \\sum_i n_i}``. Needs ``n_valid`` per image.

    Args:
        per_image: dicts from :func:`depth_metrics` (extra keys are ignored).

    Returns:
        The metrics of :data:`METRIC_KEYS` plus ``n_images`` and ``n_valid`` (total valid pixels).
    """
    rows = list(per_image)
    if not rows:
        raise ValueError("per_image: no images to aggregate")
    if weighting not in ("image", "pixel"):
        raise ValueError(f"weighting: expected 'image' or 'pixel', got {weighting!r}")
    missing = [k for k in METRIC_KEYS if any(k not in r for r in rows)]
    if missing:
        raise ValueError(f"per_image: every entry needs the keys {METRIC_KEYS}; missing {missing}")
    has_n = all("n_valid" in r for r in rows)
    if weighting == "pixel" and not has_n:
        raise ValueError("per_image: weighting='pixel' needs 'n_valid' in every entry")
    out: dict[str, float] = {}
    if weighting == "image":
        for k in METRIC_KEYS:
            out[k] = float(np.mean([r[k] for r in rows]))
    else:
        w = np.array([r["n_valid"] for r in rows], dtype=np.float64)
        for k in METRIC_KEYS:
            v = np.array([r[k] for r in rows], dtype=np.float64)
            out[k] = float(np.sqrt(np.sum(w * v * v) / w.sum())) if k in _SQUARED else float(np.sum(w * v) / w.sum())
    out["n_images"] = len(rows)
    if has_n:
        out["n_valid"] = int(sum(int(r["n_valid"]) for r in rows))
    return out


def aggregate_regions(per_image: Iterable[Mapping[str, Mapping[str, float] | None]]) -> dict[str, dict | None]:
    """Per region, :func:`aggregate_metrics` over the images that have ground truth in it (``None`` where no
    image has): ``n_images`` then counts those images, so a region's mean never averages in empty images."""
    rows = list(per_image)
    names = list(rows[0]) if rows else []
    out: dict[str, dict | None] = {}
    for name in names:
        have = [r[name] for r in rows if r.get(name) is not None]
        out[name] = aggregate_metrics(have) if have else None
    return out


def to_units(metrics: Mapping[str, float], units: str) -> dict[str, float]:
    """Convert SI metrics for reporting: ``units`` is ``"si"``, ``"m"`` / ``"nyuv2"`` (m, %) or
    ``"mm"`` / ``"kitti"`` (mm, 1/km, %). Keys outside :data:`METRIC_KEYS` (``n_valid``, names, ...) pass
    through unchanged.
    """
    table = UNITS[_units(units)]
    return {k: (float(v) * table[k][1] if k in table else v) for k, v in metrics.items()}


def unit_labels(units: str) -> dict[str, str]:
    """``{metric: unit label}`` for a unit system, e.g. ``{"rmse": "mm", "irmse": "1/km", ...}`` for ``"kitti"``."""
    return {k: v[0] for k, v in UNITS[_units(units)].items()}
