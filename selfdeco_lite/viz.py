"""Colormaps and figures. Every function returns a ``matplotlib.figure.Figure`` and never shows it.
Notebook: used by every notebook.

Depth is drawn with ``turbo`` on a shared range (so panels are comparable); pixels without a value
are grey.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

__all__ = ["colorize_depth", "overlay_sparse", "depth_panels", "error_panels", "save_figure", "depth_range",
           "training_curves", "imshow_values", "mark_sensor_top"]

INVALID_GREY = np.array([0.5, 0.5, 0.5])


def depth_range(*depths: np.ndarray, percentile: float = 99.0) -> tuple[float, float]:
    """A shared ``(vmin, vmax)`` over the valid (> 0) pixels of several depth maps."""
    vals = np.concatenate([np.asarray(d)[np.asarray(d) > 0].ravel() for d in depths])
    if vals.size == 0:
        return 0.0, 1.0
    return float(vals.min()), float(np.percentile(vals, percentile))


def colorize_depth(depth: np.ndarray, vmin: float | None = None, vmax: float | None = None,
                   cmap: str = "turbo") -> np.ndarray:
    """(H, W) metres -> (H, W, 3) float RGB in [0, 1]; near is blue, far is red, 0 is grey."""
    import matplotlib

    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got {d.shape}")
    lo, hi = depth_range(d) if vmin is None or vmax is None else (vmin, vmax)
    rgb = matplotlib.colormaps[cmap](np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1))[..., :3]
    rgb[~(d > 0)] = INVALID_GREY
    return rgb


def overlay_sparse(rgb: np.ndarray, sparse: np.ndarray, vmin: float | None = None, vmax: float | None = None,
                   radius: int = 0) -> np.ndarray:
    """Draw sparse depth points (coloured by depth) over a dimmed RGB image. Returns (H, W, 3) float."""
    import cv2

    img = np.asarray(rgb, dtype=np.float64) / 255.0 * 0.6
    s = np.asarray(sparse)
    if radius > 0:  # make isolated points visible on small figures
        k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        grown = cv2.dilate(np.where(s > 0, -s, -np.inf).astype(np.float32), k, borderType=cv2.BORDER_CONSTANT,
                           borderValue=-np.inf)  # keeps the nearest depth
        s = np.where(np.isfinite(grown), -grown, 0.0)
    col = colorize_depth(s, *(depth_range(s) if vmin is None or vmax is None else (vmin, vmax)))
    m = s > 0
    img[m] = col[m]
    return img


def _masked(img: np.ndarray, zero_invalid: bool) -> np.ma.MaskedArray:
    """(H, W) values with non-finite (and, for depth, non-positive) pixels masked."""
    d = np.asarray(img, dtype=np.float64)
    bad = ~np.isfinite(d) | ((d <= 0) if zero_invalid else False)
    return np.ma.masked_array(np.where(bad, 0.0, d), mask=bad)


def _auto_range(values: Sequence[np.ndarray], zero_invalid: bool) -> tuple[float, float]:
    """Depth: :func:`depth_range` over the valid pixels; errors: (0, 99th percentile of the finite values)."""
    if zero_invalid:
        return depth_range(*[np.where(np.isfinite(v), v, 0) for v in values])
    finite = np.concatenate([np.asarray(v, np.float64)[np.isfinite(v)].ravel() for v in values])
    return 0.0, float(np.percentile(finite, 99)) if finite.size else 1.0


def imshow_values(ax, values: np.ndarray, vmin: float, vmax: float, cmap: str = "turbo",
                  zero_invalid: bool = True):
    """Draw (H, W) values on ``ax`` with ``cmap`` over ``[vmin, vmax]``, invalid pixels grey; returns the
    ``AxesImage`` for ``fig.colorbar(image, ax=..., label="depth (m)")``."""
    import matplotlib

    colormap = matplotlib.colormaps[cmap].with_extremes(bad=INVALID_GREY)
    return ax.imshow(_masked(values, zero_invalid), cmap=colormap, vmin=vmin, vmax=vmax, interpolation="nearest")


def depth_panels(panels: Sequence[tuple[str, np.ndarray]], vmin: float | None = None, vmax: float | None = None,
                 ncols: int | None = None, panel_width: float = 3.0, label: str = "depth (m)",
                 cmap: str = "turbo", zero_invalid: bool = True, colorbar: bool | None = None) -> Figure:
    """A row (or grid) of titled panels with one shared colour range and one colorbar.

    Each panel is (H, W, 3) uint8/float RGB (drawn as is) or (H, W) values (depth in metres, or an error map):
    every (H, W) panel is drawn with ``cmap`` on the same ``[vmin, vmax]`` (default: :func:`depth_range`
    over them) and one colorbar labelled ``label`` sits to the right of the figure. Invalid pixels are
    grey: non-finite values and, with ``zero_invalid`` (depth, where 0 means "no measurement"), values
    <= 0. For error maps use :func:`error_panels`.

    RGB panels that show depth (:func:`overlay_sparse`) must be coloured on the same range: pass the
    figure's ``vmin, vmax`` to both. ``colorbar`` (default: when there is an (H, W) panel, or when
    ``vmin`` and ``vmax`` are given) draws the colorbar even for a figure of overlays only.
    """
    values = [np.asarray(p) for _, p in panels if np.asarray(p).ndim == 2]
    if values and (vmin is None or vmax is None):
        lo, hi = _auto_range(values, zero_invalid)
        vmin, vmax = lo if vmin is None else vmin, hi if vmax is None else vmax
    n = len(panels)
    ncols = ncols or n
    nrows = int(np.ceil(n / ncols))
    h, w = np.asarray(panels[0][1]).shape[:2]
    extra = 0.9 if values or (vmin is not None and vmax is not None) else 0.0  # room for the colorbar
    fig = Figure(figsize=(panel_width * ncols + extra, panel_width * h / w * nrows + 0.45 * nrows),
                 layout="constrained")
    axes, image = [], None
    for i, (title, img) in enumerate(panels):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        img = np.asarray(img)
        if img.ndim == 2:
            image = imshow_values(ax, img, vmin, vmax, cmap, zero_invalid)
        else:
            ax.imshow(img, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_visible(False)
        axes.append(ax)
    if colorbar is None:
        colorbar = image is not None or (vmin is not None and vmax is not None)
    if colorbar:
        if image is None:  # overlays only: a colorbar for the range they were drawn with
            import matplotlib

            if vmin is None or vmax is None:
                raise ValueError("colorbar: a figure without (H, W) panels needs vmin and vmax for its colorbar")
            image = matplotlib.cm.ScalarMappable(matplotlib.colors.Normalize(vmin, vmax), cmap)
        fig.colorbar(image, ax=axes, label=label, shrink=0.9, fraction=0.04, pad=0.01)
    return fig


def error_panels(panels: Sequence[tuple[str, np.ndarray]], vmax: float | None = None, ncols: int | None = None,
                 panel_width: float = 3.0, label: str = "|error| (m)", cmap: str = "magma") -> Figure:
    """Error maps (H, W) (NaN where there is no ground truth) on one range ``[0, vmax]`` with one colorbar.

    ``vmax`` defaults to the 99th percentile over all panels, so a reader compares methods by colour.
    """
    return depth_panels(panels, vmin=0.0, vmax=vmax, ncols=ncols, panel_width=panel_width, label=label, cmap=cmap,
                        zero_invalid=False)


def mark_sensor_top(fig: Figure, sparse: np.ndarray, skip: int = 0, color: str = "white") -> Figure:
    """Draw the boundary of the region beyond the sensor (:func:`selfdeco_lite.metrics.sensor_top`: above the
    top measured pixel of each column) as a dashed line on every image panel of ``fig`` after the first
    ``skip``; returns ``fig``. Pixel centres at integers: the line runs half a pixel above row ``top(u)``."""
    from .metrics import sensor_top

    top = sensor_top(sparse) - 0.5
    u = np.arange(top.size)
    for ax in [a for a in fig.axes if a.images][skip:]:
        ax.plot(u, top, ls="--", lw=0.9, color=color)
        ax.set_xlim(-0.5, top.size - 0.5), ax.set_ylim(sparse.shape[0] - 0.5, -0.5)
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 100) -> Path:
    """Save ``fig`` as PNG atomically (creating folders)."""
    from .io import atomic_write

    path = Path(path)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path


def training_curves(log_csv: str | Path, val_csv: str | Path | None = None) -> Figure:
    """One panel per logged loss term against step (each on its own scale: the sparse-depth term is a sum
    over the measured pixels, orders of magnitude above the photometric mean), and a validation RMSE / MAE
    panel (metres) only when ``val_csv`` holds rows."""
    import csv

    def read(path):
        with open(path) as f:
            rows = list(csv.DictReader(f))
        return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}

    log = read(log_csv)
    val = read(val_csv) if val_csv is not None and Path(val_csv).exists() else {}
    terms = [(k, t) for k, t in (("loss", "total loss"), ("photo", "photometric"), ("depth", "sparse depth (sum)"),
                                 ("smooth", "smoothness"), ("supervised_l1", "supervised L1 (m)")) if k in log]
    n = len(terms) + bool(val)
    fig = Figure(figsize=(2.6 * max(n, 1), 2.6), layout="constrained")
    for i, (key, title) in enumerate(terms):
        ax = fig.add_subplot(1, n, i + 1)
        ax.plot(log["step"], log[key], lw=1)
        ax.set_title(title, fontsize=9), ax.set_xlabel("step", fontsize=8), ax.tick_params(labelsize=7)
    if val:
        ax = fig.add_subplot(1, n, n)
        for key in ("rmse", "mae"):
            if key in val:
                ax.plot(val["step"], val[key], "o-", label=key)
        ax.set_title("validation (m)", fontsize=9), ax.set_xlabel("step", fontsize=8), ax.legend(fontsize=7)
    return fig
