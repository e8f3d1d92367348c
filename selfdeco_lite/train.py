"""Training: the paper's recipe, exact resume, non-finite stop, CSV logs, DistributedDataParallel.

The recipe (Sec. IV-B): Adam with betas (0.9, 0.999), learning rate 1e-4 halved every 10 epochs, 30
epochs, batch 16, the total loss of :func:`selfdeco_lite.losses.total_loss` (lambda_d = 0.001,
lambda_s = 0.1, alpha = 0.85). Everything is a field of :class:`TrainConfig`, set from a TOML/JSON file
and/or command-line flags.

Modes:

* ``self`` -- SelfDeco's self-supervised objective (the default);
* ``ma2019`` -- a Ma et al. 2019-style comparison: plain L1 photometric term averaged over the sources
  (no SSIM, no min-reprojection, no auto-mask) plus the sparse-depth and smoothness terms;
* ``supervised`` -- L1 to ``gt/`` where it is valid (a supervised baseline; the only mode that reads gt).

Checkpoints (``RUN/checkpoint.pt``, written atomically) hold the model, optimiser, scheduler, step,
epoch, position in the epoch, RNG states and the config, and **resume exactly**: the data order is a
function of ``(seed, epoch)`` and the augmentation of ``(seed, epoch, index)``, so N steps + resume +
N steps gives the same weights as 2N steps. A non-finite loss stops training with
:class:`NonFiniteLossError` and leaves the last good checkpoint untouched.

Multi-GPU / multi-process: run the same command under ``torchrun --nproc_per_node=K``; the trainer
joins the process group (nccl on CUDA, gloo on CPU), wraps the model in DistributedDataParallel,
splits each epoch's shuffled order between ranks, and logs / checkpoints on rank 0 only.

A trained checkpoint is used through :mod:`selfdeco_lite.predict`. Notebook: 07_training.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from . import io
from .data import AugmentConfig, SequenceDataset, collate
from .model import RESNET_BLOCKS, VARIANTS
from .utils import progress_enabled

__all__ = ["CPU_RECIPE", "RECIPES", "resolve_recipe", "TrainConfig", "DistEnv", "Trainer", "NonFiniteLossError",
           "EpochSampler", "load_config", "train", "load_checkpoint", "build_model"]


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf; the last good checkpoint is left as it was."""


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
    mode: str = _f("self", "objective: self (SelfDeco), ma2019 (plain L1 photometric), supervised (L1 to gt/)",
                   choices=("self", "ma2019", "supervised"))
    variant: str = _f("2es-1dp", "network variant (paper Fig. 6)", choices=VARIANTS)
    encoder: str = _f("resnet34", "RGB encoder", choices=tuple(RESNET_BLOCKS))
    width: float = _f(1.0, "channel width multiplier of the whole network, e.g. 0.25 on a CPU")
    min_depth: float = _f(0.1, "network output range, metres")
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
    imagenet_weights: str | None = _f(None, "torchvision-format ResNet state dict to initialise the RGB encoder")
    size: tuple[int, int] | None = _f(None, "training size, WxH on the command line, (H, W) in Python and config "
                                      "files (none: the stored size)", kind="size")
    crop: tuple[int, int] | None = _f(None, "crop after resizing, WxH on the command line, (H, W) in Python: random "
                                      "when augmenting, centred otherwise (none: no crop)", kind="size")
    offsets: tuple[int, ...] = _f((-1, 1), "source frame offsets")
    pose: str = _f("pnp", "relative poses: the cached PnP poses (python -m selfdeco_lite poses DATA) or poses.txt",
                   choices=("pnp", "gt"))
    pnp_method: str = _f("xfeat", "keypoint method of the PnP pose cache", aliases=("--method",))
    augment: bool = _f(True, "flips, crops (with --crop), colour jitter and point hold-out (with --holdout)")
    holdout: tuple[float, float] | None = _f(None, "beyond the paper: hide a random fraction in [LO, HI] of the "
                                             "sparse points from the input; the depth loss still sees them (none: off)")
    batch_size: int = _f(16, "batch size per process")
    steps: int | None = _f(None, "total optimiser steps (overrides --epochs)", group="length")
    epochs: int = _f(30, "total epochs", group="length")
    lr: float = _f(1e-4, "initial learning rate (Adam)")
    lr_halve_every: int = _f(10, "halve the learning rate every N epochs (or steps, see --lr-schedule-unit)")
    lr_schedule_unit: str = _f("epoch", "unit of --lr-halve-every", choices=("epoch", "step"), aliases=("--lr-unit",))
    betas: tuple[float, float] = _f((0.9, 0.999), "Adam betas")
    lambda_d: float = _f(1e-3, "sparse-depth weight")
    lambda_s: float = _f(0.1, "smoothness weight")
    alpha: float = _f(0.85, "SSIM weight of the photometric error")
    lambda_p: float = _f(1.0, "photometric weight (0: the ablation without the photometric term)")
    photo_full_res: bool = _f(True, "the photometric error of every scale at the full image size (the paper, "
                              "Monodepth2); --no-photo-full-res: each coarse scale's at its own size (Monodepth v1, "
                              "beyond the paper: a third of the photometric work)")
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
    val_every: int = _f(0, "steps between validations; 0: once per epoch")
    time_limit: float | None = _f(None, "seconds of training after which to stop and checkpoint (none: no limit)")
    progress: bool = _f(True, "progress bar", aliases=("--quiet",))
    config_version: int = _f(2, "the conventions this config follows (2: sizes are (H, W)); not a flag", cli=False)

    def validate(self) -> None:
        from .baselines import FILLS

        if self.recipe not in ("paper", "cpu"):
            raise ValueError(f"recipe: expected paper or cpu after resolving auto, got {self.recipe!r}")
        if self.mode not in ("self", "ma2019", "supervised"):
            raise ValueError(f"mode: expected self, ma2019 or supervised, got {self.mode!r}")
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
                        lambda_d=1e-3, offsets=(-1, 1), log_every=10)
