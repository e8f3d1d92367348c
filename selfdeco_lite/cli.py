"""Command line: ``python -m selfdeco_lite <command> ...`` (also installed as ``selfdeco-lite``).

Commands:
    synth     write synthetic indoor sequence folders
    demo      the main job on the embedded synthetic default (figures + metrics under runs/demo)
    evaluate  depth metrics of a model or a classical baseline (folder, NYUv2 or KITTI protocol)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` into ``(W, H)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size like 160x120 (WxH), got {text!r}") from None
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    return w, h


def _cmd_synth(args: argparse.Namespace) -> int:
    from . import synthetic

    w, h = args.size
    lidar = synthetic.LidarConfig(beams=args.beams, sweeps=args.sweeps, range_noise=args.range_noise)
    cfg = synthetic.SynthConfig(width=w, height=h, frames=args.frames, seed=args.seed, lidar=lidar,
                                moving_object=not args.static)
    if args.sequences == 1:
        paths = [synthetic.write_synthetic(args.out, cfg)]
    else:
        paths = synthetic.write_synthetic_dataset(args.out, args.sequences, seed=args.seed,
                                                  **{k: v for k, v in vars(cfg).items() if k != "seed"})
    for p in paths:
        print(f"wrote {p} ({args.frames} frames, {w}x{h})")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(Path(args.out), seed=args.seed, progress=not args.quiet)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m selfdeco_lite", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("synth", help="write synthetic indoor sequence folder(s)",
                       description="Render a synthetic indoor sequence (textured room, textureless ceiling, a moving "
                                   "object, handheld camera, multi-beam LiDAR) and write it as a sequence folder.")
    s.add_argument("out", type=Path, help="output sequence folder (or parent folder with --sequences > 1)")
    s.add_argument("--frames", type=int, default=10, help="frames per sequence (default 10)")
    s.add_argument("--size", type=_size, default=(160, 120), metavar="WxH", help="image size (default 160x120)")
    s.add_argument("--seed", type=int, default=0, help="random seed; sequence i uses seed+i (default 0)")
    s.add_argument("--sequences", type=int, default=1, help="number of sequences: OUT/seq_000, ... (default 1)")
    s.add_argument("--beams", type=int, default=16, help="LiDAR beams (default 16)")
    s.add_argument("--sweeps", type=int, default=1, help="LiDAR sweeps accumulated per frame (default 1)")
    s.add_argument("--range-noise", type=float, default=0.0, help="LiDAR range noise std in metres (default 0)")
    s.add_argument("--static", action="store_true", help="no moving object")
    s.set_defaults(func=_cmd_synth)

    d = sub.add_parser("demo", help="run the main job on the synthetic default",
                       description="Synthesise sequences, run every stage that exists end to end and write figures "
                                   "and a metrics table under OUT.")
    d.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.set_defaults(func=_cmd_demo)

    from .evaluate import add_cli as add_evaluate

    add_evaluate(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
