"""Training configuration without torch: :class:`TrainConfig`, its recipes, config files and the choice lists.

Everything here is plain Python (no torch, no OpenCV), so that ``python -m selfdeco_lite --help`` and
``python -m selfdeco_lite train --help`` build their parsers without importing the numerical stack. Each
name is defined here once and imported by the module it belongs to (``model.VARIANTS`` / ``RESNET_BLOCKS``,
``keypoints.METHODS`` / ``DEFAULT_METHOD`` / ``DEFAULT_MAX_KEYPOINTS``, ``baselines.FILLS`` / ``BASELINES``;
``train.TrainConfig``, ``train.load_config`` ... are these same objects). Notebook: 07_training.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["TrainConfig", "CPU_RECIPE", "RECIPES", "resolve_recipe", "MODES", "MODE_DEFAULTS", "MA2019_MODE",
           "CONFIG_VERSION", "check_config_version", "load_config", "VARIANTS", "MA2019_VARIANTS", "NETWORKS",
           "RESNET_BLOCKS", "METHODS", "DEFAULT_METHOD", "DEFAULT_MAX_KEYPOINTS", "FILLS",
           "BASELINES", "PATTERNS"]

# ----------------------------------------------------------------------------- choice lists

VARIANTS = ("1e-1d", "2e-1d", "2es-1d", "2es-1dp")
"""The network variants of the paper's Fig. 6 (:class:`selfdeco_lite.model.SelfDeco`)."""
MA2019_VARIANTS = ("ma2019", "ma2019-rgbd")
"""Ma et al. 2019's early-fusion network (:class:`selfdeco_lite.ma2019.EarlyFusionNet`): ``ma2019`` on grayscale +
sparse depth (their code's default ``--input gd``), ``ma2019-rgbd`` on colour + sparse depth (``--input rgbd``)."""
NETWORKS = VARIANTS + MA2019_VARIANTS
"""Every network ``TrainConfig.variant`` names (:func:`selfdeco_lite.train.build_model` builds each)."""
MODES = ("self", "l1-photo", "ma2019", "supervised")
"""Training objectives of ``TrainConfig.mode`` (:meth:`selfdeco_lite.train.Trainer.loss`)."""
RESNET_BLOCKS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}
"""RGB encoder name -> residual blocks per stage (:class:`selfdeco_lite.model.ResNetEncoder`)."""

METHODS = ("xfeat", "sift", "orb", "r2d2")
"""Keypoint methods of :func:`selfdeco_lite.keypoints.detect_and_describe` and the pose cache."""
DEFAULT_METHOD = "xfeat"
DEFAULT_MAX_KEYPOINTS = 1024

FILLS = ("nearest", "linear")
"""Classical fills usable as the network's prior (:func:`selfdeco_lite.baselines.fill`, ``prior_maps``)."""
BASELINES = ("nn", "linear", "ipbasic")
"""Names accepted by :func:`selfdeco_lite.baselines.make_baseline` and ``python -m selfdeco_lite evaluate
--baseline``."""

PATTERNS = ("lidar", "uniform")
"""The sparse patterns :func:`selfdeco_lite.sparsify.sparsify_sequence` writes."""

PNP_METHODS = ("epnp", "sqpnp", "magsac")
"""Robust PnP solvers of :attr:`selfdeco_lite.pose.PoseOptions.pnp` (defined here for the command line)."""

MATCHERS: dict[str, dict] = {
    "mnn": {"ratio": None, "mutual": True, "exact_matching": True},
    "flann-ratio": {"mutual": False, "exact_matching": False},
}
"""``poses --matcher``: the :class:`~selfdeco_lite.pose.PoseOptions` matching fields it sets. ``mnn`` (default):
exact mutual nearest neighbours, no ratio test; ``flann-ratio``: the paper's FLANN matching with Lowe's ratio
test (``--ratio``, 0.8 as in Ma et al.'s ``dataloaders/pose_estimator.py``), no mutual check."""

# ----------------------------------------------------------------------------- the configuration


def _f(default, help: str, **meta):
    """A :class:`TrainConfig` field with its command-line help (the CLI flags are generated from these)."""
    return field(default=default, metadata={"help": help, **meta})