"""A short-run recipe for a laptop CPU (minutes, not days) -- beyond the paper, measured in
``benchmarks/real_bench.py`` and ``docs/paper_vs_implementation.md``: a quarter-width ResNet18 at the
stored image size, a 10x larger learning rate halved every 400 steps, and a linear-fill prior that the
network learns to correct -- by at most a factor e inside the convex hull of the sparse points, where
the fill interpolates, and by at most e outside it too, where the fill only extrapolates the nearest point
(``prior``, ``prior_bound``, ``outside_bound``; ``prior_reach = 0``: the bare hull). A wider bound outside,
e^3, let single seeds push dark or textureless regions beyond the sensor to the depth cap (measured in
``benchmarks/README.md``). The untrained
network is the fill, and training improves on it. The paper's recipe (the :class:`TrainConfig` defaults)
stays the one for GPUs."""

RECIPES: dict[str, dict] = {"paper": {}, "cpu": CPU_RECIPE}
"""Recipe name -> the :class:`TrainConfig` values it sets (``paper``: the dataclass defaults)."""


def resolve_recipe(recipe: str, device: str = "auto") -> str:
    """``auto`` -> ``paper`` when the run will use CUDA, else ``cpu``; other names are returned unchanged."""
    if recipe != "auto":
        if recipe not in RECIPES:
            raise ValueError(f"recipe: expected auto, {', '.join(RECIPES)}, got {recipe!r}")
        return recipe
    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    return "paper" if cuda else "cpu"


