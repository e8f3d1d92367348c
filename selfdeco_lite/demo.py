"""The main job on the embedded synthetic default (``make demo`` / ``python -m selfdeco_lite demo``).

Stages (each later issue appends one): synthesise sequences -> read them back and measure the
LiDAR input -> check the ground truth photometrically (warp with gt depth and pose) -> evaluate the
classical baselines -> figures. Everything lands under ``OUT``::

    OUT/data/seq_000/ ...    sequence folders
    OUT/figures/*.png        input / sparse overlay / ground truth
    OUT/metrics.md           the metrics table (also metrics.json)
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import torch

from . import io, synthetic, viz
from .evaluate import evaluate_folder, make_predictor
from .geometry import relative_pose
from .losses import photometric
from .warp import inverse_warp

__all__ = ["run_demo", "sequence_stats", "photometric_check"]

DEMO_SEQUENCES = 2
DEMO_FRAMES = 12
DEMO_SIZE = (160, 120)


def _log(progress: bool, msg: str) -> None:
    if progress:
        print(msg, flush=True)


def sequence_stats(seq: io.Sequence) -> dict:
    """Input statistics of a sequence folder: LiDAR density, coverage of image rows, depth ranges."""
    sparse = np.stack([seq.frame(i).sparse for i in range(len(seq))])
    valid = sparse > 0
    rows_hit = valid.any(axis=2).mean()
    stats = {"frames": len(seq), "size": f"{seq.image_size[1]}x{seq.image_size[0]}",
             "sparse_density_%": 100 * valid.mean(), "rows_with_lidar_%": 100 * rows_hit,
             "sparse_median_m": float(np.median(sparse[valid])) if valid.any() else 0.0}
    if seq.has_gt:
        gt = np.stack([seq.frame(i).gt for i in range(len(seq))])
        both = valid & (gt > 0)
        stats["gt_density_%"] = 100 * (gt > 0).mean()
        stats["gt_range_m"] = f"{gt[gt > 0].min():.2f}-{gt.max():.2f}"
        stats["sparse_vs_gt_median_abs_m"] = float(np.median(np.abs(sparse[both] - gt[both]))) if both.any() else float("nan")
    return stats


def photometric_check(seq: io.Sequence) -> dict:
    """Mean photometric error of warping frame t+1 into t: with gt depth + gt pose, unwarped, constant 1 m.

    The ground truth is consistent when the first is far below the other two.
    """
    P = torch.from_numpy(seq.poses)
    K = torch.from_numpy(seq.K).float()[None]
    img = lambda f: torch.from_numpy(f.rgb).permute(2, 0, 1).float()[None] / 255  # noqa: E731
    errs = {"gt": [], "unwarped": [], "constant_1m": []}
    for t in range(len(seq) - 1):
        ft, fs = seq.frame(t), seq.frame(t + 1)
        target, source = img(ft), img(fs)
        gt = torch.from_numpy(ft.gt)[None, None]
        T = relative_pose(P[t + 1:t + 2], P[t:t + 1]).float()
        for name, depth in (("gt", gt), ("constant_1m", torch.ones_like(gt))):
            warped, valid = inverse_warp(source, depth, T, K)
            errs[name].append(float(photometric(warped, target)[valid].mean()))
        errs["unwarped"].append(float(photometric(source, target).mean()))
    return {f"photo_{k}": float(np.mean(v)) for k, v in errs.items()}


def _frames_figure(seq: io.Sequence, n: int = 3):
    idx = np.linspace(0, len(seq) - 1, n).round().astype(int)
    panels = []
    frames = [seq.frame(int(i)) for i in idx]
    lo, hi = viz.depth_range(*[f.gt if f.gt is not None else f.sparse for f in frames])
    for f in frames:
        panels += [(f"rgb {f.stem}", f.rgb), ("sparse (LiDAR)", viz.overlay_sparse(f.rgb, f.sparse, lo, hi)),
                   ("ground truth", f.gt if f.gt is not None else np.zeros_like(f.sparse))]
    return viz.depth_panels(panels, vmin=lo, vmax=hi, ncols=3)


def _table(rows: list[dict]) -> str:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def run_demo(out: Path, seed: int = 0, progress: bool = True) -> dict:
    """Run every stage that exists end to end; returns the metrics written to ``out/metrics.json``."""
    out = Path(out)
    t_start = time.perf_counter()
    data = out / "data"
    _log(progress, f"[1/5] synthesising {DEMO_SEQUENCES} sequences x {DEMO_FRAMES} frames "
                   f"({DEMO_SIZE[0]}x{DEMO_SIZE[1]}) into {data}")
    w, h = DEMO_SIZE
    t0 = time.perf_counter()
    paths = synthetic.write_synthetic_dataset(data, DEMO_SEQUENCES, seed=seed, frames=DEMO_FRAMES, width=w, height=h)
    synth_s = time.perf_counter() - t0

    _log(progress, "[2/5] reading the sequence folders back and measuring the LiDAR input")
    rows = []
    for p in paths:
        seq = io.read_sequence(p)
        meta = json.loads((p / "meta.json").read_text())
        row = {"sequence": p.name, **sequence_stats(seq),
               "render_ms_per_frame": 1000 * meta["render_seconds"] / len(seq)}
        rows.append(row)

    _log(progress, "[3/5] photometric check of the ground truth (warp t+1 into t with gt depth and pose)")
    for row, p in zip(rows, paths):
        row.update(photometric_check(io.read_sequence(p)))

    _log(progress, "[4/5] classical baselines on the held-out synthetic sequences")
    evals = []
    for name in ("nn", "ipbasic"):
        res = evaluate_folder(data, make_predictor(baseline=name, max_depth=synthetic.DEFAULT_MAX_DEPTH), show_progress=False)
        evals.append({"method": name, **{k: res["mean"][k] for k in ("rmse", "mae", "abs_rel", "delta1")}})

    _log(progress, "[5/5] figures")
    figs = []
    for p in paths:
        figs.append(viz.save_figure(_frames_figure(io.read_sequence(p)), out / "figures" / f"{p.name}_inputs.png"))

    metrics = {"sequences": rows, "evaluation": evals, "synth_seconds": synth_s,
               "total_seconds": time.perf_counter() - t_start, "figures": [str(f.relative_to(out)) for f in figs]}
    with io.atomic_write(out / "metrics.json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=2))
    md = ["# selfdeco_lite demo", "", "## Synthetic sequences and their LiDAR input", "", _table(rows), "",
          "`photo_*`: mean photometric error (0.85 SSIM + 0.15 L1) of frame t+1 warped into t with the",
          "ground-truth depth and pose, without warping, and with a constant 1 m depth.", "",
          "## Depth completion (metres, mean over images)", "", _table(evals), "",
          f"Total time: {metrics['total_seconds']:.1f} s.", ""]
    md += [f"![{f}]({f})" for f in metrics["figures"]]
    with io.atomic_write(out / "metrics.md") as tmp:
        tmp.write_text("\n".join(md) + "\n")
    _log(progress, _table(rows))
    _log(progress, _table(evals))
    _log(progress, f"wrote {out / 'metrics.md'} and {len(figs)} figures in {metrics['total_seconds']:.1f} s")
    return metrics
