"""Command line: ``python -m selfdeco_lite <command> ...`` (also installed as ``selfdeco-lite``).

Commands:
    synth       write synthetic indoor sequence folders
    demo        the main job on the embedded synthetic default (figures + metrics under runs/demo)
    poses       estimate and cache PnP-RANSAC poses between neighbouring frames (for training)
    train       train SelfDeco (self-supervised), a Ma et al. 2019-style or a supervised baseline
    predict     complete sparse depth with a trained checkpoint: one map, or every frame of sequence folders
    evaluate    depth metrics of a model or a classical baseline (folder, NYUv2 or KITTI protocol)
    pretrained  rebuild a shipped model (synthetic rooms or real frames) and its model card
    sparsify    re-make the sparse depth of sequence folders from their gt (virtual LiDAR or uniform samples)

Every command is registered the same way: ``_add_<command>(sub)`` declares its arguments and sets
``func=_run_<command>``, which returns the exit code. Exit codes: 0 success; 1 an error in the inputs or
while running (a message on stderr, no traceback; a full disk included); 2 a usage error (argparse's); 3
training stopped on a non-finite loss; 130 interrupted: ``train`` pauses on Ctrl-C or SIGTERM (it writes the
checkpoint of the current step and ``--resume`` continues; a second Ctrl-C aborts at once), every other command
stops at once (``poses`` and ``pretrained`` resume where they were). Choices come from the
library (``config.VARIANTS`` through ``TrainConfig``, ``config.METHODS``, ``config.BASELINES``), never from
copied lists.

The parser needs no torch: :mod:`selfdeco_lite.config` holds ``TrainConfig`` and the choice lists, and
:func:`main` declares only the arguments of the command it runs (``--help`` alone declares none), so
``python -m selfdeco_lite --help`` and ``... train --help`` answer without importing the numerical stack.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from . import config

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_NONFINITE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

SUMMARIES = {
    "synth": "write synthetic indoor sequence folder(s)",
    "demo": "run the main job on the synthetic default",
    "poses": "pre-compute relative poses (keypoints + PnP-RANSAC on sparse depth) for training",
    "train": "train a depth-completion network (self-supervised by default)",
    "predict": "complete sparse depth with a trained model: one map or every frame of sequence folders",
    "evaluate": "evaluate a checkpoint or a classical baseline (folder, NYUv2 or KITTI protocol)",
    "pretrained": "rebuild a shipped model (synthetic rooms or real frames) and its model card",
    "sparsify": "re-make the sparse depth of sequence folders from their gt",
}
"""Each command's one-line summary (its line in the top-level ``--help``)."""

IPBASIC_KITTI_CAP = 100.0
"""IP-Basic's depth cap (metres) when the protocol has none: its published KITTI setting."""