_TUPLE_KEYS = ("size", "crop", "offsets", "betas", "holdout")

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
    """A :class:`TrainConfig`: the dataclass defaults, then its recipe's values, then a ``.toml`` /
    ``.json`` file, then ``overrides`` (``None`` values ignored), then the fields named in ``clear``
    set to ``None`` (the command line's ``--field none``).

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
    values = {**RECIPES[recipe], **values, "recipe": recipe}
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


# ----------------------------------------------------------------------------- data order


class EpochSampler(torch.utils.data.Sampler):
    """A shuffled order that is a pure function of ``(seed, epoch)``, split between ranks.

    ``start`` skips the first batches of an epoch (exact resume). With ``world > 1`` the order is
    padded to a multiple of ``world`` (as DistributedSampler does) and rank ``r`` takes every
    ``world``-th index.
    """

    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1):
        self.n, self.seed, self.rank, self.world = n, seed, rank, world
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def order(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        idx = torch.randperm(self.n, generator=g).tolist()
        per_rank = math.ceil(self.n / self.world)
        idx += idx[: per_rank * self.world - self.n]
        return idx[self.rank :: self.world]

    def __iter__(self) -> Iterator[int]:
        return iter(self.order()[self.start :])

    def __len__(self) -> int:
        return max(0, math.ceil(self.n / self.world) - self.start)


# ----------------------------------------------------------------------------- helpers


def build_model(cfg: TrainConfig) -> torch.nn.Module:
    from .model import SelfDeco, load_imagenet_weights

    model = SelfDeco(variant=cfg.variant, encoder=cfg.encoder, min_depth=cfg.min_depth, max_depth=cfg.max_depth,
                     width=cfg.width, init_depth=cfg.init_depth, full_res=cfg.full_res, prior=cfg.prior,
                     prior_bound=cfg.prior_bound, outside_bound=cfg.outside_bound,
                     pac_in_encoder=cfg.pac_in_encoder, prior_reach=cfg.prior_reach)
    if cfg.imagenet_weights:
        load_imagenet_weights(model, cfg.imagenet_weights)
    return model


def keep_freed_memory() -> bool:
    """Let glibc's ``malloc`` keep freed memory for reuse (Linux; elsewhere nothing happens).

    A CPU training step allocates and frees hundreds of tensors of a few MiB. By default glibc returns
    such blocks to the system (``mmap`` / trimming) and the next step faults the pages in again, which
    cost the photometric loss about as much time as its arithmetic (``benchmarks/README.md``). This
    serves blocks up to 32 MiB from the heap and never trims it, so the process keeps its peak memory.
    Returns whether the settings took effect. Process-wide; called by :class:`Trainer` on the CPU.
    """
    import ctypes
    import platform

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(libc.mallopt(m_mmap_threshold, 32 * 2**20)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))


def _device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cuda":
        return torch.device(f"cuda:{local_rank}")
    return torch.device(name)


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": torch.from_numpy(np.random.get_state()[1].astype(np.int64)),
            "numpy_pos": int(np.random.get_state()[2]), "python": list(random.getstate()[1])}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy"].numpy().astype(np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(state["python"]), None))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :class:`Trainer` (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a text file, a truncated file, a pickle with foreign classes ...
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise ValueError(f"{path}: not a selfdeco_lite checkpoint (no 'model' entry)")
    return ckpt


def _save_checkpoint(path: Path, payload: dict) -> None:
    with io.atomic_write(path) as tmp:
        torch.save(payload, tmp)


# ----------------------------------------------------------------------------- trainer


@dataclass(frozen=True)
class DistEnv:
    """This process's place in a multi-process run: ``rank`` of ``world_size`` processes, ``local_rank`` on its
    machine (which GPU it uses). :meth:`from_env` reads what ``torchrun`` sets."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    def __post_init__(self) -> None:
        if not (self.world_size >= 1 and 0 <= self.rank < self.world_size and self.local_rank >= 0):
            raise ValueError(f"DistEnv: expected 0 <= rank < world_size and local_rank >= 0, got {self}")

    @classmethod
    def from_env(cls) -> DistEnv:
        """``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` of the environment (torchrun's); a single process without."""
        return cls(int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1")),
                   int(os.environ.get("LOCAL_RANK", "0")))


