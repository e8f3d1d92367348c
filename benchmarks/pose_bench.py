"""Benchmark keypoints + PnP-RANSAC relative poses on synthetic sequences: accuracy and speed per method.

    python benchmarks/pose_bench.py                              # 3 sequences x 20 frames, 3 sizes
    python benchmarks/pose_bench.py --sizes 320x240 --methods xfeat sift
    python benchmarks/pose_bench.py --r2d2-weights PATH/r2d2_WASF_N16.pt
    python benchmarks/pose_bench.py --quick                      # 1 sequence x 10 frames per size
    python benchmarks/pose_bench.py --data runs/real/train/hololens --steps 1 3 5 --methods xfeat
    python benchmarks/pose_bench.py --data DIR --step 3 --set pnp=epnp radius=none   # compare settings

With ``--data DIR`` the pairs come from any sequence folder with ``poses.txt`` (real frames included):
every frame ``t`` with source ``t + K`` for each ``--step K``; the table adds a failure-reason count
(:data:`selfdeco_lite.pose.FAILURE_REASONS`), the median motion, ms per frame (one detection per
frame, reused by its pairs) and ms per pair (matching + lifting + PnP, plus one detection: the cost
of a new frame in a video). ``--set NAME=VALUE`` overrides :class:`~selfdeco_lite.pose.PoseOptions`.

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

import cv2
import numpy as np
import torch

import selfdeco_lite as sd
from selfdeco_lite import keypoints as kp
from selfdeco_lite import pose as P

DEFAULT_R2D2 = Path(__file__).resolve().parents[2] / "shared" / "weights" / "r2d2" / "r2d2_WASF_N16.pt"


def bench_method(seqs: list[sd.io.SequenceFolder], method: str, weights: Path | None, offsets=(-1, 1),
                 options: P.PoseOptions | None = None, cache: dict | None = None) -> dict:
    """Accuracy and timing of one method over the pairs ``(t, t + offset)`` of ``seqs``.

    Each frame is detected once (``options.max_keypoints`` and ``options.detector``) and its features
    reused by every pair; ``det_ms`` is the median detection time per frame, ``match_ms`` the median
    of matching + lifting + PnP per pair. ``cache`` (a dict) keeps the features and their times for a
    later call with the same method and detector settings (e.g. another step).
    """
    opt = P.PoseOptions.make(options)
    ests, gts, det_s, pair_s, n_kp = [], [], [], [], []
    for q, seq in enumerate(seqs):
        frames = [seq.frame(i) for i in range(len(seq))]
        key = (q, method, opt.max_keypoints, repr(sorted(opt.detector.items())))
        if cache is None or key not in cache:
            feats, times = [], []
            for f in frames:
                t0 = time.perf_counter()
                feats.append(kp.detect_and_describe(f.rgb, method, opt.max_keypoints, weights=weights, **opt.detector))
                times.append(time.perf_counter() - t0)
            if cache is not None:
                cache[key] = (feats, times)
        else:
            feats, times = cache[key]
        det_s += times
        n_kp += [len(f) for f in feats]
        for t in range(len(seq)):
            for s in (t + o for o in offsets):
                if not 0 <= s < len(seq):
                    continue
                t0 = time.perf_counter()
                ests.append(P.estimate_pose_from_features(feats[t], feats[s], frames[t].sparse, seq.K, opt))
                pair_s.append(time.perf_counter() - t0)
                gts.append(np.linalg.inv(seq.poses[s]) @ seq.poses[t])
    st = P.evaluate_poses(ests, np.stack(gts))
    det_ms = 1e3 * float(np.median(det_s))
    match_ms = 1e3 * float(np.median(pair_s))
    reasons = {r: sum(1 for e in ests if not e.ok and e.reason.startswith(r)) for r in P.FAILURE_REASONS}
    motion = float(np.median([np.linalg.norm(g[:3, 3]) for g in gts]))
    return {"stats": st, "det_ms": det_ms, "match_ms": match_ms, "pair_ms": 2 * det_ms + match_ms,
            "keypoints": float(np.mean(n_kp)), "reasons": reasons, "motion_m": motion, "estimates": ests}


_ACCURACY = [("pairs", 5, lambda s, r: f"{s.n_pairs:5d}"), ("ok%", 6, lambda s, r: f"{100 * s.ok_rate:6.1f}"),
             ("succ%", 6, lambda s, r: f"{100 * s.success_rate:6.1f}"), ("wrong", 5, lambda s, r: f"{s.n_wrong_ok:5d}"),
             ("rot med", 8, lambda s, r: f"{s.rot_median_deg:8.3f}"),
             ("rot p90", 8, lambda s, r: f"{s.rot_p90_deg:8.3f}"),
             ("tr med", 7, lambda s, r: f"{100 * s.trans_median_m:7.2f}"),
             ("tr p90", 7, lambda s, r: f"{100 * s.trans_p90_m:7.2f}"),
             ("tr/mot%", 7, lambda s, r: f"{s.trans_median_pct:7.1f}")]
"""The accuracy columns both tables share: (header, width, cell of (stats, row))."""


def _print_rows(title: str, rows: dict[str, dict], name: str, name_width: int, extra: list) -> None:
    """One table: a name column, :data:`_ACCURACY`, then ``extra`` columns, one line per row."""
    cols = _ACCURACY + extra
    head = f"{name:{name_width}s} " + " ".join(f"{h:>{w}s}" for h, w, _ in cols)
    print(title)
    print(head)
    print("-" * len(head))
    for key, r in rows.items():
        print(f"{key:{name_width}s} " + " ".join(cell(r["stats"], r) for _, _, cell in cols))


def print_data_table(title: str, rows: dict[str, dict]) -> None:
    """Table of a ``--data`` run: accuracy, error / motion, ms per frame and per pair, failure reasons."""
    _print_rows(f"\n== {title}  (rotation in deg, translation and motion in cm; ms/pair = matching + PnP + one "
                f"detection; {torch.get_num_threads()} torch threads, {cv2.getNumThreads()} OpenCV threads)",
                rows, "run", 16, [("motion", 7, lambda s, r: f"{100 * r['motion_m']:7.1f}"),
                                  ("ms/frame", 8, lambda s, r: f"{r['det_ms']:8.1f}"),
                                  ("ms/pair", 8, lambda s, r: f"{r['det_ms'] + r['match_ms']:8.1f}")])
    print("failure reasons (pairs): " + "; ".join(
        f"{name}: " + ", ".join(f"{k} {v}" for k, v in r["reasons"].items() if v) if any(r["reasons"].values())
        else f"{name}: none" for name, r in rows.items()))


def _parse_set(items: list[str]) -> dict:
    """``["pnp=magsac", "radius=none", "ratio=0.8", "detector.upscale=3"]`` -> PoseOptions overrides
    (``detector.NAME`` goes into the ``detector`` dict)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set: expected NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        low = v.lower()
        if low in ("none", "null"):
            val = None
        elif low in ("true", "false"):
            val = low == "true"
        else:
            try:
                val = int(v)
            except ValueError:
                try:
                    val = float(v)
                except ValueError:
                    val = v
        if k.startswith("detector."):
            out.setdefault("detector", {})[k.split(".", 1)[1]] = val
        else:
            out[k] = val
    return out


