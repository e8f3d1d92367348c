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


_NONE = "none"
_CLEARED = object()  # "--field none": set the field to None, whatever the recipe or config file say


def _config_fields():
    """``(field, resolved type)`` of every :class:`~selfdeco_lite.train.TrainConfig` field that is a flag."""
    import dataclasses
    import typing

    from .train import TrainConfig

    hints = typing.get_type_hints(TrainConfig)
    return [(f, hints[f.name]) for f in dataclasses.fields(TrainConfig) if f.name not in ("data", "out")]


def _flag_spec(f, tp) -> dict:
    """argparse keyword arguments for one config field, derived from its type and metadata."""
    import typing

    args = typing.get_args(tp)
    optional = type(None) in args
    base = next((a for a in args if a is not type(None)), tp) if optional else tp
    origin = typing.get_origin(base)
    elem = typing.get_args(base)
    if f.metadata.get("kind") == "size":
        conv, nargs = _size, None
    elif origin is tuple:
        conv = elem[0]
        nargs = "+" if (len(elem) == 2 and elem[1] is Ellipsis) else len(elem)
    else:
        conv, nargs = base, None
    spec: dict = {"type": conv}
    if "choices" in f.metadata:
        spec["choices"] = tuple(f.metadata["choices"]) + ((_NONE,) if optional else ())
        spec["type"] = str
    if optional and nargs is not None:  # "--holdout none" or "--holdout 0.1 0.4"
        spec.update(nargs="+", action=_TupleOrNone, type=str, length=nargs, convert=conv)
    elif optional and "choices" not in spec:  # "none" sets the field to None (e.g. to undo a recipe's value)
        spec["type"] = lambda text, inner=spec["type"]: _CLEARED if text.lower() == _NONE else inner(text)
    elif nargs is not None:
        spec["nargs"] = nargs
    return spec


class _TupleOrNone(argparse.Action):
    """``none`` -> None, else ``length`` values converted by ``convert`` into a tuple."""

    def __init__(self, *args, length: int | str, convert, **kwargs):
        self.length, self.convert = length, convert
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if len(values) == 1 and values[0].lower() == _NONE:
            return setattr(namespace, self.dest, _CLEARED)
        if self.length != "+" and len(values) != self.length:
            parser.error(f"{option_string}: expected {self.length} values or 'none', got {len(values)}")
        try:
            setattr(namespace, self.dest, tuple(self.convert(v) for v in values))
        except ValueError:
            parser.error(f"{option_string}: expected numbers or 'none', got {' '.join(values)}")


def _default_text(name: str, default) -> str:
    from .train import RECIPES

    show = lambda v: _NONE if v is None else (" ".join(map(str, v)) if isinstance(v, tuple) else str(v))  # noqa: E731
    text = f"default: {show(default)}"
    for recipe, values in RECIPES.items():
        if name in values and values[name] != default:
            text += f"; {recipe} recipe: {show(values[name])}"
    return text


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`~selfdeco_lite.train.TrainConfig` field, help and defaults taken from the dataclass.

    ``field_name`` -> ``--field-name``; booleans get ``--name / --no-name``; optional fields accept
    ``none``; tuples take several values; sizes are ``WxH``. A flag not given leaves the field to the
    recipe, then the ``--config`` file, then the dataclass default. ``--steps`` and ``--epochs``
    exclude each other. Extra spellings kept for older commands: ``--method``, ``--lr-unit``,
    ``--workers``, ``--quiet`` (= ``--no-progress``).
    """
    groups: dict[str, argparse._MutuallyExclusiveGroup] = {}
    for f, tp in _config_fields():
        flag = "--" + f.name.replace("_", "-")
        target = parser
        if "group" in f.metadata:
            if f.metadata["group"] not in groups:
                groups[f.metadata["group"]] = parser.add_mutually_exclusive_group()
            target = groups[f.metadata["group"]]
        default = "auto" if f.name == "recipe" else f.default  # the command line's recipe is auto
        helptext = f"{f.metadata.get('help', '')} ({_default_text(f.name, default)})"
        if tp is bool:
            target.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=helptext)
            for alias in f.metadata.get("aliases", ()):  # a negative alias: --quiet
                target.add_argument(alias, dest=f.name, action="store_false", default=None,
                                    help=f"same as --no-{f.name.replace('_', '-')}")
            continue
        names = [flag, *f.metadata.get("aliases", ())]
        spec = _flag_spec(f, tp)
        metavar = "WxH" if f.metadata.get("kind") == "size" else ("X" if spec.get("nargs") else f.name.upper())
        if "choices" in spec:
            metavar = None
        if spec.get("action") is _TupleOrNone:
            metavar = "X"
        target.add_argument(*names, dest=f.name, default=None, metavar=metavar, help=helptext, **spec)


def _cmd_train(args: argparse.Namespace) -> int:
    from .train import NonFiniteLossError, load_config, train

    given, cleared = {}, []
    for f, _ in _config_fields():
        value = getattr(args, f.name, None)
        if value is _CLEARED or (value == _NONE and "choices" in f.metadata):
            cleared.append(f.name)
        elif value is not None:
            given[f.name] = value
    cfg = load_config(args.config, clear=cleared, default_recipe="auto", data=str(args.data), out=str(args.out),
                      **given)
    print(f"recipe: {cfg.recipe} ({cfg.encoder} x{cfg.width:g}, {cfg.variant}, prior {cfg.prior or 'none'}, "
          f"lr {cfg.lr:g}, batch {cfg.batch_size}, device {cfg.device})", flush=True)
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
                                   "--pose pnp). Every TrainConfig field is a flag; flags override --config (a .toml "
                                   "or .json file of TrainConfig fields), which overrides the recipe (--recipe auto: "
                                   "the paper's on CUDA, the CPU recipe otherwise). Runs unchanged under torchrun "
                                   "--nproc_per_node=K for multi-GPU / multi-process.")
    t.add_argument("data", type=Path, help="folder of sequence folders to train on")
    t.add_argument("--out", type=Path, required=True, help="run folder: checkpoint.pt, config.json, log.csv, curves.png")
    t.add_argument("--config", type=Path, help="TOML/JSON file with TrainConfig fields")
    t.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt exactly where it stopped")
    add_config_arguments(t)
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
    from .pretrained import add_cli as add_pretrained

    add_poses(sub)
    _add_train(sub)
    add_evaluate(sub)
    add_pretrained(sub)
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
