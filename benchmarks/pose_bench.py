"""Benchmark keypoints + PnP-RANSAC relative poses on synthetic sequences: accuracy and speed per method.

    python benchmarks/pose_bench.py                              # 3 sequences x 20 frames, 3 sizes
    python benchmarks/pose_bench.py --sizes 320x240 --methods xfeat sift
    python benchmarks/pose_bench.py --r2d2-weights PATH/r2d2_WASF_N16.pt
    python benchmarks/pose_bench.py --quick                      # 1 sequence x 10 frames per size

Renders ``--sequences`` synthetic sequence folders per image size into a temporary directory
(``sd.synthetic.write_synthetic_dataset``), reads them back like user data, and estimates ``T_s_t``
for every adjacent pair (offsets -1 and +1) with each method. Prints one table per size:

* ok: pairs flagged ok; success: ok and within 1 deg / 5 cm of the ground truth
  ``T_s_t = inv(T_w_s) @ T_w_t``; wrong-ok: flagged ok but outside those bounds;
* median / 90th-percentile rotation (deg) and translation (cm) errors over the ok pairs, and the
  median translation error as a percentage of the motion;
* det ms: keypoint detection per image; ms/pair: what one ``estimate_pose`` call costs, two
  detections plus matching and PnP (measured separately: each frame is detected once here).

R2D2 runs when its weights are found (``--r2d2-weights`` or ``../shared/weights/r2d2/``). Timings
depend on the machine and its load; the thread count is printed with the table. The full run took
15 minutes on 2 shared CPU cores (rendering 640x480 frames and R2D2 at 640x480, about 5 s per image,
dominate); ``--quick`` or ``--methods xfeat sift orb`` cut that down.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import selfdeco_lite as sd
from selfdeco_lite import keypoints as kp
from selfdeco_lite import pose as P

DEFAULT_R2D2 = Path(__file__).resolve().parents[2] / "shared" / "weights" / "r2d2" / "r2d2_WASF_N16.pt"


def bench_method(seqs: list[sd.io.Sequence], method: str, weights: Path | None) -> dict:
    """Accuracy and timing of one method over every adjacent pair of ``seqs``."""
    ests, gts, det_s, pair_s, n_kp = [], [], [], [], []
    for seq in seqs:
        frames = [seq.frame(i) for i in range(len(seq))]
        feats = []
        for f in frames:
            t0 = time.perf_counter()
            feats.append(kp.detect_and_describe(f.rgb, method, weights=weights))
            det_s.append(time.perf_counter() - t0)
            n_kp.append(len(feats[-1]))
        for t in range(len(seq)):
            for s in (t - 1, t + 1):
                if not 0 <= s < len(seq):
                    continue
                t0 = time.perf_counter()
                ests.append(P.estimate_pose_from_features(feats[t], feats[s], frames[t].sparse, seq.K))
                pair_s.append(time.perf_counter() - t0)
                gts.append(np.linalg.inv(seq.poses[s]) @ seq.poses[t])
    st = P.evaluate_poses(ests, np.stack(gts))
    det_ms = 1e3 * float(np.median(det_s))
    return {"stats": st, "det_ms": det_ms, "pair_ms": 2 * det_ms + 1e3 * float(np.median(pair_s)),
            "keypoints": float(np.mean(n_kp))}


def print_table(size: str, rows: dict[str, dict]) -> None:
    head = (f"{'method':7s} {'pairs':>5s} {'ok%':>6s} {'succ%':>6s} {'wrong':>5s} {'rot med':>8s} {'rot p90':>8s} "
            f"{'tr med':>7s} {'tr p90':>7s} {'tr %':>6s} {'kpts':>5s} {'det ms':>7s} {'ms/pair':>8s}")
    print(f"\n== {size}  (rotation in deg, translation in cm; {torch.get_num_threads()} torch threads)")
    print(head)
    print("-" * len(head))
    for name, r in rows.items():
        s = r["stats"]
        print(f"{name:7s} {s.n_pairs:5d} {100 * s.ok_rate:6.1f} {100 * s.success_rate:6.1f} {s.n_wrong_ok:5d} "
              f"{s.rot_median_deg:8.3f} {s.rot_p90_deg:8.3f} {100 * s.trans_median_m:7.2f} {100 * s.trans_p90_m:7.2f} "
              f"{s.trans_median_pct:6.1f} {r['keypoints']:5.0f} {r['det_ms']:7.1f} {r['pair_ms']:8.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["160x120", "320x240", "640x480"], help="WxH (default: %(default)s)")
    ap.add_argument("--methods", nargs="+", default=list(kp.METHODS), choices=kp.METHODS)
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--r2d2-weights", type=Path, default=DEFAULT_R2D2)
    ap.add_argument("--quick", action="store_true", help="1 sequence x 10 frames per size")
    args = ap.parse_args(argv)
    if args.quick:
        args.sequences, args.frames = 1, 10
    methods = list(args.methods)
    if "r2d2" in methods and not args.r2d2_weights.is_file():
        print(f"r2d2 skipped: no weights at {args.r2d2_weights} (python data_scripts/download_r2d2.py)")
        methods.remove("r2d2")
    for size in args.sizes:
        w, h = (int(v) for v in size.lower().split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            dirs = sd.synthetic.write_synthetic_dataset(tmp, args.sequences, seed=args.seed, frames=args.frames,
                                                        width=w, height=h)
            seqs = [sd.io.read_sequence(d) for d in dirs]
            print(f"\nrendered {args.sequences} x {args.frames} frames at {size} in {time.perf_counter() - t0:.0f} s")
            rows = {}
            for m in methods:
                rows[m] = bench_method(seqs, m, args.r2d2_weights if m == "r2d2" else None)
        print_table(size, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
