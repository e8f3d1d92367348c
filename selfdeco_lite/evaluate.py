"""Evaluation protocols: sequence folders, NYUv2 (654 official test images) and KITTI (val_selection_cropped).

Notebook: 08_evaluation_nyuv2_kitti.

A **predictor** is any callable ``(rgb (H, W, 3) uint8, sparse (H, W) metres, K (3, 3)) -> depth (H, W)
metres`` (NumPy or torch). The classical baselines are predictors (:func:`selfdeco_lite.baselines.make_baseline`);
a trained checkpoint becomes one through :func:`make_predictor` (:class:`selfdeco_lite.predict.ModelPredictor`).

Every protocol returns the same dict (and ``--json`` writes it)::

    {"protocol": "nyuv2", "predictor": "ipbasic(max_depth=10.0)", "units": {"system": "m", "rmse": "m", ...},
     "mean": {"rmse": ..., "mae": ..., "irmse": ..., "imae": ..., "abs_rel": ..., "delta1": ..., "delta2": ...,
              "delta3": ..., "n_images": 654, "n_valid": ...},
     "per_image": [{"index": 0, "rmse": ..., ..., "n_valid": ...}, ...],
     "settings": {...}, "seconds": ...}

``mean`` is the per-image average (KITTI devkit ``statMean``); ``mean`` and ``per_image`` are in the
protocol's reporting units (NYUv2 and folders: m, 1/m and %; KITTI: mm, 1/km and %).

With ``regions=True`` (the folder protocol, ``evaluate --regions``) the dict also holds ``"regions"``:
``{"all": mean, "far": mean, "beyond": mean}`` -- every gt pixel, the pixels farther than ``far_radius`` px
from every sparse point, and the pixels **beyond the sensor** (above the top measured pixel of their column,
:func:`selfdeco_lite.metrics.beyond_sensor`), each averaged over the images that have gt in it (its own
``n_images``; ``None`` when no image has) -- and each ``per_image`` entry a ``"regions"`` dict of the same form.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from . import io
from .baselines import make_baseline
from .datasets import kitti, nyuv2
from .geometry import sample_sparse
from .metrics import (
    METRIC_KEYS,
    REGIONS,
    aggregate_metrics,
    aggregate_regions,
    depth_metrics,
    photometric_regions,
    region_metrics,
    to_units,
    unit_labels,
)
from .utils import markdown_table, progress_bar

__all__ = ["Predictor", "make_predictor", "predict", "markdown_table", "kitti_interpolate_background",
           "evaluate_folder", "evaluate_regions", "evaluate_photometric", "evaluate_nyuv2", "evaluate_kitti",
           "format_table", "format_region_table", "format_photometric_table", "REGION_LABELS", "PHOTOMETRIC_LABELS",
           "write_results"]

Predictor = Callable[[np.ndarray, np.ndarray, np.ndarray], "np.ndarray | torch.Tensor"]

# ----------------------------------------------------------------------------- predictors


def make_predictor(baseline: str | None = None, checkpoint: str | Path | None = None,
                   predictor: Predictor | None = None, max_depth: float = 100.0, device: str = "cpu",
                   size: tuple[int, int] | str | None = None) -> Predictor:
    """The one place a predictor comes from; exactly one of the three sources.

    Args:
        baseline: ``"nn"`` or ``"ipbasic"`` (:data:`selfdeco_lite.baselines.BASELINES`).
        checkpoint: a trained model's ``checkpoint.pt`` (or the shipped weights), loaded by
            :func:`selfdeco_lite.predict.load_predictor`.
        predictor: any callable ``(rgb, sparse, K) -> depth``, returned as is (e.g. a lambda around a model).
        max_depth: IP-Basic's inversion depth (KITTI 100 m, NYUv2 10 m).
        device: for checkpoints.
        size: for checkpoints, the size the network runs at (:class:`selfdeco_lite.predict.ModelPredictor`).
    """
    given = [x is not None for x in (baseline, checkpoint, predictor)]
    if sum(given) != 1:
        raise ValueError("make_predictor: give exactly one of baseline=, checkpoint= or predictor=")
    if predictor is not None:
        if not callable(predictor):
            raise ValueError("predictor: expected a callable (rgb, sparse, K) -> depth, "
                             f"got {type(predictor).__name__}")
        return predictor
    if baseline is not None:
        return make_baseline(baseline, max_depth=max_depth)
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    from .predict import load_predictor  # torch model code only when a checkpoint is evaluated

    return load_predictor(path, device, size=size)


def _describe(predictor: Predictor) -> str:
    if hasattr(predictor, "describe"):
        return predictor.describe()
    return getattr(predictor, "__name__", type(predictor).__name__)


def predict(predictor: Predictor, rgb: np.ndarray, sparse: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Run a predictor and check its output: (H, W) (or (1, H, W), (1, 1, H, W)) -> float32 (H, W) NumPy."""
    out = predictor(rgb, sparse, K)
    if isinstance(out, torch.Tensor):
        out = out.detach().to("cpu", torch.float32).numpy()
    out = np.asarray(out, dtype=np.float32)
    while out.ndim > 2 and out.shape[0] == 1:
        out = out[0]
    if out.shape != sparse.shape:
        raise ValueError(f"predictor {_describe(predictor)} returned shape {out.shape} for an input of {sparse.shape}")
    return out