def _size(text: str) -> tuple[int, int]:
    """Parse command-line ``WxH`` text into the Python API's ``(H, W)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a size like 160x120 (WxH), got {text!r}") from None
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    return h, w


def _net_size(text: str) -> tuple[int, int] | str:
    """``--net-size``: ``train`` (the checkpoint's training size) or ``WxH``."""
    return "train" if text.lower() == "train" else _size(text)


_NET_SIZE_HELP = ("run the network at this size, WxH, or at the checkpoint's training size (train), and resize its "
                  "depth back to the input's size (default: the input's own size)")


# ----------------------------------------------------------------------------- synth

def _add_synth(sub: argparse._SubParsersAction) -> None:
    """synth OUT [--frames N] [--size WxH] ..."""
    s = sub.add_parser("synth", help=SUMMARIES["synth"],
                       description="Render a synthetic indoor sequence (textured room, textureless ceiling, a moving "
                                   "object, handheld camera, multi-beam LiDAR) and write it as a sequence folder.")
    s.add_argument("out", type=Path, help="output sequence folder (or parent folder with --sequences > 1)")
    s.add_argument("--frames", type=int, default=10, help="frames per sequence (default 10)")
    s.add_argument("--size", type=_size, default="160x120", metavar="WxH", help="image size (default 160x120)")
    s.add_argument("--seed", type=int, default=0, help="random seed; sequence i uses seed+i (default 0)")
    s.add_argument("--sequences", type=int, default=1, help="number of sequences: OUT/seq_000, ... (default 1)")
    s.add_argument("--beams", type=int, default=16, help="LiDAR beams (default 16)")
    s.add_argument("--sweeps", type=int, default=1, help="LiDAR sweeps accumulated per frame (default 1)")
    s.add_argument("--range-noise", type=float, default=0.0, help="LiDAR range noise std in metres (default 0)")
    s.add_argument("--static", action="store_true", help="no moving object")
    s.add_argument("--ceiling", choices=("plain", "textured"), default="plain",
                   help="plain (textureless, the default) or textured (tiles, lamps, vents); the LiDAR never "
                        "sees the ceiling either way")
    s.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from . import synthetic

    h, w = args.size
    lidar = synthetic.LidarConfig(beams=args.beams, sweeps=args.sweeps, range_noise=args.range_noise)
    cfg = synthetic.SynthConfig(width=w, height=h, frames=args.frames, seed=args.seed, lidar=lidar,
                                moving_object=not args.static, ceiling=args.ceiling)
    if args.sequences == 1:
        paths = [synthetic.write_synthetic(args.out, cfg)]
    else:
        paths = synthetic.write_synthetic_dataset(args.out, args.sequences, seed=args.seed,
                                                  **{k: v for k, v in vars(cfg).items() if k != "seed"})
    for p in paths:
        print(f"wrote {p} ({args.frames} frames, {w}x{h})")
    return 0


# ----------------------------------------------------------------------------- demo

def _add_demo(sub: argparse._SubParsersAction) -> None:
    """demo [--out DIR] [--steps N]"""
    d = sub.add_parser("demo", help=SUMMARIES["demo"],
                       description="Synthesise sequences, run every stage that exists end to end and write figures "
                                   "and a metrics table under OUT.")
    d.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--steps", type=int, default=300, help="training steps of the demo's CPU run (default 300)")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.set_defaults(func=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    with _interrupts_stop_training():
        run_demo(Path(args.out), seed=args.seed, progress=not args.quiet, train_steps=args.steps)
    return EXIT_OK


@contextmanager
def _interrupts_stop_training():
    """For commands that go on with the trained model after ``Trainer.fit`` (demo): Ctrl-C stops
    them at once, as before, instead of pausing the training and evaluating or exporting a half-trained model."""
    from .train import Trainer

    previous, Trainer.pause_on_interrupt = Trainer.pause_on_interrupt, False
    try:
        yield
    finally:
        Trainer.pause_on_interrupt = previous


# ----------------------------------------------------------------------------- poses

def _add_poses(sub: argparse._SubParsersAction) -> None:
    """poses DATA [--method xfeat] [--offsets -1 1] [--matcher mnn|flann-ratio] [--ratio R] ..."""
    p = sub.add_parser(
        "poses", help=SUMMARIES["poses"],
        description="Estimate T_s_t for every frame and offset of every sequence folder under DATA and cache them in "
                    "<seq>/poses_pnp_<method>.json (resumable; training reads the cache).")
    p.add_argument("data", type=Path, help="a sequence folder or a folder of them")
    p.add_argument("--method", choices=config.METHODS, default=config.DEFAULT_METHOD,
                   help="keypoints (default: %(default)s)")
    p.add_argument("--offsets", type=int, nargs="+", default=[-1, 1], help="source offsets (default: -1 1)")
    p.add_argument("--max-keypoints", type=int, default=config.DEFAULT_MAX_KEYPOINTS,
                   help="per image (default: %(default)s)")
    p.add_argument("--weights", type=Path, default=None, help="weights file (required for r2d2: r2d2_WASF_N16.pt)")
    p.add_argument("--device", default="cpu", help="torch device for xfeat / r2d2 (default: cpu)")
    p.add_argument("--matcher", choices=tuple(config.MATCHERS), default="mnn",
                   help="mnn: exact mutual nearest neighbours (default); flann-ratio: the paper's FLANN matching "
                        "with Lowe's ratio test (--ratio)")
    p.add_argument("--ratio", type=float, default=None,
                   help="Lowe's ratio (flann-ratio; default 0.8, as Ma et al.); with mnn: an extra ratio test")
    p.add_argument("--max-depth-spread", type=float, default=None, metavar="M",
                   help="drop a keypoint whose sparse depths within the lifting radius differ by more than M metres "
                        "(a depth edge; default: keep it)")
    p.add_argument("--radius", type=float, default=None,
                   help="lifting radius in pixels (default: the long image side / 45)")
    p.add_argument("--pnp", choices=config.PNP_METHODS, default="magsac",
                   help="robust PnP solver (default magsac: MAGSAC++; epnp: classic RANSAC with EPnP)")
    p.add_argument("--overwrite", action="store_true", help="recompute existing caches")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_poses)


