"""Colormaps and figures. Every function returns a ``matplotlib.figure.Figure`` and never shows it.

Depth is drawn with ``turbo`` on a shared range (so panels are comparable); pixels without a value
are grey.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

__all__ = ["colorize_depth", "overlay_sparse", "depth_panels", "save_figure", "depth_range", "training_curves"]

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


def depth_panels(panels: Sequence[tuple[str, np.ndarray]], vmin: float | None = None, vmax: float | None = None,
                 ncols: int | None = None, panel_width: float = 3.0) -> Figure:
    """A row (or grid) of titled panels. Each panel is (H, W, 3) uint8/float RGB or (H, W) depth."""
    depths = [p for _, p in panels if np.asarray(p).ndim == 2]
    if depths and (vmin is None or vmax is None):
        vmin, vmax = depth_range(*depths)
    n = len(panels)
    ncols = ncols or n
    nrows = int(np.ceil(n / ncols))
    h, w = np.asarray(panels[0][1]).shape[:2]
    fig = Figure(figsize=(panel_width * ncols, panel_width * ncols * h / w / ncols * nrows + 0.4 * nrows))
    for i, (title, img) in enumerate(panels):
        ax = fig.add_subplot(nrows, ncols, i + 1)
        img = np.asarray(img)
        ax.imshow(colorize_depth(img, vmin, vmax) if img.ndim == 2 else img, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 100) -> Path:
    """Save ``fig`` as PNG atomically (creating folders)."""
    from .io import atomic_write

    path = Path(path)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path


def training_curves(log_csv: str | Path, val_csv: str | Path | None = None) -> Figure:
    """Loss parts against step (left) and validation RMSE / MAE against step (right, if logged)."""
    import csv

    def read(path):
        with open(path) as f:
            rows = list(csv.DictReader(f))
        return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}

    log = read(log_csv)
    val = read(val_csv) if val_csv is not None and Path(val_csv).exists() else {}
    fig = Figure(figsize=(10, 3.5))
    ax = fig.add_subplot(1, 2, 1)
    for key in ("loss", "photo", "depth", "smooth", "supervised_l1"):
        if key in log:
            ax.plot(log["step"], log[key], label=key)
    ax.set_xlabel("step"), ax.set_yscale("log"), ax.legend(fontsize=8), ax.set_title("training loss")
    ax = fig.add_subplot(1, 2, 2)
    for key in ("rmse", "mae"):
        if key in val:
            ax.plot(val["step"], val[key], "o-", label=f"val {key} (m)")
    ax.set_xlabel("step"), ax.set_title("validation"), ax.legend(fontsize=8) if val else None
    fig.tight_layout()
    return fig