def kitti_interpolate_background(depth: np.ndarray) -> np.ndarray:
    """Fill missing (<= 0) predictions as the KITTI devkit does before evaluating (``interpolateBackground``).

    Per row: a gap between two valid pixels takes the smaller (nearer) of the two; a gap at the start
    or end of the row takes the first / last valid value. Per column, what is still empty (rows with no
    valid pixel at all) takes the nearest valid value above or below: the first valid value for pixels
    above it, the last for pixels below, and (beyond the devkit, which leaves them undefined) the
    smaller of the two neighbours between them.

    Args:
        depth: (H, W) predicted depth in metres, <= 0 (or NaN) = missing.

    Returns:
        (H, W) float32; unchanged where valid; still 0 only if the input had no valid pixel.
    """
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    if d.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got {d.shape}")

    def fill_rows(a: np.ndarray) -> np.ndarray:
        valid = a > 0
        n = a.shape[1]
        idx = np.arange(n)[None, :]
        left = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
        right = np.flip(np.minimum.accumulate(np.flip(np.where(valid, idx, n), axis=1), axis=1), axis=1)
        rows = np.arange(a.shape[0])[:, None]
        lv = np.where(left >= 0, a[rows, np.clip(left, 0, n - 1)], np.inf)
        rv = np.where(right < n, a[rows, np.clip(right, 0, n - 1)], np.inf)
        fill = np.minimum(lv, rv)
        return np.where(valid, a, np.where(np.isfinite(fill), fill, 0.0)).astype(np.float32)

    return fill_rows(fill_rows(d).T).T


# ----------------------------------------------------------------------------- protocols


def _finish(protocol: str, predictor: Predictor, units: str, per_image: list[dict], settings: dict,
            t0: float) -> dict:
    if not per_image:
        raise ValueError(f"{protocol}: nothing was evaluated")
    mean = aggregate_metrics(per_image)
    return {"protocol": protocol, "predictor": _describe(predictor),
            "units": {"system": units, **unit_labels(units)}, "mean": to_units(mean, units),
            "per_image": [to_units(r, units) for r in per_image], "settings": settings,
            "seconds": time.perf_counter() - t0}


def _folder_frames(data: str | Path) -> list[tuple[io.SequenceFolder, int]]:
    """(sequence, frame index) of every frame of every sequence folder with ``gt/`` at or below ``data``."""
    seqs = [s for s in map(io.read_sequence, io.find_sequences(data)) if s.has_gt]
    if not seqs:
        raise ValueError(f"{data}: no sequence folder with gt/ (ground truth) found; the folder protocol needs gt")
    return [(s, i) for s in seqs for i in range(len(s))]


