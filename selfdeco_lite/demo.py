"""The main job on the embedded synthetic default (``make demo`` / ``python -m selfdeco_lite demo``).

Stages: synthesise training and held-out sequences -> read them back and measure the LiDAR input ->
check the ground truth photometrically (warp with gt depth and pose) -> relative poses by XFeat +
PnP-RANSAC, cached -> self-supervised training of the full model on the CPU -> evaluation of the
trained model and the classical baselines on the held-out sequences -> figures. Under ``OUT``::

    OUT/data/{train,val}/seq_*/   sequence folders (+ the PnP pose cache)
    OUT/run/                      checkpoint.pt, best.pt (the weights it chose: evaluated), config.json, log.csv,
                                  select.csv, curves.png
    OUT/figures/*.png             inputs, prediction vs baselines vs ground truth, their errors, training curves
    OUT/metrics.md                the metrics tables (also metrics.json)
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

DEMO_SEQUENCES = 3
DEMO_VAL_SEQUENCES = 2
DEMO_FRAMES = 12
DEMO_SIZE = (120, 160)  # (H, W)
DEMO_TRAIN_STEPS = 300


def _log(progress: bool, msg: str) -> None:
    if progress:
        print(msg, flush=True)


def sequence_stats(seq: io.SequenceFolder) -> dict:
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
        stats["sparse_vs_gt_median_abs_m"] = (float(np.median(np.abs(sparse[both] - gt[both])))
                                              if both.any() else float("nan"))
    return stats


def photometric_check(seq: io.SequenceFolder) -> dict:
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


def _frames_figure(seq: io.SequenceFolder, n: int = 3):
    idx = np.linspace(0, len(seq) - 1, n).round().astype(int)
    panels = []
    frames = [seq.frame(int(i)) for i in idx]
    lo, hi = viz.depth_range(*[f.gt if f.gt is not None else f.sparse for f in frames])
    for f in frames:
        panels += [(f"rgb {f.stem}", f.rgb), ("sparse (LiDAR)", viz.overlay_sparse(f.rgb, f.sparse, lo, hi)),
                   ("ground truth", f.gt if f.gt is not None else np.zeros_like(f.sparse))]
    return viz.depth_panels(panels, vmin=lo, vmax=hi, ncols=3)


def _table(rows: list[dict]) -> str:
    from .utils import markdown_table

    return markdown_table(rows)


def _pose_stage(seqs: list[Path], progress: bool) -> dict:
    """PnP-RANSAC poses (XFeat) for every adjacent pair, cached; their errors against poses.txt."""
    from .pose import evaluate_poses
    from .pose_cache import precompute_poses, read_pose_cache

    # the demo has just rewritten its data: a cache left by an earlier run (other options) is recomputed
    precompute_poses(seqs[0].parent, method="xfeat", offsets=(-1, 1), progress=progress, overwrite=True)
    est, gt = [], []
    for p in seqs:
        seq, cache = io.read_sequence(p), read_pose_cache(p, method="xfeat", offsets=(-1, 1))
        P = torch.from_numpy(seq.poses)
        for t in range(len(seq)):
            for j, o in enumerate(cache.offsets):
                if 0 <= t + o < len(seq):
                    est.append(cache.T_s_t[t, j] if cache.valid[t, j] else None)
                    gt.append(relative_pose(P[t + o], P[t]).numpy())
    st = evaluate_poses(est, np.stack(gt))
    return {"pairs": st.n_pairs, "ok_%": 100 * st.ok_rate, "success_%": 100 * st.success_rate,
            "rot_median_deg": st.rot_median_deg, "trans_median_cm": 100 * st.trans_median_m}


def _prediction_figures(val_dir: Path, predictors: dict, index: int = 4):
    """Depth of every method next to the input and gt, and their error maps; the dashed line bounds the region
    beyond the sensor (above the top measured pixel of each column)."""
    seq = io.read_sequence(val_dir)
    f = seq.frame(min(index, len(seq) - 1))
    lo, hi = viz.depth_range(f.gt)
    preds = {name: np.asarray(pred(f.rgb, f.sparse, seq.K), np.float32) for name, pred in predictors.items()}
    panels = [("rgb", f.rgb), ("sparse input", viz.overlay_sparse(f.rgb, f.sparse, lo, hi)),
              *preds.items(), ("ground truth", f.gt)]
    depth = viz.depth_panels(panels, vmin=lo, vmax=hi, ncols=len(panels), panel_width=2.4)
    err = [(f"|{name} - gt|", np.where(f.gt > 0, np.abs(p - f.gt), np.nan)) for name, p in preds.items()]
    errors = viz.error_panels(err, ncols=len(err), panel_width=2.4)
    return viz.mark_sensor_top(depth, f.sparse, skip=1), viz.mark_sensor_top(errors, f.sparse)


def run_demo(out: Path, seed: int = 0, progress: bool = True, train_steps: int = DEMO_TRAIN_STEPS) -> dict:
    """Run every stage end to end; returns the metrics written to ``out/metrics.json``."""
    from .predict import ModelPredictor
    from .train import kept_weights, load_config, train

    out = Path(out)
    t_start = time.perf_counter()
    data = out / "data"
    h, w = DEMO_SIZE
    _log(progress, f"[1/7] synthesising {DEMO_SEQUENCES} training + {DEMO_VAL_SEQUENCES} held-out sequences "
                   f"({DEMO_FRAMES} frames, {w}x{h}) into {data}")
    t0 = time.perf_counter()
    train_paths = synthetic.write_synthetic_dataset(data / "train", DEMO_SEQUENCES, seed=seed, frames=DEMO_FRAMES,
                                                    width=w, height=h)
    val_paths = synthetic.write_synthetic_dataset(data / "val", DEMO_VAL_SEQUENCES, seed=seed + 1000,
                                                  frames=DEMO_FRAMES, width=w, height=h)
    synth_s = time.perf_counter() - t0

    _log(progress, "[2/7] reading the sequence folders back and measuring the LiDAR input")
    rows = []
    for p in train_paths + val_paths:
        seq = io.read_sequence(p)
        meta = json.loads((p / "meta.json").read_text())
        rows.append({"sequence": f"{p.parent.name}/{p.name}", **sequence_stats(seq),
                     "render_ms_per_frame": 1000 * meta["render_seconds"] / len(seq)})

    _log(progress, "[3/7] photometric check of the ground truth (warp t+1 into t with gt depth and pose)")
    for row, p in zip(rows, train_paths + val_paths):
        row.update(photometric_check(io.read_sequence(p)))

    _log(progress, "[4/7] relative poses: XFeat keypoints + PnP-RANSAC on the sparse depth (cached)")
    t0 = time.perf_counter()
    poses = {**_pose_stage(train_paths, progress), "seconds": time.perf_counter() - t0}

    _log(progress, f"[5/7] self-supervised training of SelfDeco 2es-1dp on the CPU ({train_steps} steps, PnP poses)")
    run = out / "run"
    cfg = load_config(None, recipe="cpu", data=str(data / "train"), out=str(run), steps=train_steps, pose="pnp",
                      seed=seed, checkpoint_every=10**9, progress=progress)
    t0 = time.perf_counter()
    last = train(cfg)
    if last["interrupted"]:  # paused by Ctrl-C (called from Python): stop before evaluating a half-trained model
        raise KeyboardInterrupt(f"demo training stopped at step {last['step']} of {train_steps}")
    train_s = time.perf_counter() - t0
    choice = json.loads((run / "choice.json").read_text()) if last["candidate"] is not None else None
    trained_steps = sum(c["steps"] for c in choice["candidates"].values()) if choice else last["step"]

    _log(progress, "[6/7] evaluation on the held-out sequences: the trained model and the classical baselines")
    predictors = {"SelfDeco (self-supervised)": ModelPredictor(kept_weights(run)),
                  "nearest fill": make_predictor(baseline="nn"),
                  "linear fill (the prior)": make_predictor(baseline="linear"),
                  "IP-Basic": make_predictor(baseline="ipbasic", max_depth=synthetic.DEFAULT_MAX_DEPTH)}
    evals = []
    for name, pred in predictors.items():
        res = evaluate_folder(data / "val", pred, progress=False, regions=True)
        reg = res["regions"]
        evals.append({"method": name, **{k: res["mean"][k] for k in ("rmse", "mae", "abs_rel", "delta1")},
                      "rmse_far": reg["far"]["rmse"] if reg["far"] else float("nan"),
                      "rmse_beyond": reg["beyond"]["rmse"] if reg["beyond"] else float("nan"),
                      "mae_beyond": reg["beyond"]["mae"] if reg["beyond"] else float("nan")})

    _log(progress, "[7/7] figures")
    figs = [viz.save_figure(_frames_figure(io.read_sequence(p)),
                            out / "figures" / f"{p.parent.name}_{p.name}_inputs.png")
            for p in train_paths[:1] + val_paths[:1]]
    depth_fig, error_fig = _prediction_figures(val_paths[0], predictors)
    figs.append(viz.save_figure(depth_fig, out / "figures" / "prediction_vs_baselines.png"))
    figs.append(viz.save_figure(error_fig, out / "figures" / "prediction_errors.png"))
    figs.append(viz.save_figure(viz.training_curves(run / "log.csv"), out / "figures" / "training_curves.png"))

    chosen = last["best_step"]
    weights = "the moving average of the weights" if cfg.ema_decay is not None else "the weights"
    metrics = {"sequences": rows, "poses": poses, "training": {"steps": last["step"], "seconds": train_s,
               "images_per_s": trained_steps * cfg.batch_size / max(train_s, 1e-9), "chosen_step": chosen,
               "candidate": last["candidate"],
               "candidate_scores": {n: c["score"] for n, c in choice["candidates"].items()} if choice else None},
               "evaluation": evals,
               "synth_seconds": synth_s, "total_seconds": time.perf_counter() - t_start,
               "figures": [str(f.relative_to(out)) for f in figs]}
    with io.atomic_write(out / "metrics.json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=2))
    md = ["# selfdeco_lite demo", "", "## Synthetic sequences and their LiDAR input", "", _table(rows), "",
          "`photo_*`: mean photometric error (0.85 SSIM + 0.15 L1) of frame t+1 warped into t with the",
          "ground-truth depth and pose, without warping, and with a constant 1 m depth.", "",
          "## Relative poses (XFeat + PnP-RANSAC, training sequences, against poses.txt)", "", _table([poses]), "",
          f"## Training: {trained_steps} steps in {train_s:.0f} s on the CPU", "",
          *(["The sensor is blind at the top, so the recipe trained two candidates of "
             f"{last['step']} steps each, without and with the top of the scan hidden from the input "
             f"(`try_holdout_top`), and kept `{last['candidate']}`, the one whose weights reached the lower score "
             "on the frames kept out of training: "
             + ", ".join(f"{n} {c['score']:.5f}" for n, c in choice["candidates"].items()) + ".", ""]
            if choice else []),
          *([f"Evaluated: {weights} at step {chosen}, chosen by the photometric error of the last frames of each",
             "training sequence, which training never read (no gt read either).", ""] if chosen is not None else []),
          "## Depth completion on the held-out sequences (metres, delta1 in %, mean over images)", "",
          _table(evals), "",
          "`rmse_far`: pixels farther than 5 px from every LiDAR point; `rmse_beyond` / `mae_beyond`: pixels",
          "beyond the sensor, above the top LiDAR point of their column (the dashed line in the figures), where",
          "only the images can say anything.", "", f"Total time: {metrics['total_seconds']:.1f} s.", ""]
    md += [f"![{f}]({f})" for f in metrics["figures"]]
    with io.atomic_write(out / "metrics.md") as tmp:
        tmp.write_text("\n".join(md) + "\n")
    _log(progress, _table([poses]))
    _log(progress, _table(evals))
    _log(progress, f"wrote {out / 'metrics.md'} and {len(figs)} figures in {metrics['total_seconds']:.1f} s")
    return metrics