def pose_options_from_args(args: argparse.Namespace) -> dict:
    """The :class:`~selfdeco_lite.pose.PoseOptions` fields that ``poses``' matching, lifting and PnP flags set."""
    ratio = args.ratio if args.ratio is not None else (0.8 if args.matcher == "flann-ratio" else None)
    if ratio is not None and not 0 < ratio <= 1:
        raise ValueError(f"--ratio: expected a ratio in (0, 1], got {ratio:g}")
    if args.max_depth_spread is not None and args.max_depth_spread < 0:
        raise ValueError(f"--max-depth-spread: expected metres >= 0, got {args.max_depth_spread:g}")
    return {**config.MATCHERS[args.matcher], "ratio": ratio, "max_depth_spread": args.max_depth_spread,
            "radius": args.radius, "pnp": args.pnp}


def _run_poses(args: argparse.Namespace) -> int:
    """Runs :func:`selfdeco_lite.pose_cache.precompute_poses` and prints one summary line per sequence."""
    import time

    from .pose_cache import precompute_poses, read_pose_cache

    t0 = time.perf_counter()
    paths = precompute_poses(args.data, method=args.method, offsets=args.offsets, overwrite=args.overwrite,
                             progress=not args.quiet, device=args.device, weights=args.weights,
                             max_keypoints=args.max_keypoints, **pose_options_from_args(args))
    for path in paths:
        cache = read_pose_cache(path.parent, args.method, check_fingerprint=False)
        motion = cache.motion()
        pairs = sum(m["pairs"] for m in motion.values())
        moves = "; ".join(f"{o:+d}: {m['ok']}/{m['pairs']} ok, median {m['rotation_deg']:.2f} deg, "
                          f"{100 * m['translation_m']:.1f} cm" for o, m in motion.items())
        print(f"{path}: {int(cache.valid.sum())}/{pairs} poses ok ({moves})")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


# ----------------------------------------------------------------------------- train

_NONE = "none"
_CLEARED = object()  # "--field none": set the field to None, whatever the recipe or config file say