def evaluate_folder(data: str | Path, predictor: Predictor, min_depth: float | None = None,
                    max_depth: float | None = None, units: str = "m", limit: int | None = None,
                    progress: bool | None = None, regions: bool = False, far_radius: float = 5.0) -> dict:
    """Evaluate on every frame of every sequence folder with ``gt/`` at or below ``data``.

    The predictor sees each frame's ``rgb``, ``sparse`` and the folder's ``K``; metrics against ``gt``
    within ``[min_depth, max_depth]`` (where given). ``per_image`` entries carry ``sequence`` and ``stem``.
    With ``regions``, also the metrics on each region of :data:`selfdeco_lite.metrics.REGIONS` (see the
    module docstring); ``far_radius`` (px) defines the ``"far"`` region.
    """
    t0 = time.perf_counter()
    jobs = _folder_frames(data)[:limit]
    per_image = []
    for seq, i in progress_bar(jobs, desc="evaluate", enabled=progress):
        f = seq.frame(i)
        pred = predict(predictor, f.rgb, f.sparse, seq.K)
        if regions:
            reg = region_metrics(pred, f.gt, f.sparse, far_radius, min_depth=min_depth, max_depth=max_depth)
            per_image.append({"sequence": seq.name, "stem": f.stem, **reg["all"], "regions": reg})
        else:
            per_image.append({"sequence": seq.name, "stem": f.stem,
                              **depth_metrics(pred, f.gt, min_depth=min_depth, max_depth=max_depth)})
    settings = {"data": str(data), "sequences": len({s.name for s, _ in jobs}), "min_depth": min_depth,
                "max_depth": max_depth}
    if regions:
        settings["far_radius"] = far_radius
    per_region = [r.pop("regions") for r in per_image] if regions else None
    res = _finish("folder", predictor, units, per_image, settings, t0)
    if per_region is not None:
        conv = lambda m: None if m is None else to_units(m, units)  # noqa: E731
        res["regions"] = {k: conv(v) for k, v in aggregate_regions(per_region).items()}
        for row, reg in zip(res["per_image"], per_region):
            row["regions"] = {k: conv(v) for k, v in reg.items()}
    return res


def evaluate_regions(predictors: dict[str, Predictor], data: str | Path, far_radius: float = 5.0,
                     progress: bool | None = False) -> dict[str, dict]:
    """For each named predictor, the folder protocol with regions, flattened for tables: RMSE / MAE / delta1
    on every gt pixel, ``rmse_far`` / ``mae_far`` farther than ``far_radius`` px from every sparse point and
    ``rmse_beyond`` / ``mae_beyond`` beyond the sensor (metres, means over the images that have gt in the
    region; NaN where none has), with the number of ``images`` and ``images_beyond``."""
    out = {}
    for name, predictor in predictors.items():
        reg = evaluate_folder(data, predictor, units="si", progress=progress, regions=True,
                              far_radius=far_radius)["regions"]
        get = lambda r, k, reg=reg: float("nan") if reg[r] is None else reg[r][k]  # noqa: E731
        out[name] = {"rmse": reg["all"]["rmse"], "mae": reg["all"]["mae"], "delta1": reg["all"]["delta1"],
                     "rmse_far": get("far", "rmse"), "mae_far": get("far", "mae"),
                     "rmse_beyond": get("beyond", "rmse"), "mae_beyond": get("beyond", "mae"),
                     "images": reg["all"]["n_images"],
                     "images_beyond": 0 if reg["beyond"] is None else reg["beyond"]["n_images"]}
    return out


def evaluate_photometric(data: str | Path, predictor: Predictor, offsets: Sequence[int] = (-1, 1),
                         pose: str = "pnp", pnp_method: str = "xfeat", far_radius: float = 5.0,
                         limit: int | None = None, progress: bool | None = None) -> dict:
    """The gt-free score (:func:`selfdeco_lite.metrics.photometric_regions`) of a predictor on every frame of the
    sequence folders at or below ``data`` that has all its ``offsets`` sources; no gt is read, so it also ranks
    models on a video that has none (e.g. checkpoints of one run on frames held out from its training).

    Poses: ``"pnp"`` reads the folder's PnP cache (``python -m selfdeco_lite poses DATA`` first), ``"gt"`` its
    ``poses.txt``. A frame whose pose failed scores on its other sources.

    Returns:
        ``{"protocol": "photometric", "predictor", "settings", "regions": {region: {"photometric": mean over the
        images that have usable pixels there, "n_images"} or None}, "per_image": [{"sequence", "stem",
        "regions": {region: value or None}}], "seconds"}``.
    """
    from .data import SequenceDataset, _read_image

    t0 = time.perf_counter()
    ds = SequenceDataset(data, offsets=tuple(offsets), pose=pose, pnp_method=pnp_method, augment=None,
                         cache_mb=0)
    per_image = []
    for n in progress_bar(range(len(ds))[:limit], desc="photometric", enabled=progress):
        k, t = ds.items[n]
        seq, item = ds.sequences[k], ds[n]
        sparse = _read_image(seq, t, "sparse")  # the stored input, as predict() gets it elsewhere; never gt/
        depth = predict(predictor, _read_image(seq, t, "rgb"), sparse, seq.K)
        reg = photometric_regions(torch.from_numpy(depth), item["rgb"], item["sources"], item["T_s_t"],
                                  item["pose_valid"], item["K"], sparse, far_radius)
        per_image.append({"sequence": seq.name, "stem": seq.stems[t], "regions": reg})
    if not per_image:
        raise ValueError(f"{data}: nothing was scored")
    regions: dict[str, dict | None] = {}
    for r in REGIONS:
        vals = [p["regions"][r] for p in per_image if p["regions"][r] is not None]
        regions[r] = {"photometric": float(np.mean(vals)), "n_images": len(vals)} if vals else None
    return {"protocol": "photometric", "predictor": _describe(predictor),
            "settings": {"data": str(data), "offsets": [int(o) for o in offsets], "pose": pose,
                         "pnp_method": pnp_method, "far_radius": far_radius},
            "regions": regions, "per_image": per_image, "seconds": time.perf_counter() - t0}