@dataclass
class TrainConfig:
    """Everything that defines a training run (saved as ``RUN/config.json``).

    The defaults are the paper's recipe; :data:`RECIPES` holds the others. ``python -m selfdeco_lite
    train`` generates one flag per field (``--field-name``) with its help and default from here.
    """

    data: str = _f("", "folder of sequence folders to train on")
    out: str = _f("runs/train", "run folder: checkpoint.pt, config.json, log.csv, curves.png")
    recipe: str = _f("paper", "the recipe whose values fill every field not set explicitly: paper (the paper's, "
                     "for GPUs), cpu (minutes on a laptop CPU, beyond the paper), auto (paper on CUDA, cpu otherwise)",
                     choices=("auto", "paper", "cpu"))
    val_data: str | None = _f(None, "sequence folders with gt/ for validation metrics (each epoch or --val-every)")
    mode: str = _f("self", "objective: self (SelfDeco's), l1-photo (SelfDeco's with a plain L1 photometric term: no "
                   "SSIM, no min-reprojection, no auto-mask), ma2019 (Ma et al. 2019's: squared-error depth term, "
                   "photometric term where there is no sparse depth, one random nearby frame, second-order "
                   "smoothness; fills the fields not set explicitly with their values), supervised (L1 to gt/)",
                   choices=MODES)
    variant: str = _f("2es-1dp", "network: a variant of the paper's Fig. 6, or Ma et al. 2019's early-fusion network "
                      "(ma2019: grayscale + depth, ma2019-rgbd: colour + depth)", choices=NETWORKS)
    encoder: str = _f("resnet34", "RGB encoder", choices=tuple(RESNET_BLOCKS))
    width: float = _f(1.0, "channel width multiplier of the whole network, e.g. 0.25 on a CPU")
    min_depth: float = _f(0.1, "network output range, metres (the ma2019 networks: their evaluation output's floor)")
    max_depth: float = _f(10.0, "network output range, metres (about 10 indoors, 90 for KITTI)")
    init_depth: float | None = _f(None, "start the sigmoid output at this depth, metres (beyond the paper; none: "
                                  "the sigmoid midpoint); with a prior: its free output, outside the fill's hull")
    full_res: bool = _f(True, "the decoder's full-resolution skip (Ma et al. 2019)")
    pac_in_encoder: bool = _f(True, "2es-1dp: PACs inside the depth encoder (the paper), else on the decoder's "
                              "skips only")
    prior: str | None = _f(None, "beyond the paper: correct a classical fill of the sparse input (linear, nearest) "
                           "instead of predicting depth from scratch; none: the paper's network",
                           choices=("linear", "nearest"))
    prior_bound: float = _f(1.0, "with a prior: the largest log-factor of the correction (exp(b) times the fill)")
    prior_reach: float = _f(0.15, "with a prior: outside the hull of the points the fill is trusted up to this "
                            "fraction of the image diagonal from the nearest point, fading linearly")
    outside_bound: float | None = _f(None, "with a prior, outside the hull of the points: none = predict depth freely "
                                     "(from init_depth), a number = also a correction of the fill, up to exp(this)")
    fresh_points: int | None = _f(None, "draw this many sparse points afresh from gt/ each time a training frame "
                                  "is loaded, seeded per epoch and frame (Ma and Karaman's NYUv2 loader; needs "
                                  "gt/; none: the stored sparse/ maps)")
    imagenet_weights: str | None = _f("auto", "the RGB encoder's start: auto (torchvision's ImageNet weights when "
                                      "they are downloaded, data_scripts/download_imagenet_resnet.py; otherwise "
                                      "random, said at start), a torchvision-format state dict, or none (random)")
    size: tuple[int, int] | None = _f(None, "training size, WxH on the command line, (H, W) in Python and config "
                                      "files (none: the stored size)", kind="size")
    crop: tuple[int, int] | None = _f(None, "crop after resizing, WxH on the command line, (H, W) in Python: random "
                                      "when augmenting, centred otherwise (none: no crop)", kind="size")
    offsets: tuple[int, ...] = _f((-1, 1), "source frame offsets (--mode ma2019: one of them, drawn per sample)")
    pose: str = _f("pnp", "relative poses: the cached PnP poses (python -m selfdeco_lite poses DATA) or poses.txt",
                   choices=("pnp", "gt"))
    pnp_method: str = _f("xfeat", "keypoint method of the PnP pose cache", aliases=("--method",))
    augment: bool = _f(True, "flips, crops (with --crop), colour jitter and point hold-out (with --holdout, "
                          "--holdout-top)")
    holdout: tuple[float, float] | None = _f(None, "beyond the paper: hide a random fraction in [LO, HI] of the "
                                             "sparse points from the input; the depth loss still sees them (none: off)")
    holdout_top: tuple[float, float] | None = _f(None, "beyond the paper: hide every sparse point above a random "
                                                 "row, a fraction in [LO, HI] of the way from the top point to the "
                                                 "bottom one; the depth loss still sees them (none: off)")
    holdout_top_p: float = _f(1.0, "beyond the paper: with --holdout-top, the probability that a training sample's "
                              "top is hidden (the others keep every point)")
    try_holdout_top: tuple[float, float] | None = _f(None, "beyond the paper (the CPU recipe: 0 0.6): with "
                                                     "--select-frames, no --holdout-top and a sensor blind at the "
                                                     "top (--try-min-blind-top), train two candidates one after "
                                                     "the other, without the hold-out and with --holdout-top LO HI, "
                                                     "each for half of --time-limit (all the steps without one), and "
                                                     "keep the one whose weights reached the lower score on the "
                                                     "selection frames (RUN/choice.json; RUN/candidates/ keeps "
                                                     "both); none: one run")
    try_select_tolerance: float = _f(1.0, "beyond the paper: with --try-holdout-top, the --select-tolerance of the "
                                     "candidate that hides the top (in a hold-out run the score flattens while the "
                                     "gt error keeps falling); the other candidate keeps the run's own")
    try_min_blind_top: float = _f(0.1, "beyond the paper: --try-holdout-top tries only a sensor blind at the top: "
                                  "in the median training frame at least this fraction of the image's rows lies "
                                  "above the top sparse point (a 16-beam LiDAR below the optical axis: 0.49; 500 "
                                  "uniform points: 0); 0: always try")
    holdout_supervised: bool = _f(True, "beyond the paper: with --holdout / --holdout-top, the hidden points still "
                                  "count in the sparse-depth loss; --no-holdout-supervised: they leave the loss too, "
                                  "so only the images and the smoothness speak for the hidden region")
    batch_size: int = _f(16, "batch size per process")
    steps: int | None = _f(None, "total optimiser steps (overrides --epochs)", group="length")
    epochs: int = _f(30, "total epochs", group="length")
    lr: float = _f(1e-4, "initial learning rate (Adam)")
    lr_halve_every: int = _f(10, "halve the learning rate every N epochs (or steps, see --lr-schedule-unit)")
    lr_schedule_unit: str = _f("epoch", "unit of --lr-halve-every", choices=("epoch", "step"), aliases=("--lr-unit",))
    betas: tuple[float, float] = _f((0.9, 0.999), "Adam betas")
    lambda_d: float = _f(1e-3, "sparse-depth weight (--mode ma2019: of the squared error)")
    lambda_s: float = _f(0.1, "smoothness weight (--mode ma2019: of the second-order smoothness)")
    alpha: float = _f(0.85, "SSIM weight of the photometric error")
    lambda_p: float = _f(1.0, "photometric weight (0: the ablation without the photometric term)")
    photo_full_res: bool = _f(True, "the photometric error of every scale at the full image size (the paper, "
                              "Monodepth2); --no-photo-full-res: each coarse scale's at its own size (Monodepth v1, "
                              "beyond the paper: a third of the photometric work)")
    loss_scales: int | None = _f(None, "beyond the paper: the objective over the finest N of the decoder's scales "
                                 "only (none: all four, the paper)")
    automask: bool = _f(True, "Monodepth2's auto-mask: a pixel counts only where a warped source beats the unwarped "
                        "ones; --no-automask: every usable pixel counts (Monodepth2's --disable_automasking)")
    min_reproj: bool = _f(True, "Monodepth2's per-pixel minimum over the sources; --no-min-reproj: their mean "
                          "(Monodepth2's --avg_reprojection)")
    automask_tol: float = _f(2e-4, "auto-mask tolerance: a warped error must beat the identity error by this much "
                             "(measured: losses.AUTOMASK_TOL)")
    depth_reduction: str = _f("sum", "sparse-depth term: sum over measured pixels (paper) or their mean",
                              choices=("sum", "mean"))
    seed: int = _f(0, "seed of the initialisation, data order and augmentation")
    num_workers: int = _f(0, "DataLoader worker processes", aliases=("--workers",))
    cache_mb: float = _f(1024.0, "memory (MiB) for keeping decoded frames and prior fills between epochs; items are "
                         "the same with or without it (0: off)")
    threads: int | None = _f(None, "CPU threads of torch's operations (none: torch's default, one per core); on a "
                             "machine whose cores other processes keep busy, 1 can be many times faster")
    device: str = _f("auto", "auto, cpu, cuda or cuda:N")
    log_every: int = _f(10, "steps between log rows")
    checkpoint_every: int = _f(100, "steps between checkpoints (one is also written at the end)")
    select_frames: float = _f(0.0, "beyond the paper: keep this fraction of each training sequence's last frames out "
                              "of training, score the weights on them at the start and every --select-every steps "
                              "by how well their depth warps those frames' neighbours onto them (the photometric "
                              "error, no gt read) and keep the best as RUN/best.pt; 0: off")
    select_every: int = _f(100, "with --select-frames: steps between scores")
    select_tolerance: float = _f(0.0, "beyond the paper: with --select-frames, keep the latest weights whose score is "
                                 "within this many standard errors of the lowest so far (paired over the selection "
                                 "frames, their effective number for correlated neighbouring frames; 1: the "
                                 "one-standard-error rule); 0: the lowest")
    ema_decay: float | None = _f(None, "beyond the paper: also keep an exponential moving average of the weights and "
                                 "BatchNorm statistics, a <- d a + (1 - d) w after every step from the first one on "
                                 "(0.99: about the last 100 steps); it is what predicts from the checkpoint and what "
                                 "--select-frames scores; none: off")
    select_region: str = _f("all", "with --select-frames: the pixels scored: all, far (from every sparse point) or "
                            "beyond (the sensor: above the top point of each column)",
                            choices=("all", "far", "beyond"))
    val_every: int = _f(0, "steps between validations; 0: once per epoch")
    time_limit: float | None = _f(None, "seconds of training after which to stop and checkpoint (none: no limit)")
    progress: bool = _f(True, "progress bar", aliases=("--quiet",))
    skip_bad_frames: bool = _f(False, "leave out (and list) the frames whose files are damaged, which the scan at "
                               "the start of training finds; without it a damaged file stops the run before it starts")
    config_version: int = _f(2, "the conventions this config follows (2: sizes are (H, W)); not a flag", cli=False)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose value is out of range (``recipe`` must be resolved)."""
        if self.recipe not in ("paper", "cpu"):
            raise ValueError(f"recipe: expected paper or cpu after resolving auto, got {self.recipe!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        if self.variant not in NETWORKS:
            raise ValueError(f"variant: expected one of {', '.join(NETWORKS)}, got {self.variant!r}")
        if self.variant in MA2019_VARIANTS and (self.prior is not None or self.init_depth is not None):
            raise ValueError(f"prior, init_depth: the {self.variant} network predicts depth directly (no fill to "
                             f"correct, no sigmoid to start), got prior={self.prior!r}, init_depth={self.init_depth!r}")
        if self.pose not in ("pnp", "gt"):
            raise ValueError(f"pose: expected pnp or gt, got {self.pose!r}")
        if self.lr_schedule_unit not in ("epoch", "step"):
            raise ValueError(f"lr_schedule_unit: expected epoch or step, got {self.lr_schedule_unit!r}")
        if self.batch_size < 1 or (self.steps is not None and self.steps < 1) or self.epochs < 1:
            raise ValueError("batch_size, steps and epochs must be positive")
        if self.prior is not None and self.prior not in FILLS:
            raise ValueError(f"prior: expected none or one of {FILLS}, got {self.prior!r}")
        if not self.prior_reach >= 0 or (self.outside_bound is not None and not self.outside_bound > 0):
            raise ValueError(f"prior_reach, outside_bound: expected >= 0 and > 0 (or none), got {self.prior_reach}, "
                             f"{self.outside_bound}")
        if self.holdout is not None and not 0 <= self.holdout[0] <= self.holdout[1] < 1:
            raise ValueError(f"holdout: expected fractions 0 <= LO <= HI < 1, got {self.holdout}")
        if self.holdout_top is not None and not 0 <= self.holdout_top[0] <= self.holdout_top[1] < 1:
            raise ValueError(f"holdout_top: expected fractions 0 <= LO <= HI < 1, got {self.holdout_top}")
        if not 0 <= self.select_frames < 0.5 or self.select_every < 1:
            raise ValueError(f"select_frames, select_every: expected a fraction in [0, 0.5) and a positive number of "
                             f"steps, got {self.select_frames}, {self.select_every}")
        if not (self.select_tolerance >= 0 and self.try_select_tolerance >= 0):
            raise ValueError(f"select_tolerance, try_select_tolerance: expected standard errors >= 0, got "
                             f"{self.select_tolerance}, {self.try_select_tolerance}")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"ema_decay: expected a decay in (0, 1) or none, got {self.ema_decay}")
        if self.select_region not in ("all", "far", "beyond"):
            raise ValueError(f"select_region: expected all, far or beyond, got {self.select_region!r}")
        if self.loss_scales is not None and self.loss_scales < 1:
            raise ValueError(f"loss_scales: expected a number of scales >= 1 or None, got {self.loss_scales}")
        if self.try_holdout_top is not None and not 0 <= self.try_holdout_top[0] <= self.try_holdout_top[1] < 1:
            raise ValueError(f"try_holdout_top: expected fractions 0 <= LO <= HI < 1, got {self.try_holdout_top}")
        if not 0 <= self.try_min_blind_top < 1:
            raise ValueError(f"try_min_blind_top: expected a fraction of the rows in [0, 1), got "
                             f"{self.try_min_blind_top}")
        if not 0 <= self.holdout_top_p <= 1:
            raise ValueError(f"holdout_top_p: expected a probability in [0, 1], got {self.holdout_top_p}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads: expected a positive number of CPU threads or none, got {self.threads}")
        if not self.cache_mb >= 0:
            raise ValueError(f"cache_mb: expected a memory budget >= 0 MiB, got {self.cache_mb}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"time_limit: expected a positive number of seconds, got {self.time_limit}")
        if not self.data:
            raise ValueError("data: a folder of sequence folders is required")


CPU_RECIPE: dict = dict(encoder="resnet18", width=0.25, batch_size=4, lr=1e-3, lr_schedule_unit="step",
                        lr_halve_every=400, prior="linear", outside_bound=1.0, prior_reach=0.0, holdout=None,
                        holdout_top=None, lambda_d=1e-3, offsets=(-1, 1), log_every=10, imagenet_weights=None,
                        select_frames=0.1, ema_decay=0.99, try_holdout_top=(0.0, 0.6))
"""A short-run recipe for a laptop CPU (minutes, not days) -- beyond the paper, measured in
``benchmarks/real_bench.py`` and ``docs/paper_vs_implementation.md``: a quarter-width ResNet18 at the
stored image size, a 10x larger learning rate halved every 400 steps, and a linear-fill prior that the
network learns to correct -- by at most a factor e inside the convex hull of the sparse points, where
the fill interpolates, and by at most e outside it too, where the fill only extrapolates the nearest point
(``prior``, ``prior_bound``, ``outside_bound``; ``prior_reach = 0``: the bare hull). A wider bound outside,
e^3, let single seeds push dark or textureless regions beyond the sensor to the depth cap (measured in
``benchmarks/README.md``). The untrained
network is the fill, and training improves on it. It also chooses its weights without gt: the last 10 % of each
sequence's frames stay out of training, a moving average of the weights (``ema_decay = 0.99``) is scored on them
every 100 steps by the photometric error of their neighbours warped with its depth, and the best goes to
``RUN/best.pt`` (``select_frames``; on the real indoor video the last step's weights scatter from seed to seed,
the chosen ones much less, and beat the fill). With the same score :func:`selfdeco_lite.train.train` chooses
whether to hide the top of the scan from the input (``try_holdout_top = (0, 0.6)``: two runs of half the time
each) when the sensor is blind at the top (``try_min_blind_top``). Measured in ``benchmarks/README.md``: on the
real video's 16-beam LiDAR input it keeps the hold-out, on the synthetic rooms the run without it. A pattern with
points up to the top rows, such as 500 uniform points, trains one run: there the score cannot tell the two apart,
and the gt says the hold-out hurts. The paper's recipe (the :class:`TrainConfig` defaults) stays the one for
GPUs."""

RECIPES: dict[str, dict] = {"paper": {}, "cpu": CPU_RECIPE}
"""Recipe name -> the :class:`TrainConfig` values it sets (``paper``: the dataclass defaults)."""

MA2019_MODE: dict = dict(variant="ma2019", lambda_d=1.0, lambda_p=0.1, lambda_s=0.1, depth_reduction="mean",
                         offsets=(-3, -2, -1, 1, 2, 3), prior=None, imagenet_weights=None)
"""What ``mode="ma2019"`` fills in (over the recipe; a value set explicitly wins), as Ma et al.'s code
(fangchangma/self-supervised-depth-completion; the file:line of each is in :mod:`selfdeco_lite.ma2019`): their
early-fusion network on grayscale + depth (``--input gd``, the default of main.py:74-79), depth weight 1 on the mean
squared error over the measured pixels, photometric weight ``w1 = 0.1`` and smoothness weight ``w2 = 0.1``
(main.py:120-121, 223), one source drawn at random among the frames ``t-3 .. t+3`` (dataloaders/kitti_loader.py:
217-220), no classical-fill prior and no ImageNet start (``--pretrained`` is off by default, main.py:85-87). Their
optimiser (Adam, lr 1e-5, batch 1, x0.1 every 5 epochs, 11 epochs) is left to the recipe."""

MODE_DEFAULTS: dict[str, dict] = {"ma2019": MA2019_MODE}
"""Mode -> the :class:`TrainConfig` values it fills in over the recipe (:func:`load_config`)."""


def resolve_recipe(recipe: str, device: str = "auto") -> str:
    """``auto`` -> ``paper`` when the run will use CUDA, else ``cpu``; other names are returned unchanged.

    Only ``recipe="auto"`` with ``device="auto"`` imports torch (to ask whether CUDA is available).
    """
    if recipe != "auto":
        if recipe not in RECIPES:
            raise ValueError(f"recipe: expected auto, {', '.join(RECIPES)}, got {recipe!r}")
        return recipe
    cuda = device.startswith("cuda")
    if device == "auto":
        import torch

        cuda = torch.cuda.is_available()
    return "paper" if cuda else "cpu"


_TUPLE_KEYS = ("size", "crop", "offsets", "betas", "holdout", "holdout_top", "try_holdout_top")

CONFIG_VERSION = 2
"""The conventions a stored config follows (sizes are (H, W)); a config of any other version is refused."""


def check_config_version(values: dict, source: str = "config") -> dict:
    """``values`` (a checkpoint's or a run's ``config.json``) with its ``config_version`` checked.

    A config without one is read as this version; another version raises a ``ValueError`` naming ``source``.
    """
    version = int(values.get("config_version", CONFIG_VERSION))
    if version != CONFIG_VERSION:
        raise ValueError(f"{source}: config_version {version}, but this library reads version {CONFIG_VERSION} "
                         "(sizes as [H, W]); write the config again with this version")
    return {**values, "config_version": CONFIG_VERSION}


def load_config(path: str | Path | None = None, clear: tuple[str, ...] | list[str] = (), default_recipe: str = "paper",
                **overrides) -> TrainConfig:
    """A :class:`TrainConfig`: the dataclass defaults, then its recipe's values, then its mode's
    (:data:`MODE_DEFAULTS`), then a ``.toml`` / ``.json`` file, then ``overrides`` (``None`` values ignored), then
    the fields named in ``clear`` set to ``None`` (the command line's ``--field none``).

    Sizes (``size``, ``crop``) are (H, W).

    The recipe is ``overrides["recipe"]``, else the file's ``recipe``, else ``default_recipe`` (the
    command line passes ``auto``); ``auto`` is
    resolved by :func:`resolve_recipe` for the run's ``device``, and the config stores the resolved name.
    """
    values: dict = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        if path.suffix == ".toml":
            import tomllib

            values = tomllib.loads(path.read_text())
        else:
            values = json.loads(path.read_text())
        values = check_config_version(values, str(path))
    values.update({k: v for k, v in overrides.items() if v is not None})
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; known: {sorted(names)}")
    recipe = resolve_recipe(str(values.get("recipe", default_recipe)), str(values.get("device", "auto")))
    mode = MODE_DEFAULTS.get(str(values.get("mode", TrainConfig.mode)), {})
    values = {**RECIPES[recipe], **mode, **values, "recipe": recipe}
    bad = sorted(set(clear) - names)
    if bad:
        raise ValueError(f"clear: unknown config keys {bad}")
    values.update({k: None for k in clear})
    for key in _TUPLE_KEYS:
        if values.get(key) is not None:
            values[key] = tuple(values[key])
    cfg = TrainConfig(**values)
    cfg.validate()
    return cfg