def _config_fields():
    """``(field, resolved type)`` of every :class:`~selfdeco_lite.config.TrainConfig` field that is a flag."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(config.TrainConfig)
    return [(f, hints[f.name]) for f in dataclasses.fields(config.TrainConfig)
            if f.name not in ("data", "out") and f.metadata.get("cli", True)]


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
    show = lambda v: _NONE if v is None else (" ".join(map(str, v)) if isinstance(v, tuple) else str(v))  # noqa: E731
    text = f"default: {show(default)}"
    for recipe, values in config.RECIPES.items():
        if name in values and values[name] != default:
            text += f"; {recipe} recipe: {show(values[name])}"
    for mode, values in config.MODE_DEFAULTS.items():
        if name in values:
            text += f"; --mode {mode}: {show(values[name])}"
    return text


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`~selfdeco_lite.config.TrainConfig` field, help and defaults taken from the dataclass.

    ``field_name`` -> ``--field-name``; booleans get ``--name / --no-name``; optional fields accept
    ``none``; tuples take several values; sizes are ``WxH``. A flag not given leaves the field to the
    ``--config`` file, then the mode (``--mode ma2019``), then the recipe, then the dataclass default.
    ``--steps`` and ``--epochs`` exclude each other. Extra spellings: ``--method``,
    ``--lr-unit``, ``--workers``, ``--quiet`` (= ``--no-progress``).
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


def _add_train(sub: argparse._SubParsersAction) -> None:
    """train DATA --out RUN [every TrainConfig field as a flag]"""
    t = sub.add_parser("train", help=SUMMARIES["train"],
                       description="Train SelfDeco on sequence folders (python -m selfdeco_lite poses DATA first for "
                                   "--pose pnp). Every TrainConfig field is a flag; flags override --config (a .toml "
                                   "or .json file of TrainConfig fields), which overrides the recipe (--recipe auto: "
                                   "the paper's on CUDA, the CPU recipe otherwise). Runs unchanged under torchrun "
                                   "--nproc_per_node=K for multi-GPU / multi-process.")
    t.add_argument("data", type=Path, help="folder of sequence folders to train on")
    t.add_argument("--out", type=Path, required=True,
                   help="run folder: checkpoint.pt, config.json, log.csv, curves.png")
    t.add_argument("--config", type=Path, help="TOML/JSON file with TrainConfig fields")
    t.add_argument("--resume", action="store_true",
                   help="continue OUT/checkpoint.pt exactly where it stopped (Ctrl-C pauses a run: it writes the "
                        "checkpoint of the current step and exits 130); OUT/checkpoint.prev.pt if that is damaged")
    add_config_arguments(t)
    t.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    """Trains; exit :data:`EXIT_INTERRUPTED` after an interrupt (the trainer's line says how to continue)."""
    given, cleared = {}, []
    for f, _ in _config_fields():
        value = getattr(args, f.name, None)
        if value is _CLEARED or (value == _NONE and "choices" in f.metadata):
            cleared.append(f.name)
        elif value is not None:
            given[f.name] = value
    cfg = config.load_config(args.config, clear=cleared, default_recipe="auto", data=str(args.data),
                             out=str(args.out), **given)
    print(f"recipe: {cfg.recipe} ({cfg.encoder} x{cfg.width:g}, {cfg.variant}, prior {cfg.prior or 'none'}, "
          f"lr {cfg.lr:g}, batch {cfg.batch_size}, device {cfg.device})", flush=True)
    from .train import NonFiniteLossError, kept_weights, train

    try:
        last = train(cfg, resume=args.resume, resume_hint="`--resume`")
    except NonFiniteLossError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NONFINITE
    if last["interrupted"]:
        return EXIT_INTERRUPTED
    kept = kept_weights(cfg.out)
    print(f"done: step {last.get('step', '?')}"
          + (f" of the candidate {last['candidate']}" if last.get("candidate") else "")
          + f", checkpoint {Path(cfg.out) / 'checkpoint.pt'}"
          + (f"; predict with the chosen weights, {kept}" if kept.name == "best.pt" else ""))
    return EXIT_OK


# ----------------------------------------------------------------------------- predict

def _add_predict(sub: argparse._SubParsersAction) -> None:
    """predict --checkpoint C (--rgb IMG --sparse PNG | --data DATA) --out PNG|DIR"""
    p = sub.add_parser("predict", help=SUMMARIES["predict"],
                       description="Run a trained checkpoint on one RGB image and its sparse depth PNG "
                                   "(uint16, m x 256) and write the dense depth as a PNG in the same encoding; "
                                   "with --data, on every frame of the sequence folders at or below DATA, one PNG "
                                   "per frame under OUT/<sequence>/ (e.g. after training on that very video: "
                                   "self-supervision needs no gt).")
    p.add_argument("--checkpoint", type=Path, required=True, help="RUN/checkpoint.pt")
    p.add_argument("--rgb", type=Path, help="colour image (with --sparse)")
    p.add_argument("--sparse", type=Path, help="sparse depth PNG, same size")
    p.add_argument("--data", type=Path, help="sequence folders to complete, frame by frame (instead of --rgb/--sparse)")
    p.add_argument("--out", type=Path, required=True, help="output depth PNG; with --data, a folder")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--net-size", type=_net_size, default=None, metavar="WxH|train", help=_NET_SIZE_HELP)
    p.set_defaults(func=_run_predict)


def _run_predict(args: argparse.Namespace) -> int:
    from . import io
    from .predict import ModelPredictor

    one_frame = args.rgb is not None or args.sparse is not None
    if (args.data is not None and one_frame) or (args.data is None and (args.rgb is None or args.sparse is None)):
        raise ValueError("predict: give either --rgb and --sparse (one frame) or --data (sequence folders)")
    predictor = ModelPredictor(args.checkpoint, args.device, size=args.net_size)
    if args.data is not None:
        return _predict_folders(predictor, args.data, args.out)
    rgb = io.read_rgb(args.rgb)
    sparse = io.read_depth_png(args.sparse)
    if sparse.shape != rgb.shape[:2]:
        raise ValueError(f"--sparse is {sparse.shape[1]}x{sparse.shape[0]} but --rgb is {rgb.shape[1]}x{rgb.shape[0]}")
    depth = predictor(rgb, sparse)
    io.write_depth_png(args.out, depth.clip(0, io.MAX_DEPTH_PNG))
    print(f"wrote {args.out} ({depth.shape[1]}x{depth.shape[0]}, depth {depth.min():.2f}-{depth.max():.2f} m)")
    return EXIT_OK


def _predict_folders(predictor: Callable, data: Path, out: Path) -> int:
    """Complete every frame of the sequence folders at or below ``data``: ``out/<sequence relative to data>/<stem>.png``
    (uint16, m x 256), each written atomically, so an interrupted run leaves only whole files."""
    from . import io
    from .utils import progress_bar

    seqs = io.find_sequences(data)
    if not seqs:
        raise ValueError(f"--data {data}: no sequence folders (folders with intrinsics.txt and rgb/) at or below it")
    out_r = out.resolve()
    for seq in seqs:
        if out_r == seq.resolve() or seq.resolve() in out_r.parents:
            raise ValueError(f"--out {out} is inside the input sequence {seq}; choose a folder outside the data")
    n = 0
    for path in seqs:
        seq = io.read_sequence(path)
        rel = path.relative_to(data) if path != data else Path(path.name)
        (out / rel).mkdir(parents=True, exist_ok=True)
        for i in progress_bar(range(len(seq)), desc=str(rel)):
            f = seq.frame(i)
            try:
                depth = predictor(f.rgb, f.sparse, seq.K)
            except ValueError as e:  # e.g. a frame without any sparse point: say which frame
                raise ValueError(f"{path} frame {f.stem}: {e}") from e
            io.write_depth_png(out / rel / f"{f.stem}.png", depth.clip(0, io.MAX_DEPTH_PNG))
            n += 1
    print(f"wrote {n} depth PNGs of {len(seqs)} sequence(s) under {out}")
    return EXIT_OK


# ----------------------------------------------------------------------------- evaluate

def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    """evaluate DATA (--checkpoint C | --baseline B) [--protocol folder|nyuv2|kitti] ..."""
    p = sub.add_parser(
        "evaluate", help=SUMMARIES["evaluate"],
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
    src.add_argument("--baseline", choices=config.BASELINES,
                     help="a classical baseline: nearest-neighbour fill or IP-Basic")
    p.add_argument("--protocol", choices=("folder", "nyuv2", "kitti"), default="folder", help="default: folder")
    p.add_argument("--samples", type=int, default=500, metavar="N",
                   help="NYUv2: sparse samples per image (the paper: 200 or 500; default 500)")
    p.add_argument("--seed", type=int, default=0, help="NYUv2: seed of the sparse sampling (default 0)")
    p.add_argument("--split", type=Path, metavar="FILE",
                   help="NYUv2: splits.mat or a text list of 1-based test indices "
                        "(default: splits.mat next to the .mat)")
    p.add_argument("--size", choices=("crop", "native"), default="crop",
                   help="NYUv2: 228x304 protocol crop (default) or native 480x640")
    p.add_argument("--max-depth", type=float, default=None, metavar="M",
                   help="evaluation cap on ground truth in metres (NYUv2: 10; folder: none; KITTI has none)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="evaluate only the first N images")
    p.add_argument("--regions", action="store_true",
                   help="folder: also RMSE / MAE on the pixels far from every sparse point and beyond the sensor "
                        "(above the top sparse point of each column), in the table and the JSON")
    p.add_argument("--far-radius", type=float, default=5.0, metavar="PX",
                   help="with --regions: the far region is farther than PX pixels from every point (default 5)")
    p.add_argument("--photometric", action="store_true",
                   help="folder: also the gt-free score per region, the photometric error of the neighbouring "
                        "views warped with the predicted depth (lower is better; needs poses: `poses DATA` "
                        "first, or --pose gt); on folders without gt/ the only score")
    p.add_argument("--offsets", type=int, nargs="+", default=[-1, 1], metavar="O",
                   help="with --photometric: the neighbouring frames (default -1 1)")
    p.add_argument("--pose", choices=("pnp", "gt"), default="pnp",
                   help="with --photometric: the cached PnP poses (default) or the folder's poses.txt")
    p.add_argument("--json", type=Path, default=None, metavar="OUT", help="write the results as JSON")
    p.add_argument("--device", default="cpu", help="device for --checkpoint (default cpu)")
    p.add_argument("--net-size", type=_net_size, default=None, metavar="WxH|train",
                   help="with --checkpoint: " + _NET_SIZE_HELP)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_evaluate)


def _nyuv2_paths(data: Path, split: Path | None) -> tuple[Path, Path | None]:
    mat = data / "nyu_depth_v2_labeled.mat" if data.is_dir() else data
    if split is None:
        cand = mat.parent / "splits.mat"
        split = cand if cand.is_file() else None
    return mat, split


def _run_evaluate(args: argparse.Namespace) -> int:
    """Prints the metrics table and writes ``--json``."""
    from .datasets.nyuv2 import NYU_MAX_DEPTH
    from .evaluate import (
        evaluate_folder,
        evaluate_kitti,
        evaluate_nyuv2,
        format_region_table,
        format_table,
        make_predictor,
        write_results,
    )

    show = False if args.quiet else None
    for flag, on in (("--regions", args.regions), ("--photometric", args.photometric)):
        if on and args.protocol != "folder":
            print(f"error: {flag} is for the folder protocol (sequence folders), not {args.protocol}",
                  file=sys.stderr)
            return EXIT_USAGE
    cap = NYU_MAX_DEPTH if args.protocol == "nyuv2" and args.max_depth is None else args.max_depth
    # IP-Basic inverts depth below its cap: the evaluation cap where there is one, else KITTI's 100 m.
    fill_cap = cap if cap is not None and args.protocol != "kitti" else IPBASIC_KITTI_CAP
    if args.net_size is not None and args.checkpoint is None:
        print("error: --net-size is for --checkpoint (a baseline fills at the input's size)", file=sys.stderr)
        return EXIT_USAGE
    predictor = make_predictor(baseline=args.baseline, checkpoint=args.checkpoint, max_depth=fill_cap,
                               device=args.device, size=args.net_size)
    if args.protocol == "nyuv2":
        mat, split = _nyuv2_paths(args.data, args.split)
        if split is None:
            print(f"note: no split file given or found next to {mat}; evaluating every image in it "
                  "(not the official 654-image test set)", file=sys.stderr)
        res = evaluate_nyuv2(mat, predictor, split_path=split, samples=args.samples, seed=args.seed, size=args.size,
                             max_depth=cap, limit=args.limit, progress=show)
    elif args.protocol == "kitti":
        if args.max_depth is not None:
            print("note: the KITTI protocol evaluates every ground-truth pixel; --max-depth is ignored",
                  file=sys.stderr)
        res = evaluate_kitti(args.data, predictor, limit=args.limit, progress=show)
    elif args.photometric and not _has_gt(args.data):
        return _report_photometric(args, predictor, show, {})
    else:
        res = evaluate_folder(args.data, predictor, max_depth=cap, limit=args.limit, progress=show,
                              regions=args.regions, far_radius=args.far_radius)
    print(format_table(res))
    if args.regions:
        print(format_region_table(res))
    print(f"{res['protocol']}: {res['mean']['n_images']} images in {res['seconds']:.1f} s")
    if args.photometric:
        return _report_photometric(args, predictor, show, res)
    if args.json is not None:
        print(f"wrote {write_results(res, args.json)}")
    return EXIT_OK


def _has_gt(data: Path) -> bool:
    from . import io

    return any(io.read_sequence(s).has_gt for s in io.find_sequences(data))


def _report_photometric(args: argparse.Namespace, predictor, show: bool | None, res: dict) -> int:
    """Prints the gt-free table and writes ``--json`` (``res`` with a ``photometric`` entry, or that alone)."""
    from .evaluate import evaluate_photometric, format_photometric_table, write_results

    photo = evaluate_photometric(args.data, predictor, offsets=args.offsets, pose=args.pose, far_radius=args.far_radius,
                                 limit=args.limit, progress=show)
    print(format_photometric_table(photo))
    print(f"photometric: {len(photo['per_image'])} images in {photo['seconds']:.1f} s (no gt read)")
    if args.json is not None:
        print(f"wrote {write_results({**res, 'photometric': photo} if res else photo, args.json)}")
    return EXIT_OK


# ----------------------------------------------------------------------------- pretrained

def _add_pretrained(sub: argparse._SubParsersAction) -> None:
    """pretrained [--model synthetic|real] [--source DIR] [--out DIR] [--work DIR] [--steps N]"""
    p = sub.add_parser("pretrained", help=SUMMARIES["pretrained"],
                       description="Rebuild a shipped model: synthetic (synthesise the rooms of pretrained.RECIPE) or "
                                   "real (frames 0-209 of the real indoor video --source, LiDAR-resampled: "
                                   "pretrained.REAL_RECIPE); cache PnP poses, train the CPU recipe self-supervised, "
                                   "export float16 weights and write the model card. An interrupted build (Ctrl-C "
                                   "writes a checkpoint) resumes when run again.")
    p.add_argument("--model", choices=("synthetic", "real"), default="synthetic",
                   help="which shipped model (default synthetic)")
    p.add_argument("--source", type=Path, default=None,
                   help="real: the video's sequence folder with frames 0-279 and gt/ (hololens_train)")
    p.add_argument("--out", type=Path, default=None, help="weights and card folder (default: the package's weights/)")
    p.add_argument("--work", type=Path, default=None,
                   help="data and training run (default runs/pretrained or runs/pretrained_real)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_run_pretrained)


def _run_pretrained(args: argparse.Namespace) -> int:
    from .pretrained import ROOT, _card_markdown, _real_card_markdown, build, build_real

    command = "python -m selfdeco_lite " + " ".join(sys.argv[1:]) if sys.argv[1:] else "make pretrained"
    out = args.out or ROOT
    if args.model == "real":
        if args.source is None:
            print("error: --model real needs --source: the real indoor video's frames 0-279 (hololens_train)",
                  file=sys.stderr)
            return EXIT_ERROR
        c = build_real(args.source, out, args.work or Path("runs/pretrained_real"), args.steps, args.threads,
                       progress=not args.quiet, command=command)
        print(_real_card_markdown(c))
        return EXIT_OK
    c = build(out, args.work or Path("runs/pretrained"), args.steps, args.threads, progress=not args.quiet,
              command=command)
    print(_card_markdown(c))
    return EXIT_OK


# ----------------------------------------------------------------------------- sparsify

def _elevation(text: str) -> tuple[float, float]:
    """Parse command-line ``LO:HI`` degrees into ``(lo, hi)``."""
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO:HI in degrees like -31:-1, got {text!r}") from None
    if not -90 < lo <= hi < 90:
        raise argparse.ArgumentTypeError(f"expected -90 < LO <= HI < 90 degrees, got {text!r}")
    return lo, hi


def _add_sparsify(sub: argparse._SubParsersAction) -> None:
    """sparsify SRC OUT [--pattern lidar|uniform] [--beams N] [--elevation=LO:HI] ..."""
    from .config import PATTERNS

    s = sub.add_parser(
        "sparsify", help=SUMMARIES["sparsify"],
        description="Copy sequence folders with gt/ to OUT (same relative layout, same rgb, gt, intrinsics and poses) "
                    "with sparse/ read off the ground truth: a virtual multi-beam LiDAR at the camera centre or "
                    "uniform samples. Each output holds SPARSIFY.json with the pattern and its parameters. "
                    "KITTI-like LiDAR: --beams 64 --elevation=-25:3.")
    s.add_argument("src", type=Path, help="a sequence folder with gt/ or a folder of them")
    s.add_argument("out", type=Path, help="output folder (must not exist or be empty, unless --overwrite)")
    s.add_argument("--pattern", choices=PATTERNS, default="lidar", help="default: %(default)s")
    s.add_argument("--beams", type=int, default=16, help="lidar: number of beams (default 16)")
    s.add_argument("--elevation", type=_elevation, default="-31:-1", metavar="LO:HI",
                   help="lidar: lowest and highest beam elevation in degrees, positive up; write --elevation=-31:-1 "
                        "with '=' for negative values (default -31:-1)")
    s.add_argument("--column-step", type=int, default=2, help="lidar: one point every N image columns (default 2)")
    s.add_argument("--points", type=int, default=500, help="uniform: points per frame (default 500)")
    s.add_argument("--seed", type=int, default=0, help="uniform: seed of the per-frame draws (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace what an earlier run wrote to OUT")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_run_sparsify)


def _run_sparsify(args: argparse.Namespace) -> int:
    """Runs :func:`selfdeco_lite.sparsify.sparsify_dataset` and prints one line per written sequence."""
    import json

    from .sparsify import SPARSIFY_FILE, sparsify_dataset

    paths = sparsify_dataset(args.src, args.out, args.pattern, beams=args.beams, elevation=args.elevation,
                             column_step=args.column_step, points=args.points, seed=args.seed,
                             overwrite=args.overwrite, progress=not args.quiet)
    for p in paths:
        info = json.loads((p / SPARSIFY_FILE).read_text())
        print(f"wrote {p} ({info['frames']} frames, {args.pattern}, "
              f"{info['points_per_frame']['mean']:.1f} points per frame)")
    return EXIT_OK


# ----------------------------------------------------------------------------- parser

COMMANDS = (("synth", _add_synth), ("demo", _add_demo), ("poses", _add_poses), ("train", _add_train),
            ("predict", _add_predict), ("evaluate", _add_evaluate), ("pretrained", _add_pretrained),
            ("sparsify", _add_sparsify))
"""The subcommands in ``--help`` order, each with its registration function."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``python -m selfdeco_lite`` parser with every command of :data:`COMMANDS`.

    Args:
        command: declare only this command's arguments (``""``: none); the others are listed with their
            one-line summary, which is all the top-level ``--help`` shows. ``None``: every command's.
            Some commands' declarations import torch (``pretrained``, ``sparsify``: their defaults come from
            their modules); :func:`main` declares only the command it runs.
    """
    p = argparse.ArgumentParser(prog="python -m selfdeco_lite", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, add in COMMANDS:
        if command is None or name == command:
            add(sub)
        else:
            sub.add_parser(name, help=SUMMARIES[name])
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; errors in the inputs exit with :data:`EXIT_ERROR` and a message."""
    argv = sys.argv[1:] if argv is None else list(argv)
    names = [name for name, _ in COMMANDS]
    args = build_parser(argv[0] if argv and argv[0] in names else "").parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as e:  # FileNotFoundError is an OSError, so is train.CheckpointError
        print(f"error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt as e:  # train: a second Ctrl-C (train.TrainingAborted names the last checkpoint)
        print(f"interrupted: {e}" if str(e) else "interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