class Trainer:
    """Runs a :class:`TrainConfig`. ``Trainer(cfg).fit()``; ``resume=True`` continues ``RUN/checkpoint.pt``.

    Args:
        cfg: the configuration (validated here).
        resume: continue from ``cfg.out/checkpoint.pt``.
        seed: the run's seed (default ``cfg.seed``; a value given here is written into the config). The trainer
            seeds the process-wide generators of torch, NumPy and ``random`` with it (the network's initial
            weights come from torch's), and derives the data order and augmentation from it.
        dist_env: rank and world size (default :meth:`DistEnv.from_env`: torchrun's environment, else one process).
    """

    def __init__(self, cfg: TrainConfig, resume: bool = False, *, seed: int | None = None,
                 dist_env: DistEnv | None = None):
        if seed is not None:
            cfg = dataclasses.replace(cfg, seed=int(seed))
        cfg.validate()
        self.cfg = cfg
        self.out = Path(cfg.out)
        env = DistEnv.from_env() if dist_env is None else dist_env
        self.world, self.rank = env.world_size, env.rank
        self.device = _device(cfg.device, env.local_rank)
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        if self.device.type == "cpu":
            keep_freed_memory()
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)

        pose = "gt" if cfg.pose == "gt" else "pnp"
        augment = AugmentConfig(holdout=cfg.holdout) if cfg.augment else None
        self.dataset = SequenceDataset(cfg.data, offsets=cfg.offsets, size=cfg.size, crop=cfg.crop, pose=pose,
                                       pnp_method=cfg.pnp_method, augment=augment,
                                       with_gt=cfg.mode == "supervised", seed=cfg.seed, prior=cfg.prior,
                                       prior_reach=cfg.prior_reach, cache_mb=cfg.cache_mb)
        self.val_dataset = None
        if cfg.val_data:
            self.val_dataset = SequenceDataset(cfg.val_data, offsets=cfg.offsets, size=cfg.size,
                                               pose="gt" if pose == "gt" else _no_pose, augment=None, with_gt=True,
                                               seed=cfg.seed, prior=cfg.prior, prior_reach=cfg.prior_reach,
                                               cache_mb=cfg.cache_mb)
        self.sampler = EpochSampler(len(self.dataset), cfg.seed, self.rank, self.world)
        # (min, max) measured-pixel fraction of the training inputs, stored in checkpoints (see ModelPredictor)
        self.density: tuple[float, float] | None = None
        self._check_depth_range()
        if len(self.sampler) < cfg.batch_size:
            raise ValueError(f"batch_size: {cfg.batch_size} is more than the {len(self.sampler)} training samples "
                             f"per process (frames with all sources {cfg.offsets}); lower --batch-size or add data")
        self.steps_per_epoch = max(1, len(self.sampler) // cfg.batch_size)
        self.total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * self.steps_per_epoch

        self.model = build_model(cfg).to(self.device)
        self.net = self.model
        if self.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        # foreach: one multi-tensor update instead of a loop over the parameters (the same numbers, faster on CPU)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, betas=cfg.betas, foreach=True)
        halve = cfg.lr_halve_every * (self.steps_per_epoch if cfg.lr_schedule_unit == "epoch" else 1)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: 0.5 ** (step // max(1, halve)))
        self.step = self.epoch = self.batch_in_epoch = 0
        self.history: list[dict] = []
        if resume:
            self._resume()
        elif self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            with io.atomic_write(self.out / "config.json") as tmp:
                tmp.write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def _sparse_stats(self, n: int = 48) -> tuple[tuple[float, float], float]:
        """((min, max) fraction of pixels with a measurement, fraction of measurements beyond ``max_depth``)
        over (up to) ``n`` training samples spread over the data."""
        idx = np.linspace(0, len(self.dataset) - 1, min(n, len(self.dataset))).round().astype(int)
        sparse = [self.dataset.sequences[k].frame(t).sparse for k, t in (self.dataset.items[int(i)] for i in idx)]
        density = [float((s > 0).mean()) for s in sparse]
        values = np.concatenate([s[s > 0] for s in sparse]) if any((s > 0).any() for s in sparse) else np.zeros(1)
        return (min(density), max(density)), float((values > self.cfg.max_depth).mean())

    def _check_depth_range(self) -> None:
        density, beyond = self._sparse_stats()
        self.density = density
        if beyond > 0.01:
            raise ValueError(f"max_depth: {beyond:.1%} of the sparse depths of the training data are beyond "
                             f"max_depth = {self.cfg.max_depth:g} m, where the network's output saturates; use "
                             "--max-depth 90 (and --min-depth 1) for KITTI-like outdoor data, about 10 m indoors")

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "density": self.density,
                "scheduler": self.scheduler.state_dict(), "step": self.step, "epoch": self.epoch,
                "batch_in_epoch": self.batch_in_epoch, "rng": _rng_state(),
                "config": json.dumps(dataclasses.asdict(self.cfg)), "format": "selfdeco_lite/1"}

    def save(self) -> None:
        if self.rank == 0:
            _save_checkpoint(self.checkpoint_path, self.state())
        if self.world > 1:
            dist.barrier()

    def _resume(self) -> None:
        ckpt = load_checkpoint(self.checkpoint_path, map_location=self.device)
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.step, self.epoch, self.batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
        self.density = ckpt.get("density")
        _set_rng_state(ckpt["rng"])

    # ------------------------------------------------------------------ one step
    def loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Forward + the mode's loss for one batch (already on the device)."""
        from .losses import total_loss

        out = self.net(batch["rgb_aug"], batch["sparse"], batch.get("prior"))
        cfg = self.cfg
        if cfg.mode == "supervised":
            gt = batch["gt"]
            m = gt > 0
            loss = (out["depth"] - gt).abs()[m].mean() if bool(m.any()) else out["depth"].sum() * 0
            return loss, {"loss": loss.detach(), "supervised_l1": loss.detach()}
        sources = list(batch["sources"].unbind(1))
        poses = list(batch["T_s_t"].unbind(1))
        ma = cfg.mode == "ma2019"
        return total_loss(batch["rgb"], sources, poses, batch["pose_valid"], batch["K"],
                          batch.get("sparse_all", batch["sparse"]), out["inv_depth"], lambda_d=cfg.lambda_d,
                          lambda_s=cfg.lambda_s, alpha=0.0 if ma else cfg.alpha, lambda_p=cfg.lambda_p,
                          automask=not ma, min_reproj=not ma,
                          depth_reduction=cfg.depth_reduction, automask_tol=cfg.automask_tol,
                          photo_full_res=cfg.photo_full_res)

    def train_step(self, batch: dict) -> dict:
        """One optimiser step; raises :class:`NonFiniteLossError` before touching parameters or optimiser.

        (The forward pass in train mode has already updated BatchNorm running statistics in memory by
        then; the checkpoint on disk is the last good state, and training stops.)
        """
        self.net.train()
        batch = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        loss, parts = self.loss(batch)
        if not torch.isfinite(loss):
            raise NonFiniteLossError(
                f"non-finite loss {loss.item()} at step {self.step} (parts: "
                + ", ".join(f"{k}={float(v):.4g}" for k, v in parts.items())
                + f"); the last good checkpoint {self.checkpoint_path} is intact. "
                  "Lower the learning rate or check the data.")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        return {k: float(v) for k, v in parts.items()}

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> dict:
        """Mean per-image depth metrics on ``val_data`` (metres)."""
        from .metrics import aggregate_metrics, depth_metrics

        self.net.eval()
        per_image = []
        for i in range(len(self.val_dataset)):
            item = self.val_dataset[i]
            prior = item["prior"][None].to(self.device) if "prior" in item else None
            pred = self.model(item["rgb"][None].to(self.device), item["sparse"][None].to(self.device), prior)["depth"]
            per_image.append(depth_metrics(pred[0, 0].cpu(), item["gt"][0], min_depth=self.cfg.min_depth,
                                           max_depth=self.cfg.max_depth))
        return aggregate_metrics(per_image)

    # ------------------------------------------------------------------ loop
    def _loader(self) -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(self.dataset, batch_size=self.cfg.batch_size, sampler=self.sampler,
                                           num_workers=self.cfg.num_workers, collate_fn=collate, drop_last=True)

    def fit(self) -> dict:
        """Train until ``total_steps``; returns the last logged values."""
        cfg = self.cfg
        show = progress_enabled(cfg.progress) and self.rank == 0
        bar = None
        if show:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True)
        last: dict = {}
        t_last, n_img = time.perf_counter(), 0
        t_start = t_last
        try:
            while self.step < self.total_steps:
                self.dataset.set_epoch(self.epoch)
                self.sampler.set_epoch(self.epoch, self.batch_in_epoch * cfg.batch_size)
                for batch in self._loader():
                    parts = self.train_step(batch)
                    self.batch_in_epoch += 1
                    n_img += cfg.batch_size * self.world
                    if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                        dt = time.perf_counter() - t_last
                        last = {"step": self.step, "epoch": self.epoch, "lr": self.scheduler.get_last_lr()[0],
                                **parts, "images_per_s": n_img / max(dt, 1e-9)}
                        t_last, n_img = time.perf_counter(), 0
                        self._log("log.csv", last)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{parts['loss']:.4f}", refresh=False)
                    if cfg.val_every and self.step % cfg.val_every == 0:
                        self._validate_and_log()
                    if self.step % cfg.checkpoint_every == 0:
                        self.save()
                    end_of_epoch = self.batch_in_epoch >= self.steps_per_epoch
                    if (self.step >= self.total_steps and not end_of_epoch) or self._out_of_time(t_start):
                        break
                else:
                    self.epoch += 1
                    self.batch_in_epoch = 0
                    if not cfg.val_every:
                        self._validate_and_log(epoch=self.epoch - 1)
                    if self.step < self.total_steps and not self._out_of_time(t_start):
                        continue
                break
        finally:
            if bar is not None:
                bar.close()
        self.save()
        if self.rank == 0:
            self._plot()
        return last

    def _out_of_time(self, t_start: float) -> bool:
        """Whether the time limit is reached -- decided on rank 0 and shared, so all ranks stop together."""
        if self.cfg.time_limit is None:
            return False
        flag = torch.tensor([float(time.perf_counter() - t_start >= self.cfg.time_limit)], device=self.device)
        if self.world > 1:
            dist.broadcast(flag, src=0)
        return bool(flag.item())

    def _validate_and_log(self, epoch: int | None = None) -> None:
        """Validation metrics to ``val.csv``; ``epoch`` is the (0-based) epoch just finished."""
        if self.val_dataset is None or self.rank != 0:
            return
        metrics = self.validate()
        self._log("val.csv", {"step": self.step, "epoch": self.epoch if epoch is None else epoch, **metrics})

    def _log(self, name: str, row: dict) -> None:
        if self.rank != 0:
            return
        path = self.out / name
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)

    def _plot(self) -> None:
        from .viz import save_figure, training_curves

        if (self.out / "log.csv").exists():
            save_figure(training_curves(self.out / "log.csv", self.out / "val.csv"), self.out / "curves.png")


def _no_pose(seq: io.SequenceFolder, offsets) -> tuple[np.ndarray, np.ndarray]:
    """Validation needs no poses: all flagged invalid."""
    n = len(seq)
    return np.tile(np.eye(4), (n, len(offsets), 1, 1)), np.zeros((n, len(offsets)), dtype=bool)


def train(cfg: TrainConfig, resume: bool = False) -> dict:
    """Train (and clean up the process group under torchrun)."""
    try:
        return Trainer(cfg, resume=resume).fit()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
