"""Command line: ``python -m selfdeco_lite <command> ...`` (also installed as ``selfdeco-lite``).

Commands:
    synth     write synthetic indoor sequence folders
    demo      the main job on the embedded synthetic default (figures + metrics under runs/demo)
    poses     estimate and cache PnP-RANSAC poses between neighbouring frames (for training)
    train     train SelfDeco (self-supervised), a Ma et al. 2019-style or a supervised baseline
    predict   complete one sparse depth map with a trained checkpoint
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

    run_demo(Path(args.out), seed=args.seed, progress=not args.quiet, train_steps=args.steps)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .train import NonFiniteLossError, load_config, train

    size = args.size
    overrides = dict(data=str(args.data), out=str(args.out), variant=args.variant, encoder=args.encoder,
                     width=args.width, size=size, batch_size=args.batch_size, steps=args.steps, epochs=args.epochs,
                     pose=args.pose, pnp_method=args.method, mode=args.mode, val_data=args.val_data, lr=args.lr,
                     lr_halve_every=args.lr_halve_every, lr_schedule_unit=args.lr_unit, seed=args.seed,
                     device=args.device, num_workers=args.workers, depth_reduction=args.depth_reduction,
                     lambda_d=args.lambda_d, lambda_s=args.lambda_s, offsets=args.offsets,
                     imagenet_weights=args.imagenet_weights, max_depth=args.max_depth, min_depth=args.min_depth,
                     checkpoint_every=args.checkpoint_every, log_every=args.log_every,
                     augment=False if args.no_augment else None, progress=False if args.quiet else None)
    cfg = load_config(args.config, **overrides)
    try:
        last = train(cfg, resume=args.resume)
    except NonFiniteLossError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    print(f"done: step {last.get('step', '?')}, checkpoint {Path(cfg.out) / 'checkpoint.pt'}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from . import io
    from .train import ModelPredictor

    rgb = io.read_rgb(args.rgb)
    sparse = io.read_depth_png(args.sparse)
    if sparse.shape != rgb.shape[:2]:
        raise ValueError(f"--sparse is {sparse.shape[1]}x{sparse.shape[0]} but --rgb is {rgb.shape[1]}x{rgb.shape[0]}")
    depth = ModelPredictor(args.checkpoint, args.device)(rgb, sparse)
    io.write_depth_png(args.out, depth.clip(0, io.MAX_DEPTH_PNG))
    print(f"wrote {args.out} ({depth.shape[1]}x{depth.shape[0]}, depth {depth.min():.2f}-{depth.max():.2f} m)")
    return 0


def _add_train(sub) -> None:
    t = sub.add_parser("train", help="train a depth-completion network (self-supervised by default)",
                       description="Train SelfDeco on sequence folders (python -m selfdeco_lite poses DATA first for "
                                   "--pose pnp). Flags override --config (a .toml or .json file of TrainConfig fields). "
                                   "Runs unchanged under torchrun --nproc_per_node=K for multi-GPU / multi-process.")
    t.add_argument("data", type=Path, help="folder of sequence folders to train on")
    t.add_argument("--out", type=Path, required=True, help="run folder: checkpoint.pt, config.json, log.csv, curves.png")
    t.add_argument("--config", type=Path, help="TOML/JSON file with TrainConfig fields")
    t.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt exactly where it stopped")
    t.add_argument("--variant", choices=("1e-1d", "2e-1d", "2es-1d", "2es-1dp"), help="network variant (default 2es-1dp)")
    t.add_argument("--encoder", choices=("resnet18", "resnet34"), help="RGB encoder (default resnet34)")
    t.add_argument("--width", type=float, help="channel width multiplier, e.g. 0.25 for CPU runs (default 1.0)")
    t.add_argument("--imagenet-weights", help="torchvision-format ResNet state dict to initialise the RGB encoder")
    g = t.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="total optimiser steps")
    g.add_argument("--epochs", type=int, help="total epochs (default 30)")
    t.add_argument("--size", type=_size, metavar="WxH", help="training size (default: stored size)")
    t.add_argument("--batch-size", type=int, help="batch size per process (default 16)")
    t.add_argument("--pose", choices=("pnp", "gt"), help="relative poses: cached PnP (default) or poses.txt")
    t.add_argument("--method", help="keypoint method of the PnP cache (default xfeat)")
    t.add_argument("--offsets", type=int, nargs="+", help="source frame offsets (default -1 1)")
    t.add_argument("--mode", choices=("self", "ma2019", "supervised"), help="objective (default self)")
    t.add_argument("--val-data", help="sequence folders with gt/ for validation metrics each epoch")
    t.add_argument("--lr", type=float, help="initial learning rate (default 1e-4)")
    t.add_argument("--lr-halve-every", type=int, help="halve the learning rate every N epochs (default 10)")
    t.add_argument("--lr-unit", choices=("epoch", "step"), help="unit of --lr-halve-every (default epoch)")
    t.add_argument("--lambda-d", type=float, help="sparse-depth weight (default 0.001)")
    t.add_argument("--lambda-s", type=float, help="smoothness weight (default 0.1)")
    t.add_argument("--depth-reduction", choices=("sum", "mean"), help="sparse-depth term: sum (paper) or mean")
    t.add_argument("--min-depth", type=float, help="network output range, metres (default 0.1)")
    t.add_argument("--max-depth", type=float, help="network output range, metres (default 10)")
    t.add_argument("--no-augment", action="store_true", help="no flips, crops or colour jitter")
    t.add_argument("--seed", type=int, help="seed (default 0)")
    t.add_argument("--device", help="auto, cpu, cuda or cuda:N (default auto)")
    t.add_argument("--workers", type=int, help="DataLoader workers (default 0)")
    t.add_argument("--log-every", type=int, help="steps between log rows (default 10)")
    t.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default 100)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train)

    p = sub.add_parser("predict", help="complete one sparse depth map with a trained model",
                       description="Run a trained checkpoint on one RGB image and its sparse depth PNG (uint16, m x 256) "
                                   "and write the dense depth as a PNG in the same encoding.")
    p.add_argument("--checkpoint", type=Path, required=True, help="RUN/checkpoint.pt")
    p.add_argument("--rgb", type=Path, required=True, help="colour image")
    p.add_argument("--sparse", type=Path, required=True, help="sparse depth PNG, same size")
    p.add_argument("--out", type=Path, required=True, help="output depth PNG")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.set_defaults(func=_cmd_predict)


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
    d.add_argument("--steps", type=int, default=300, help="training steps of the demo's CPU run (default 300)")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.set_defaults(func=_cmd_demo)

    from .evaluate import add_cli as add_evaluate
    from .pose import add_cli as add_poses

    add_poses(sub)
    _add_train(sub)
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