def bench_data(data: Path, steps: list[int], methods: list[str], weights: Path | None, overrides: dict) -> dict:
    """``--data``: every sequence folder under ``data`` with poses, pairs ``(t, t + K)`` for each step."""
    dirs = sd.io.find_sequences(data)
    seqs = [sd.io.read_sequence(d) for d in dirs]
    seqs = [s for s in seqs if s.poses is not None]
    if not seqs:
        raise SystemExit(f"--data: no sequence folder with poses.txt under {data}")
    opt = P.PoseOptions.make(None, **overrides)
    out, cache = {}, {}
    for k in steps:
        rows = {m: bench_method(seqs, m, weights if m == "r2d2" else None, (k,), opt, cache) for m in methods}
        print_data_table(f"{data} step {k} ({sum(len(s) for s in seqs)} frames)", rows)
        out[k] = rows
    return out


def print_table(size: str, rows: dict[str, dict]) -> None:
    _print_rows(f"\n== {size}  (rotation in deg, translation in cm; {torch.get_num_threads()} torch threads)",
                rows, "method", 7, [("kpts", 5, lambda s, r: f"{r['keypoints']:5.0f}"),
                                    ("det ms", 7, lambda s, r: f"{r['det_ms']:7.1f}"),
                                    ("ms/pair", 8, lambda s, r: f"{r['pair_ms']:8.1f}")])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", default=["160x120", "320x240", "640x480"], help="WxH (default: %(default)s)")
    ap.add_argument("--methods", nargs="+", default=list(kp.METHODS), choices=kp.METHODS)
    ap.add_argument("--sequences", type=int, default=3)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--r2d2-weights", type=Path, default=DEFAULT_R2D2)
    ap.add_argument("--quick", action="store_true", help="1 sequence x 10 frames per size")
    ap.add_argument("--data", type=Path, default=None, help="a sequence folder (or folder of them) with poses.txt")
    ap.add_argument("--steps", "--step", type=int, nargs="+", default=[1, 3, 5], help="pair offsets with --data")
    ap.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="PoseOptions overrides")
    ap.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: unchanged)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    if args.quick:
        args.sequences, args.frames = 1, 10
    methods = list(args.methods)
    if "r2d2" in methods and not args.r2d2_weights.is_file():
        print(f"r2d2 skipped: no weights at {args.r2d2_weights} (python data_scripts/download_r2d2.py)")
        methods.remove("r2d2")
    if args.data is not None:
        if args.methods == list(kp.METHODS):
            methods = [m for m in methods if m != "r2d2"] or methods
        bench_data(args.data, args.steps, methods, args.r2d2_weights, _parse_set(args.set))
        return 0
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
