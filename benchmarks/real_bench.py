"""The project's Table I on real frames: each lever / variant trained for a fixed CPU budget, next to the fills.

    python benchmarks/real_bench.py --data TRAIN --val-data VAL                 # the CPU recipe, 300 s
    python benchmarks/real_bench.py --data TRAIN --val-data VAL --budget 600 --runs recipe holdout paper-net
    python benchmarks/real_bench.py --data TRAIN --val-data VAL --runs 1e-1d 2e-1d 2es-1d 2es-1dp

``TRAIN`` is a folder of sequence folders with a PnP pose cache (``python -m selfdeco_lite poses TRAIN``);
``VAL`` holds sequence folders with ``gt/`` that training never sees (e.g. frames 0-209 of the real indoor
video for training, 210-279 for validation). Every run trains self-supervised (PnP poses, no gt) with the
CPU recipe plus the run's overrides (see ``RUNS``) for ``--budget`` seconds, then reports on ``VAL``:
RMSE / MAE / delta1 (metres, mean over images), RMSE on pixels farther than ``--far`` px from every sparse
point (where a blob or lattice artefact would show), and the ratio of RMSE to the nearest fill's, next to
the nearest, linear and IP-Basic fills; plus training images/s. Figures (prediction, fill, gt, error maps
for one validation frame) go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from selfdeco_lite import evaluate, io, train
from selfdeco_lite.predict import ModelPredictor
from selfdeco_lite.utils import markdown_table

RUNS: dict[str, dict] = {
    "recipe": {},
    "holdout": {"holdout": (0.1, 0.4), "lambda_d": 1e-2},
    "free-outside": {"outside_bound": None, "init_depth": 3.0, "prior_reach": 0.15},
    "no-photo": {"lambda_p": 0.0},
    "lambda-d-1e-3": {"lambda_d": 1e-3},
    "lambda-d-3e-2": {"lambda_d": 3e-2},
    "nearest-prior": {"prior": "nearest"},
    "no-full-res": {"full_res": False},
    "paper-net": {"prior": None, "outside_bound": None, "prior_reach": 0.15, "init_depth": 3.0},
    "1e-1d": {"variant": "1e-1d"}, "2e-1d": {"variant": "2e-1d"}, "2es-1d": {"variant": "2es-1d"},
    "2es-1dp": {"variant": "2es-1dp"},
}
"""Run name -> :class:`selfdeco_lite.train.TrainConfig` overrides on top of the CPU recipe."""


def score(predictor, val: Path, radius: float) -> dict:
    """Mean metrics over every validation frame, and RMSE on the pixels far from the sparse points."""
    m = evaluate.evaluate_regions({"run": predictor}, val, radius)["run"]
    return {k: m[k] for k in ("rmse", "mae", "delta1", "rmse_far")}


def figure(predictor_model, baseline, val: Path, path: Path) -> None:
    """Prediction, fill and gt, and both error maps, on the middle validation frame (shared colour ranges)."""
    from selfdeco_lite import viz

    seq = io.read_sequence(io.find_sequences(val)[0])
    f = seq.frame(len(seq) // 2)
    pred = evaluate.predict(predictor_model, f.rgb, f.sparse, seq.K)
    fill = evaluate.predict(baseline, f.rgb, f.sparse, seq.K)
    gt = np.where(f.gt > 0, f.gt, np.nan)
    err = lambda d: np.where(f.gt > 0, np.abs(d - f.gt), np.nan)  # noqa: E731
    viz.save_figure(viz.depth_panels([("rgb", f.rgb), ("nearest fill", fill), ("model", pred), ("gt", gt)]), path)
    viz.save_figure(viz.error_panels([("|fill - gt|", err(fill)), ("|model - gt|", err(pred))], vmax=0.5),
                    path.with_name(path.stem + "_error.png"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="training sequence folders (with a PnP pose cache)")
    ap.add_argument("--val-data", type=Path, required=True, help="held-out sequence folders with gt/")
    ap.add_argument("--runs", nargs="+", default=["recipe"], choices=sorted(RUNS))
    ap.add_argument("--budget", type=float, default=300.0, help="training seconds per run (default 300)")
    ap.add_argument("--far", type=float, default=5.0, help="radius in px for the far-from-points RMSE (default 5)")
    ap.add_argument("--out", type=Path, default=Path("runs/real_bench"), help="run folders and figures")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="extra TrainConfig overrides for every run, JSON values, sizes (H, W) "
                         "(e.g. lambda_p=0 crop=[96,128])")
    ap.add_argument("--tag", default="", help="suffix of the run folders")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    rows = []
    for name in ("nn", "linear", "ipbasic"):
        pred = evaluate.make_predictor(baseline=name, max_depth=10.0)
        rows.append({"method": name, "img/s": "-", "steps": "-", **score(pred, args.val_data, args.far)})
        print(rows[-1], flush=True)
    nn_rmse = rows[0]["rmse"]
    extra = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    for run in args.runs:
        out = args.out / (run + args.tag)
        overrides = {**RUNS[run], **extra}
        cfg = train.load_config(None, recipe="cpu", clear=[k for k, v in overrides.items() if v is None],
                                data=str(args.data), out=str(out), time_limit=args.budget, steps=10**9,
                                checkpoint_every=10**9, progress=False, seed=args.seed, **overrides)
        tr = train.Trainer(cfg)
        t0 = time.perf_counter()
        tr.fit()
        speed = tr.step * cfg.batch_size / (time.perf_counter() - t0)
        predictor = ModelPredictor(out / "checkpoint.pt")
        rows.append({"method": run + args.tag, "img/s": f"{speed:.1f}", "steps": tr.step,
                     **score(predictor, args.val_data, args.far)})
        print(rows[-1], flush=True)
        figure(predictor, evaluate.make_predictor(baseline="nn"), args.val_data, out / "val_frame.png")
    for r in rows:
        r["/ nn"] = r["rmse"] / nn_rmse
    (args.out / "results.json").write_text(json.dumps(rows, indent=2))
    print(f"\n{args.val_data}: {args.budget:.0f} s of CPU training per run, {args.threads} threads, seed {args.seed} "
          f"(metres; rmse_far: pixels > {args.far:g} px from every sparse point)\n")
    print(markdown_table(rows))


if __name__ == "__main__":
    main()