def evaluate_nyuv2(mat_path: str | Path, predictor: Predictor, split_path: str | Path | None = None,
                   samples: int = 500, seed: int = 0, size: str = "crop", max_depth: float = nyuv2.NYU_MAX_DEPTH,
                   clamp: bool = True, limit: int | None = None, indices: Sequence[int] | None = None,
                   progress: bool | None = None) -> dict:
    """The NYUv2 depth-completion protocol on the labeled ``.mat``.

    For each test image (``split_path``'s ``testNdxs``: the 654 official ones; without a split file every
    image in the file, or the 0-based ``indices`` given):

    1. :func:`selfdeco_lite.nyuv2.nyuv2_protocol`: 240x320 resize + 228x304 centre crop (``size="crop"``)
       or native 480x640, with ``K`` adjusted;
    2. ground truth valid where ``0 < g <= max_depth`` (10 m);
    3. sparse input = **exactly** ``samples`` pixels drawn uniformly without replacement among the valid
       ground truth (:func:`selfdeco_lite.geometry.sample_sparse`), from a generator seeded by
       ``(seed, image index)`` (:func:`selfdeco_lite.nyuv2.nyuv2_sample_seed`) -- the same points on
       every run, unlike the unseeded Bernoulli sampler of Ma et al., which keeps N only on average;
    4. prediction, clamped to ``[1 mm, max_depth]`` when ``clamp`` (as NLSPN does), then the metrics.

    ``per_image`` entries carry ``index`` (0-based in the ``.mat``). Units: m, 1/m, %.
    """
    t0 = time.perf_counter()
    if samples <= 0:
        raise ValueError(f"samples: expected a positive number of sparse points, got {samples}")
    if indices is not None and split_path is not None:
        raise ValueError("evaluate_nyuv2: give split_path= or indices=, not both")
    if split_path is not None:
        indices = nyuv2.read_nyuv2_split(split_path)["test"]
    n_file = nyuv2.nyuv2_labeled_count(mat_path)
    todo = list(range(n_file) if indices is None else indices)[:limit]
    per_image = []
    for fr in progress_bar(nyuv2.read_nyuv2_labeled(mat_path, todo), total=len(todo), desc="NYUv2",
                       enabled=progress):
        rgb, depth, K = nyuv2.nyuv2_protocol(fr["rgb"], fr["depth"], nyuv2.NYU_K, size=size)
        gt = np.where(depth <= max_depth, depth, 0.0).astype(np.float32)
        sparse = sample_sparse(gt, samples, nyuv2.nyuv2_sample_seed(seed, fr["index"]))
        pred = predict(predictor, rgb, sparse, K)
        if clamp:
            pred = np.clip(pred, 1e-3, max_depth)
        per_image.append({"index": fr["index"], **depth_metrics(pred, gt, max_depth=max_depth)})
    if split_path is not None:
        which = str(split_path)
    else:
        which = "given indices" if indices is not None else f"all {n_file} images in the file (not the official split)"
    settings = {"mat": str(mat_path), "split": which,
                "samples": samples, "seed": seed, "size": size, "max_depth": max_depth, "clamp": clamp}
    return _finish("nyuv2", predictor, "m", per_image, settings, t0)


