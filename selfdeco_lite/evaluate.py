"""Evaluation protocols: sequence folders, NYUv2 (654 official test images) and KITTI (val_selection_cropped).

A **predictor** is any callable ``(rgb (H, W, 3) uint8, sparse (H, W) metres, K (3, 3)) -> depth (H, W)
metres`` (NumPy or torch). The classical baselines are predictors (:func:`selfdeco_lite.baselines.make_baseline`);
a trained network becomes one through :func:`make_predictor` (see there for the extension point).

Every protocol returns the same dict (and ``--json`` writes it)::

    {"protocol": "nyuv2", "predictor": "ipbasic(max_depth=10.0)", "units": {"system": "m", "rmse": "m", ...},
     "mean": {"rmse": ..., "mae": ..., "irmse": ..., "imae": ..., "abs_rel": ..., "delta1": ..., "delta2": ...,
              "delta3": ..., "n_images": 654, "n_valid": ...},
     "per_image": [{"index": 0, "rmse": ..., ..., "n_valid": ...}, ...],
     "settings": {...}, "seconds": ...}

``mean`` is the per-image average (KITTI devkit ``statMean``); ``mean`` and ``per_image`` are in the
protocol's reporting units (NYUv2 and folders: m, 1/m and %; KITTI: mm, 1/km and %).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from . import io, real_data
from .baselines import BASELINES, make_baseline
from .download import progress
from .geometry import sample_sparse
from .metrics import METRIC_KEYS, aggregate_metrics, depth_metrics, far_from_points, to_units, unit_labels

__all__ = ["Predictor", "make_predictor", "predict", "markdown_table", "kitti_interpolate_background", "evaluate_folder",
           "evaluate_far",
           "evaluate_nyuv2", "evaluate_kitti", "format_table", "write_results", "add_cli", "cmd_evaluate"]

Predictor = Callable[[np.ndarray, np.ndarray, np.ndarray], "np.ndarray | torch.Tensor"]

CHECKPOINT_HOOK = ("selfdeco_lite.train", "load_predictor")
"""Where :func:`make_predictor` looks for the trained-model loader: ``load_predictor(checkpoint, device)``
returning a :data:`Predictor` (issue #6 provides it)."""


# ----------------------------------------------------------------------------- predictors


def make_predictor(baseline: str | None = None, checkpoint: str | Path | None = None,
                   predictor: Predictor | None = None, max_depth: float = 100.0, device: str = "cpu") -> Predictor:
    """The one place a predictor comes from; exactly one of the three sources.

    Args:
        baseline: ``"nn"`` or ``"ipbasic"`` (:data:`selfdeco_lite.baselines.BASELINES`).
        checkpoint: a trained model's ``checkpoint.pt``. **Extension point:** it is handed to
            ``selfdeco_lite.train.load_predictor(checkpoint, device)`` (:data:`CHECKPOINT_HOOK`), which the
            training module provides; until it exists this raises ``ValueError`` saying so.
        predictor: any callable ``(rgb, sparse, K) -> depth``, returned as is (e.g. a lambda around a model).
        max_depth: IP-Basic's inversion depth (KITTI 100 m, NYUv2 10 m).
        device: for checkpoints.
    """
    given = [x is not None for x in (baseline, checkpoint, predictor)]
    if sum(given) != 1:
        raise ValueError("make_predictor: give exactly one of baseline=, checkpoint= or predictor=")
    if predictor is not None:
        if not callable(predictor):
            raise ValueError(f"predictor: expected a callable (rgb, sparse, K) -> depth, got {type(predictor).__name__}")
        return predictor
    if baseline is not None:
        return make_baseline(baseline, max_depth=max_depth)
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    module, name = CHECKPOINT_HOOK
    try:
        loader = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        raise ValueError(f"evaluating a checkpoint needs {module}.{name}(checkpoint, device) from the training "
                         "module (issue #6), which is not available yet; evaluate a baseline with --baseline "
                         f"{'|'.join(BASELINES)}") from None
    return loader(path, device)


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


def evaluate_folder(data: str | Path, predictor: Predictor, min_depth: float | None = None,
                    max_depth: float | None = None, units: str = "m", limit: int | None = None,
                    show_progress: bool | None = None) -> dict:
    """Evaluate on every frame of every sequence folder with ``gt/`` at or below ``data``.

    The predictor sees each frame's ``rgb``, ``sparse`` and the folder's ``K``; metrics against ``gt``
    within ``[min_depth, max_depth]`` (where given). ``per_image`` entries carry ``sequence`` and ``stem``.
    """
    t0 = time.perf_counter()
    seqs = [io.read_sequence(p) for p in io.find_sequences(data)]
    seqs = [s for s in seqs if s.has_gt]
    if not seqs:
        raise ValueError(f"{data}: no sequence folder with gt/ (ground truth) found; the folder protocol needs gt")
    jobs = [(s, i) for s in seqs for i in range(len(s))][:limit]
    per_image = []
    for seq, i in progress(jobs, desc="evaluate", enabled=show_progress):
        f = seq.frame(i)
        pred = predict(predictor, f.rgb, f.sparse, seq.K)
        per_image.append({"sequence": seq.name, "stem": f.stem,
                          **depth_metrics(pred, f.gt, min_depth=min_depth, max_depth=max_depth)})
    settings = {"data": str(data), "sequences": len(seqs), "min_depth": min_depth, "max_depth": max_depth}
    return _finish("folder", predictor, units, per_image, settings, t0)


def evaluate_far(predictors: dict[str, Predictor], data: str | Path, far_radius: float = 5.0) -> dict[str, dict]:
    """For each named predictor, over every frame with ``gt/`` under ``data``: RMSE / MAE / delta1 (mean over
    images) and ``rmse_far``, the RMSE on pixels farther than ``far_radius`` px from every sparse point
    (:func:`selfdeco_lite.metrics.far_from_points`: where a completion must infer depth, and where blob or
    lattice artefacts show), with the number of ``images``."""
    frames = [(s, i) for s in map(io.read_sequence, io.find_sequences(data)) if s.has_gt for i in range(len(s))]
    if not frames:
        raise ValueError(f"{data}: no sequence folder with gt/ found")
    out = {}
    for name, predictor in predictors.items():
        per_image, far = [], []
        for seq, i in frames:
            f = seq.frame(i)
            pred = predict(predictor, f.rgb, f.sparse, seq.K)
            per_image.append(depth_metrics(pred, f.gt))
            gt_far = np.where(far_from_points(f.sparse, far_radius), f.gt, 0)
            if (gt_far > 0).any():
                far.append(depth_metrics(pred, gt_far))
        mean = aggregate_metrics(per_image)
        out[name] = {"rmse": mean["rmse"], "mae": mean["mae"], "delta1": mean["delta1"],
                     "rmse_far": aggregate_metrics(far)["rmse"], "images": len(per_image)}
    return out


def evaluate_nyuv2(mat_path: str | Path, predictor: Predictor, split_path: str | Path | None = None,
                   samples: int = 500, seed: int = 0, size: str = "crop", max_depth: float = real_data.NYU_MAX_DEPTH,
                   clamp: bool = True, limit: int | None = None, indices: Sequence[int] | None = None,
                   show_progress: bool | None = None) -> dict:
    """The NYUv2 depth-completion protocol on the labeled ``.mat``.

    For each test image (``split_path``'s ``testNdxs``: the 654 official ones; without a split file every
    image in the file, or the 0-based ``indices`` given):

    1. :func:`selfdeco_lite.real_data.nyuv2_protocol`: 240x320 resize + 228x304 centre crop (``size="crop"``)
       or native 480x640, with ``K`` adjusted;
    2. ground truth valid where ``0 < g <= max_depth`` (10 m);
    3. sparse input = **exactly** ``samples`` pixels drawn uniformly without replacement among the valid
       ground truth (:func:`selfdeco_lite.geometry.sample_sparse`), from a generator seeded by
       ``(seed, image index)`` (:func:`selfdeco_lite.real_data.nyuv2_sample_seed`) -- the same points on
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
        indices = real_data.read_nyuv2_split(split_path)["test"]
    n_file = real_data.nyuv2_labeled_count(mat_path)
    todo = list(range(n_file) if indices is None else indices)[:limit]
    per_image = []
    for fr in progress(real_data.read_nyuv2_labeled(mat_path, todo), total=len(todo), desc="NYUv2",
                       enabled=show_progress):
        rgb, depth, K = real_data.nyuv2_protocol(fr["rgb"], fr["depth"], real_data.NYU_K, size=size)
        gt = np.where(depth <= max_depth, depth, 0.0).astype(np.float32)
        sparse = sample_sparse(gt, samples, real_data.nyuv2_sample_seed(seed, fr["index"]))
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
                   show_progress: bool | None = None) -> dict:
    """The KITTI depth-completion validation protocol on ``val_selection_cropped`` (1000 frames, 352x1216).

    Inputs are the official ``velodyne_raw`` and per-image ``intrinsics``; metrics against
    ``groundtruth_depth`` (valid where > 0, no range cap), as the devkit computes them: with ``quantize``
    the prediction goes through the submission format first (uint16 PNG, ``round(256 d) / 256``), missing
    values are filled by :func:`kitti_interpolate_background`, and the score is the mean over images.
    ``per_image`` entries carry ``name``. Units: mm, 1/km, %.
    """
    t0 = time.perf_counter()
    frames = real_data.list_kitti_val_selection(root)[:limit]
    per_image = []
    for frame in progress(frames, desc="KITTI", enabled=show_progress):
        f = real_data.read_kitti_selection_frame(frame)
        pred = predict(predictor, f["rgb"], f["sparse"], f["K"])
        if quantize:
            pred = np.round(np.clip(np.nan_to_num(pred, nan=0.0), 0.0, io.MAX_DEPTH_PNG) * io.DEPTH_SCALE) / io.DEPTH_SCALE
        pred = kitti_interpolate_background(pred)
        per_image.append({"name": f["name"], **depth_metrics(pred, f["gt"])})
    settings = {"root": str(real_data.find_kitti_val_selection(root)), "frames": len(frames), "quantize": quantize}
    return _finish("kitti", predictor, "mm", per_image, settings, t0)


# ----------------------------------------------------------------------------- reporting


def markdown_table(rows: Sequence[dict], digits: int = 3) -> str:
    """Rows of dicts as a Markdown table: the union of their keys as columns, floats to ``digits`` places."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    fmt = lambda v: f"{v:.{digits}f}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def format_table(results: dict | Sequence[dict], names: Sequence[str] | None = None, digits: int = 3) -> str:
    """A Markdown table of the ``mean`` metrics of one or more results (same unit system), one row each."""
    rows = [results] if isinstance(results, dict) else list(results)
    if not rows:
        raise ValueError("results: nothing to tabulate")
    units = rows[0]["units"]
    names = list(names) if names is not None else [r["predictor"] for r in rows]
    head = ["method"] + [f"{k} [{units[k]}]" if units[k] not in ("1", "fraction") else k for k in METRIC_KEYS] + ["images"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in zip(names, rows):
        vals = [f"{r['mean'][k]:.{digits}f}" for k in METRIC_KEYS]
        lines.append("| " + " | ".join([name, *vals, str(r["mean"]["n_images"])]) + " |")
    return "\n".join(lines)


def write_results(results: dict, path: str | Path) -> Path:
    """Write a result dict as JSON, atomically."""
    path = Path(path)
    with io.atomic_write(path) as tmp:
        tmp.write_text(json.dumps(results, indent=1))
    return path


# ----------------------------------------------------------------------------- command line


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``evaluate`` on an ``argparse`` sub-parser collection; the handler is :func:`cmd_evaluate`."""
    p = subparsers.add_parser(
        "evaluate", help="evaluate a checkpoint or a classical baseline (folder, NYUv2 or KITTI protocol)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Evaluate depth completion and print a metrics table (mean over images).\n\n"
                    "protocols and DATA:\n"
                    "  folder  sequence folders with gt/ at or below DATA (synthetic or converted data)\n"
                    "  nyuv2   DATA = nyu_depth_v2_labeled.mat or a folder holding it (and splits.mat);\n"
                    "          the 654 official test images, exactly --samples seeded uniform samples,\n"
                    "          228x304 crop (or --size native), depth cap 10 m\n"
                    "  kitti   DATA = val_selection_cropped/ (or a folder above it), 1000 frames, mm and 1/km")
    p.add_argument("data", type=Path, metavar="DATA", help="data to evaluate on (see the protocols above)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, metavar="C", help="a trained model's checkpoint.pt")
    src.add_argument("--baseline", choices=BASELINES, help="a classical baseline: nearest-neighbour fill or IP-Basic")
    p.add_argument("--protocol", choices=("folder", "nyuv2", "kitti"), default="folder", help="default: folder")
    p.add_argument("--samples", type=int, default=500, metavar="N",
                   help="NYUv2: sparse samples per image (the paper: 200 or 500; default 500)")
    p.add_argument("--seed", type=int, default=0, help="NYUv2: seed of the sparse sampling (default 0)")
    p.add_argument("--split", type=Path, metavar="FILE",
                   help="NYUv2: splits.mat or a text list of 1-based test indices (default: splits.mat next to the .mat)")
    p.add_argument("--size", choices=("crop", "native"), default="crop",
                   help="NYUv2: 228x304 protocol crop (default) or native 480x640")
    p.add_argument("--max-depth", type=float, default=None, metavar="M",
                   help="evaluation cap on ground truth in metres (NYUv2: 10; folder: none; KITTI has none)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="evaluate only the first N images")
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the results as JSON")
    p.add_argument("--device", default="cpu", help="device for --checkpoint (default cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)
    return p


def _nyuv2_paths(data: Path, split: Path | None) -> tuple[Path, Path | None]:
    mat = data / "nyu_depth_v2_labeled.mat" if data.is_dir() else data
    if split is None:
        cand = mat.parent / "splits.mat"
        split = cand if cand.is_file() else None
    return mat, split


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Handler of ``python -m selfdeco_lite evaluate``: prints the table, writes ``--json``; returns the exit code."""
    show = False if args.quiet else None
    if args.protocol == "nyuv2":
        cap = real_data.NYU_MAX_DEPTH if args.max_depth is None else args.max_depth
    else:
        cap = args.max_depth
    try:
        predictor = make_predictor(baseline=args.baseline, checkpoint=args.checkpoint,
                                   max_depth=cap if args.protocol == "nyuv2" else 100.0, device=args.device)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.protocol == "nyuv2":
        mat, split = _nyuv2_paths(args.data, args.split)
        if split is None:
            print(f"note: no split file given or found next to {mat}; evaluating every image in it "
                  "(not the official 654-image test set)", file=sys.stderr)
        res = evaluate_nyuv2(mat, predictor, split_path=split, samples=args.samples, seed=args.seed, size=args.size,
                             max_depth=cap, limit=args.limit, show_progress=show)
    elif args.protocol == "kitti":
        if args.max_depth is not None:
            print("note: the KITTI protocol evaluates every ground-truth pixel; --max-depth is ignored", file=sys.stderr)
        res = evaluate_kitti(args.data, predictor, limit=args.limit, show_progress=show)
    else:
        res = evaluate_folder(args.data, predictor, max_depth=cap, limit=args.limit, show_progress=show)
    print(format_table(res))
    print(f"{res['protocol']}: {res['mean']['n_images']} images in {res['seconds']:.1f} s")
    if args.json is not None:
        print(f"wrote {write_results(res, args.json)}")
    return 0
