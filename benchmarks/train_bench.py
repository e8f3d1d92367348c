"""Training throughput and accuracy-after-a-fixed-CPU-budget per SelfDeco variant, next to the baselines.

The project's own version of the paper's ablation table (Table I), at CPU scale:

    python benchmarks/train_bench.py                        # all four variants, 120 s each
    python benchmarks/train_bench.py --budget 300 --variants 2es-1dp 1e-1d --pose pnp

Synthesises training and held-out validation sequences (unless --data/--val-data are given), measures
training images/s at 160x120 for each variant, trains each for ``--budget`` seconds of wall time with
the CPU recipe of :data:`selfdeco_lite.train.CPU_RECIPE`, and evaluates on the held-out sequences
(RMSE, MAE, AbsRel, delta1; metres, mean over images) together with nearest-neighbour fill and
IP-Basic. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from selfdeco_lite import evaluate, synthetic, train
from selfdeco_lite.cli import _size  # WxH text -> (H, W)
from selfdeco_lite.data import collate
from selfdeco_lite.pose_cache import precompute_poses
from selfdeco_lite.predict import ModelPredictor
from selfdeco_lite.utils import markdown_table

VARIANTS = ("1e-1d", "2e-1d", "2es-1d", "2es-1dp")


def throughput(cfg: train.TrainConfig, steps: int = 6, warmup: int = 2) -> float:
    """Training images per second (forward, loss, backward, step) on a fixed batch."""
    tr = train.Trainer(cfg)
    batch = collate([tr.dataset[i % len(tr.dataset)] for i in range(cfg.batch_size)])
    for _ in range(warmup):
        tr.train_step(batch)
    t0 = time.perf_counter()
    for _ in range(steps):
        tr.train_step(batch)
    return steps * cfg.batch_size / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=120.0, help="training seconds per variant (default 120)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--size", type=_size, default=None, help="training size WxH (default: the CPU recipe's)")
    ap.add_argument("--pose", choices=("gt", "pnp"), default="gt",
                    help="relative poses: gt, or pnp (XFeat + PnP-RANSAC, cached; computed here for synthesised data)")
    ap.add_argument("--data", type=Path, help="training sequence folders (default: synthesise)")
    ap.add_argument("--val-data", type=Path, help="held-out sequence folders with gt/ (default: synthesise)")
    ap.add_argument("--train-sequences", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    tmp = Path(tempfile.mkdtemp(prefix="selfdeco_train_bench_"))
    data, val = args.data, args.val_data
    if data is None:
        synthetic.write_synthetic_dataset(tmp / "train", args.train_sequences, seed=1000, frames=20)
        data = tmp / "train"
        if args.pose == "pnp":
            t0 = time.perf_counter()
            precompute_poses(data, method="xfeat", offsets=(-1, 1), progress=False)
            print(f"PnP poses (xfeat) for the training sequences: {time.perf_counter() - t0:.0f} s", flush=True)
    if val is None:
        synthetic.write_synthetic_dataset(tmp / "val", 2, seed=2000, frames=10)
        val = tmp / "val"

    keys = ("rmse", "mae", "abs_rel", "delta1")
    rows = []
    for name in ("nn", "ipbasic"):
        predictor = evaluate.make_predictor(baseline=name, max_depth=synthetic.DEFAULT_MAX_DEPTH)
        res = evaluate.evaluate_folder(val, predictor, progress=False)
        rows.append({"method": name, "img/s (160x120)": "-", "steps": "-", **{k: res["mean"][k] for k in keys}})
    for variant in args.variants:
        recipe = {**train.CPU_RECIPE, "variant": variant, "pose": args.pose, "progress": False}
        if args.size is not None:
            recipe["size"] = args.size
        speed = throughput(train.load_config(None, data=str(data), out=str(tmp / f"speed_{variant}"),
                                             **{**recipe, "size": (120, 160)}))
        cfg = train.load_config(None, data=str(data), out=str(tmp / variant), time_limit=args.budget,
                                steps=10**9, checkpoint_every=10**9, **recipe)
        tr = train.Trainer(cfg)
        tr.fit()
        res = evaluate.evaluate_folder(val, ModelPredictor(tmp / variant / "checkpoint.pt"), progress=False)
        rows.append({"method": f"SelfDeco {variant}", "img/s (160x120)": f"{speed:.2f}", "steps": tr.step,
                     **{k: res["mean"][k] for k in keys}})
        print(rows[-1], flush=True)

    print(f"\nheld-out synthetic sequences, {args.budget:.0f} s of training per variant, pose={args.pose}, "
          f"{args.threads} threads (metres; delta1 in %)\n")
    print(markdown_table(rows))


if __name__ == "__main__":
    main()