def evaluate_kitti(root: str | Path, predictor: Predictor, quantize: bool = True, limit: int | None = None,
                   progress: bool | None = None) -> dict:
    """The KITTI depth-completion validation protocol on ``val_selection_cropped`` (1000 frames, 352x1216).

    Inputs are the official ``velodyne_raw`` and per-image ``intrinsics``; metrics against
    ``groundtruth_depth`` (valid where > 0, no range cap), as the devkit computes them: with ``quantize``
    the prediction goes through the submission format first (uint16 PNG, ``round(256 d) / 256``), missing
    values are filled by :func:`kitti_interpolate_background`, and the score is the mean over images.
    ``per_image`` entries carry ``name``. Units: mm, 1/km, %.
    """
    t0 = time.perf_counter()
    frames = kitti.list_kitti_val_selection(root)[:limit]
    per_image = []
    for frame in progress_bar(frames, desc="KITTI", enabled=progress):
        f = kitti.read_kitti_selection_frame(frame)
        pred = predict(predictor, f["rgb"], f["sparse"], f["K"])
        if quantize:
            pred = (np.round(np.clip(np.nan_to_num(pred, nan=0.0), 0.0, io.MAX_DEPTH_PNG) * io.DEPTH_SCALE)
                    / io.DEPTH_SCALE)
        pred = kitti_interpolate_background(pred)
        per_image.append({"name": f["name"], **depth_metrics(pred, f["gt"])})
    settings = {"root": str(kitti.find_kitti_val_selection(root)), "frames": len(frames), "quantize": quantize}
    return _finish("kitti", predictor, "mm", per_image, settings, t0)


# ----------------------------------------------------------------------------- reporting


def format_table(results: dict | Sequence[dict], names: Sequence[str] | None = None, digits: int = 3) -> str:
    """A Markdown table of the ``mean`` metrics of one or more results (same unit system), one row each."""
    rows = [results] if isinstance(results, dict) else list(results)
    if not rows:
        raise ValueError("results: nothing to tabulate")
    units = rows[0]["units"]
    names = list(names) if names is not None else [r["predictor"] for r in rows]
    head = ["method", *(f"{k} [{units[k]}]" if units[k] not in ("1", "fraction") else k for k in METRIC_KEYS), "images"]
    body = [[name, *(float(r["mean"][k]) for k in METRIC_KEYS), r["mean"]["n_images"]] for name, r in zip(names, rows)]
    return markdown_table(body, digits=digits, header=head)


REGION_LABELS = {"all": "all gt", "far": "far from points", "beyond": "beyond the sensor"}
"""Column titles of :func:`format_region_table`."""

PHOTOMETRIC_LABELS = {"all": "all pixels", "far": "far from points", "beyond": "beyond the sensor"}
"""Column titles of :func:`format_photometric_table` (its regions need no gt)."""


def format_region_table(results: dict | Sequence[dict], names: Sequence[str] | None = None, digits: int = 3) -> str:
    """A Markdown table of RMSE and MAE per region (results of ``evaluate_folder(..., regions=True)``), one row
    per result, with the number of images that have gt beyond the sensor."""
    rows = [results] if isinstance(results, dict) else list(results)
    if not rows or any("regions" not in r for r in rows):
        raise ValueError("results: expected results of evaluate_folder(..., regions=True)")
    units = rows[0]["units"]
    names = list(names) if names is not None else [r["predictor"] for r in rows]
    head = ["method", *(f"{k} {REGION_LABELS[r]} [{units[k]}]" for r in REGIONS for k in ("rmse", "mae")),
            "images beyond"]
    nan = float("nan")
    body = [[name, *(nan if r["regions"][g] is None else float(r["regions"][g][k]) for g in REGIONS
                     for k in ("rmse", "mae")),
             0 if r["regions"]["beyond"] is None else r["regions"]["beyond"]["n_images"]]
            for name, r in zip(names, rows)]
    return markdown_table(body, digits=digits, header=head)


def format_photometric_table(results: dict | Sequence[dict], names: Sequence[str] | None = None,
                             digits: int = 4) -> str:
    """A Markdown table of the gt-free photometric error per region (results of :func:`evaluate_photometric`),
    one row per result."""
    rows = [results] if isinstance(results, dict) else list(results)
    if not rows or any(r.get("protocol") != "photometric" for r in rows):
        raise ValueError("results: expected results of evaluate_photometric")
    names = list(names) if names is not None else [r["predictor"] for r in rows]
    head = ["method", *(f"photometric error, {PHOTOMETRIC_LABELS[g]}" for g in REGIONS), "images beyond"]
    nan = float("nan")
    body = [[name, *(nan if r["regions"][g] is None else r["regions"][g]["photometric"] for g in REGIONS),
             0 if r["regions"]["beyond"] is None else r["regions"]["beyond"]["n_images"]]
            for name, r in zip(names, rows)]
    return markdown_table(body, digits=digits, header=head)


def write_results(results: dict, path: str | Path) -> Path:
    """Write a result dict as JSON, atomically."""
    path = Path(path)
    with io.atomic_write(path) as tmp:
        tmp.write_text(json.dumps(results, indent=1))
    return path
