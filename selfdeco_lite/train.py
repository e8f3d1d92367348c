"""Training: the paper's recipe, exact resume, non-finite stop, CSV logs, DistributedDataParallel.

The recipe (Sec. IV-B): Adam with betas (0.9, 0.999), learning rate 1e-4 halved every 10 epochs, 30
epochs, batch 16, the total loss of :func:`selfdeco_lite.losses.total_loss` (lambda_d = 0.001,
lambda_s = 0.1, alpha = 0.85). Everything is a field of :class:`TrainConfig`, set from a TOML/JSON file
and/or command-line flags.

Modes:

* ``self`` -- SelfDeco's self-supervised objective (the default);
* ``l1-photo`` -- SelfDeco's objective with a plain L1 photometric term averaged over the sources (no SSIM,
  no min-reprojection, no auto-mask), plus its sparse-depth and smoothness terms: what the photometric
  refinements of Monodepth2 buy;
* ``ma2019`` -- Ma et al. 2019's objective as their code trains it (:func:`selfdeco_lite.ma2019.ma2019_loss`:
  squared-error depth term, photometric term where there is no sparse depth, second-order smoothness, weights
  1 / 0.1 / 0.1) on one source drawn at random per sample among ``t-3 .. t+3``, with their early-fusion
  network (``variant="ma2019"``); :func:`load_config` fills every field the mode sets
  (:data:`selfdeco_lite.config.MA2019_MODE`) that is not set explicitly;
* ``supervised`` -- L1 to ``gt/`` where it is valid (a supervised baseline; the only mode that reads gt).

Checkpoints (``RUN/checkpoint.pt``, written atomically) hold the model, optimiser, scheduler, step,
epoch, position in the epoch, RNG states and the config, and **resume exactly**: the data order is a
function of ``(seed, epoch)`` and the augmentation of ``(seed, epoch, index)``, so N steps + resume +
N steps gives the same weights as 2N steps. A non-finite loss stops training with
:class:`NonFiniteLossError` and leaves the last good checkpoint untouched.

Faults lose nothing: the checkpoint before the newest is kept as ``RUN/checkpoint.prev.pt`` and ``resume``
falls back to it (one warning line) when ``checkpoint.pt`` cannot be read; a full disk is a one-line
:class:`CheckpointError` (MB needed and free, the last good checkpoint); Ctrl-C or SIGTERM pauses the run
after its current step with a checkpoint (:meth:`Trainer.fit`); damaged frames are named before training
starts and frames without any sparse point are left out as targets (:meth:`Trainer` and
:meth:`selfdeco_lite.data.SequenceDataset.check_frames`).

Multi-GPU / multi-process: run the same command under ``torchrun --nproc_per_node=K``; the trainer
joins the process group (nccl on CUDA, gloo on CPU), wraps the model in DistributedDataParallel,
splits each epoch's shuffled order between ranks, and logs / checkpoints on rank 0 only.

A trained checkpoint is used through :mod:`selfdeco_lite.predict`. Notebook: 07_training.
"""

from __future__ import annotations

import csv
import dataclasses
import errno
import json
import math
import os
import random
import shutil
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from . import io
from .config import _TUPLE_KEYS as _TUPLE_KEYS  # predict.py reads it from here
from .config import (  # defined in config (torch-free, for the CLI); train.TrainConfig etc. are the same objects
    CONFIG_VERSION,
    CPU_RECIPE,
    MA2019_VARIANTS,
    RECIPES,
    TrainConfig,
    check_config_version,
    load_config,
    resolve_recipe,
)
from .data import AugmentConfig, FrameCheck, SequenceDataset, _read_image, collate
from .utils import progress_enabled

__all__ = ["CPU_RECIPE", "RECIPES", "resolve_recipe", "TrainConfig", "CONFIG_VERSION", "check_config_version",
           "load_config", "DistEnv", "Trainer", "NonFiniteLossError", "CheckpointError", "TrainingAborted",
           "EpochSampler", "train", "CANDIDATES", "candidate_configs", "input_blind_top", "load_checkpoint",
           "previous_checkpoint_path", "kept_weights", "build_model", "SPARSE_TERM_WARN", "SparseTermWarning"]


_RUN_OUTPUTS = ("log.csv", "val.csv", "select.csv", "curves.png", "best.pt")
"""What a run writes into ``RUN`` besides its checkpoints and config: removed when a fresh run starts there."""


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf; the last good checkpoint is left as it was."""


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


SPARSE_TERM_WARN = 5.0
"""``lambda_d * N`` (summed sparse-depth term against the photometric term's 1) from which :class:`Trainer` warns."""


class SparseTermWarning(UserWarning):
    """The summed sparse-depth term outweighs the photometric term by :data:`SPARSE_TERM_WARN` or more."""


def build_model(cfg: TrainConfig, say: Callable[[str], object] | None = None) -> torch.nn.Module:
    """The network of ``cfg`` (:class:`selfdeco_lite.model.SelfDeco`, or for ``variant`` ``ma2019`` /
    ``ma2019-rgbd`` :class:`selfdeco_lite.ma2019.EarlyFusionNet`); its RGB encoder (the ResNet stages) starts from
    ``cfg.imagenet_weights`` (:func:`selfdeco_lite.datasets.imagenet.resolve_imagenet_weights`: ``auto``, a file or
    none), and ``say`` (e.g. ``print``) gets one line saying which start it took, whenever ImageNet weights were
    asked for."""
    from .datasets.imagenet import resolve_imagenet_weights
    from .model import SelfDeco, load_imagenet_weights

    if cfg.variant in MA2019_VARIANTS:
        from .ma2019 import EarlyFusionNet

        net = EarlyFusionNet(image="rgb" if cfg.variant == "ma2019-rgbd" else "gray", encoder=cfg.encoder,
                             width=cfg.width, min_depth=cfg.min_depth)
        path, note = resolve_imagenet_weights(cfg.imagenet_weights, cfg.encoder, cfg.width)
        if path is not None:
            net.load_imagenet_weights(path)
        if say is not None and cfg.imagenet_weights is not None:
            say(note)
        return net
    model = SelfDeco(variant=cfg.variant, encoder=cfg.encoder, min_depth=cfg.min_depth, max_depth=cfg.max_depth,
                     width=cfg.width, init_depth=cfg.init_depth, full_res=cfg.full_res, prior=cfg.prior,
                     prior_bound=cfg.prior_bound, outside_bound=cfg.outside_bound,
                     pac_in_encoder=cfg.pac_in_encoder, prior_reach=cfg.prior_reach)
    path, note = resolve_imagenet_weights(cfg.imagenet_weights, cfg.encoder, cfg.width)
    if path is not None:
        load_imagenet_weights(model, path)
    if say is not None and cfg.imagenet_weights is not None:
        say(note)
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


def previous_checkpoint_path(path: str | Path) -> Path:
    """Where the checkpoint before ``path`` is kept: ``RUN/checkpoint.pt`` -> ``RUN/checkpoint.prev.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def kept_weights(run: str | Path) -> Path:
    """The checkpoint a finished run predicts with: ``RUN/best.pt`` when it chose its weights (``select_frames``),
    else ``RUN/checkpoint.pt`` (its last step; their moving average with ``ema_decay``)."""
    run = Path(run)
    best = run / "best.pt"
    return best if best.is_file() else run / "checkpoint.pt"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :class:`Trainer` (``weights_only=True``).

    Raises ``FileNotFoundError`` or a ``ValueError`` naming the file (a truncated or foreign file), which also
    names the previous checkpoint (:func:`previous_checkpoint_path`) when there is one beside it.
    """
    try:
        return _read_checkpoint(Path(path), map_location)
    except ValueError as e:
        prev = previous_checkpoint_path(path)
        if not prev.is_file():
            raise
        raise ValueError(f"{e}; the previous checkpoint {prev} is beside it") from None


def _read_checkpoint(path: Path, map_location: str | torch.device) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a text file, a truncated file, a pickle with foreign classes ...
        reason = str(e).splitlines()[0] if str(e) else ""
        reason = reason.split(". ")[0] if len(reason) > 100 else reason  # torch adds advice after the first sentence
        raise ValueError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {reason})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise ValueError(f"{path}: not a selfdeco_lite checkpoint (no 'model' entry)")
    return ckpt


class CheckpointError(OSError):
    """A checkpoint could not be written (a full disk, no permission); the last good one is left as it was.

    The message is one line: the folder, what was needed and what is free, and the last good checkpoint.
    """


def _serialise(payload: dict) -> memoryview:
    """``torch.save`` into memory: the size is known before the disk is touched, and a full disk is then a
    plain ``OSError`` of the write (``torch.save`` to a file reports it as a ``RuntimeError`` of its zip writer)."""
    buf = BytesIO()
    torch.save(payload, buf)
    return buf.getbuffer()


def _keep_as_previous(path: Path, prev: Path) -> None:
    """Make ``prev`` a second name of the complete checkpoint at ``path`` (a hard link, replaced atomically), so
    that ``path`` itself is never missing; where the file system has no hard links, ``path`` is renamed to
    ``prev`` (then, until the new checkpoint is renamed into place, ``prev`` is the complete one)."""
    link = prev.with_name(f".{prev.stem}.tmp-link{prev.suffix}")
    link.unlink(missing_ok=True)
    try:
        os.link(path, link)
        os.replace(link, prev)
    except OSError:
        link.unlink(missing_ok=True)
        os.replace(path, prev)


def _write_failure(path: Path, n_bytes: int, err: OSError, last_good: str) -> str:
    """The one-line message of a checkpoint that could not be written."""
    need = n_bytes / 2**20
    if err.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
        free = shutil.disk_usage(path.parent).free / 2**20
        return (f"no space left in {path.parent} for the checkpoint: {need:.1f} MB needed, {free:.1f} MB free; "
                f"{last_good}")
    return f"could not write the checkpoint {path} ({err.strerror or err}); {last_good}"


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

    Before training, every file of the training (and validation) data is read once
    (:meth:`selfdeco_lite.data.SequenceDataset.check_frames`, :attr:`frame_check`): a damaged file stops the
    run here, naming it (``cfg.skip_bad_frames``: its frames are left out and listed instead), and frames
    without any sparse point are left out as targets and counted in one line on stderr.
    """

    resume_hint = "`Trainer(cfg, resume=True).fit()`"
    """How to continue after an interrupt, in the line :meth:`fit` prints (the command line says ``--resume``)."""
    pause_on_interrupt = True
    """Whether :meth:`fit` turns the first SIGINT / SIGTERM into a pause (``False``: Python's default, an
    immediate ``KeyboardInterrupt`` -- for a caller that goes on with the trained model after ``fit``)."""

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
        augment = (AugmentConfig(holdout=cfg.holdout, holdout_top=cfg.holdout_top, holdout_top_p=cfg.holdout_top_p,
                                 holdout_supervised=cfg.holdout_supervised)
                   if cfg.augment else None)
        self.dataset = SequenceDataset(cfg.data, offsets=cfg.offsets, size=cfg.size, crop=cfg.crop, pose=pose,
                                       pnp_method=cfg.pnp_method, augment=augment,
                                       with_gt=cfg.mode == "supervised", seed=cfg.seed, prior=cfg.prior,
                                       prior_reach=cfg.prior_reach, cache_mb=cfg.cache_mb,
                                       fresh_points=cfg.fresh_points, one_source=cfg.mode == "ma2019")
        self.select_dataset = self._split_selection(pose) if cfg.select_frames > 0 else None
        self.val_dataset = None
        if cfg.val_data:
            self.val_dataset = SequenceDataset(cfg.val_data, offsets=cfg.offsets, size=cfg.size,
                                               pose="gt" if pose == "gt" else _no_pose, augment=None, with_gt=True,
                                               seed=cfg.seed, prior=cfg.prior, prior_reach=cfg.prior_reach,
                                               cache_mb=cfg.cache_mb, one_source=cfg.mode == "ma2019")
        self.frame_check = self._check_frames(self.dataset, "training")
        if self.val_dataset is not None:
            self._check_frames(self.val_dataset, "validation")
        self.sampler = EpochSampler(len(self.dataset), cfg.seed, self.rank, self.world)
        # (min, max) measured-pixel fraction of the training inputs, stored in checkpoints (see ModelPredictor)
        self.density: tuple[float, float] | None = None
        self._check_depth_range()
        if len(self.sampler) < cfg.batch_size:
            which = "a source among" if self.dataset.one_source else "all sources"
            raise ValueError(f"batch_size: {cfg.batch_size} is more than the {len(self.sampler)} training samples "
                             f"per process (frames with {which} {cfg.offsets}); lower --batch-size or add data")
        self.steps_per_epoch = max(1, len(self.sampler) // cfg.batch_size)
        self.total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * self.steps_per_epoch

        self.model = build_model(cfg, say=print if self.rank == 0 and not resume else None).to(self.device)
        self.net = self.model
        # ema_decay: the averaged copy (built at the first step, from its weights)
        self.ema_model: torch.nn.Module | None = None
        if self.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        # foreach: one multi-tensor update instead of a loop over the parameters (the same numbers, faster on CPU)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr, betas=cfg.betas, foreach=True)
        halve = cfg.lr_halve_every * (self.steps_per_epoch if cfg.lr_schedule_unit == "epoch" else 1)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: 0.5 ** (step // max(1, halve)))
        self.step = self.epoch = self.batch_in_epoch = 0
        self.history: list[dict] = []
        self.interrupted: str | None = None  # the signal that stopped the last fit(), if one did
        self._last_good: tuple[Path, int] | None = None  # (file, step) of this run's newest complete checkpoint
        self._at_path: tuple[int, int, int] | None = None  # (step, epoch, batch) of this run's checkpoint.pt
        # --select-frames: the score and step of the kept weights (RUN/best.pt), the lowest score so far (its step
        # and per-sample scores, for select_tolerance), the last step scored
        self.select: dict | None = ({"best_score": math.inf, "best_step": None, "lowest_score": math.inf,
                                     "lowest_step": None, "lowest_scores": None, "scored_step": None}
                                    if self.select_dataset is not None else None)
        if resume:
            self._resume()
        elif self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            for name in _RUN_OUTPUTS:  # a fresh run starts empty
                (self.out / name).unlink(missing_ok=True)
            with io.atomic_write(self.out / "config.json") as tmp:
                tmp.write_text(json.dumps(dataclasses.asdict(cfg), indent=2))

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    def _notice(self, message: str) -> None:
        """One line on stderr (rank 0 only): what the run did that its log does not show."""
        if self.rank == 0:
            print(message, file=sys.stderr, flush=True)

    def _check_frames(self, dataset: SequenceDataset, what: str) -> FrameCheck:
        """:meth:`SequenceDataset.check_frames` with the config's ``skip_bad_frames``, its findings in one line each."""
        report = dataset.check_frames(skip_damaged=self.cfg.skip_bad_frames, keep_decoded=self.cfg.num_workers == 0,
                                      progress=self.cfg.progress and self.rank == 0)
        if report.damaged:
            self._notice(f"left out {report.left_out_damaged} {what} sample(s) of {len(report.damaged)} damaged "
                         f"file(s) (--skip-bad-frames): {report.damaged_line()}")
        if report.no_points:
            self._notice(report.no_points_line(what))
        return report

    def _sparse_stats(self, n: int = 48) -> tuple[tuple[float, float], float]:
        """((min, max) fraction of pixels with a measurement, fraction of measurements beyond ``max_depth``)
        over (up to) ``n`` training samples spread over the data (their stored sparse maps)."""
        idx = np.linspace(0, len(self.dataset) - 1, min(n, len(self.dataset))).round().astype(int)
        sparse = [_read_image(self.dataset.sequences[k], t, "sparse")
                  for k, t in (self.dataset.items[int(i)] for i in idx)]
        density = [float((s > 0).mean()) for s in sparse]
        values = np.concatenate([s[s > 0] for s in sparse]) if any((s > 0).any() for s in sparse) else np.zeros(1)
        self._mean_density = float(np.mean(density))
        return (min(density), max(density)), float((values > self.cfg.max_depth).mean())

    def _check_depth_range(self) -> None:
        density, beyond = self._sparse_stats()
        self.density = density
        if beyond > 0.01:
            raise ValueError(f"max_depth: {beyond:.1%} of the sparse depths of the training data are beyond "
                             f"max_depth = {self.cfg.max_depth:g} m, where the network's output saturates; use "
                             "--max-depth 90 (and --min-depth 1) for KITTI-like outdoor data, about 10 m indoors")
        self._check_sparse_weight()

    def sparse_term_weight(self) -> tuple[float, float]:
        """``(N, lambda_d * N)``: the mean number of measured pixels per training image (at the training size)
        and the weight the summed sparse-depth term (the paper's Eq. 3, ``depth_reduction = "sum"``) then has
        against the photometric term's mean (weight 1): per unit depth error, ``lambda_d`` for each of ``N``
        pixels. The paper's NYUv2 setting, 500 points: 0.5."""
        cfg = self.cfg
        h, w = cfg.crop or cfg.size or self.dataset.sequences[0].image_size
        n = self._mean_density * h * w
        return n, cfg.lambda_d * n if cfg.depth_reduction == "sum" else cfg.lambda_d

    def _check_sparse_weight(self) -> None:
        """One warning when the summed sparse-depth term outweighs the photometric one :data:`SPARSE_TERM_WARN`
        times or more (KITTI's ~20k points per image: about 20)."""
        if self.cfg.mode == "supervised" or self.cfg.lambda_d == 0 or self.cfg.depth_reduction != "sum":
            return
        n, weight = self.sparse_term_weight()
        if weight >= SPARSE_TERM_WARN and self.rank == 0:
            warnings.warn(f"the sparse-depth term sums over ~{n:.0f} measured pixels per image: lambda_d x N = "
                          f"{weight:.1f} against the photometric term's 1 (the paper's NYUv2 setting, 500 points: "
                          "0.5), so it dominates the loss; consider --depth-reduction mean or a smaller --lambda-d",
                          SparseTermWarning, stacklevel=3)

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "density": self.density,
                "scheduler": self.scheduler.state_dict(), "step": self.step, "epoch": self.epoch,
                "batch_in_epoch": self.batch_in_epoch, "rng": _rng_state(),
                "config": json.dumps(dataclasses.asdict(self.cfg)), "format": "selfdeco_lite/1",
                **({"select": dict(self.select)} if self.select is not None else {}),
                **({"ema": self.ema_model.state_dict()} if self.ema_model is not None else {})}

    def save(self) -> None:
        """Write ``RUN/checkpoint.pt`` (rank 0) and keep the one before it as ``RUN/checkpoint.prev.pt``.

        The checkpoint is serialised in memory, written to a temporary file in ``RUN``, fsynced and renamed onto
        ``checkpoint.pt``; the one it replaces, if this run wrote or resumed it at an earlier step, is kept as
        ``checkpoint.prev.pt`` (a hard link made before the rename), so at every instant a complete checkpoint
        exists under one of the two names (a new run in an old run's folder drops that run's previous one). A
        failure (a full disk) raises :class:`CheckpointError` with one line -- the folder, the MB needed and free,
        the last good checkpoint -- and leaves no temporary file. Saving the state already on disk does nothing.
        """
        if self.rank == 0:
            self._write_checkpoint()
        if self.world > 1:
            dist.barrier()

    def _write_checkpoint(self) -> None:
        key = (self.step, self.epoch, self.batch_in_epoch)
        if self._at_path == key:
            return
        data = _serialise(self.state())
        path, prev = self.checkpoint_path, previous_checkpoint_path(self.checkpoint_path)
        try:
            with io.atomic_write(path) as tmp:
                tmp.write_bytes(data)
                if self._at_path is not None and self._at_path[0] != self.step:  # this run's, an earlier step
                    _keep_as_previous(path, prev)
                elif self._last_good is None:  # a new run replaces an earlier run's checkpoint, and its previous one
                    prev.unlink(missing_ok=True)
        except OSError as e:
            raise CheckpointError(_write_failure(path, len(data), e, self._last_good_text())) from None
        self._at_path, self._last_good = key, (path, self.step)

    def _last_good_text(self) -> str:
        if self._last_good is None:
            return "no checkpoint of this run has been written yet"
        path, step = self._last_good
        return f"the last good checkpoint is {path} (step {step})"

    def _load_for_resume(self) -> dict:
        """``checkpoint.pt``, or ``checkpoint.prev.pt`` (with a warning) when the first cannot be read."""
        path, prev = self.checkpoint_path, previous_checkpoint_path(self.checkpoint_path)
        try:
            ckpt = _read_checkpoint(path, self.device)
        except (FileNotFoundError, ValueError) as e:
            if not prev.is_file():
                raise
            first = e
        else:
            self._at_path, self._last_good = (ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]), (path, ckpt["step"])
            return ckpt
        try:
            ckpt = _read_checkpoint(prev, self.device)
        except (FileNotFoundError, ValueError) as e:
            raise ValueError(f"cannot resume: {first}; and {e}") from None
        self._last_good = (prev, ckpt["step"])  # checkpoint.pt is damaged: the next save replaces it, prev stays
        self._notice(f"warning: {first}; resuming from the previous checkpoint {prev} (step {ckpt['step']})")
        return ckpt

    def _resume(self) -> None:
        ckpt = self._load_for_resume()
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.step, self.epoch, self.batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
        self.density = ckpt.get("density")
        if self.select is not None and "select" in ckpt:
            self.select = dict(ckpt["select"])
        if self.cfg.ema_decay is not None and "ema" in ckpt:
            self.ema_model = self._new_ema()
            self.ema_model.load_state_dict(ckpt["ema"])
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
        sparse = batch.get("sparse_all", batch["sparse"])
        if cfg.mode == "ma2019":  # one source per sample (SequenceDataset(one_source=True))
            from .ma2019 import ma2019_loss

            return ma2019_loss(batch["rgb"], batch["sources"][:, 0], batch["T_s_t"][:, 0], batch["pose_valid"][:, 0],
                               batch["K"], sparse, out["depth"], lambda_d=cfg.lambda_d, lambda_p=cfg.lambda_p,
                               lambda_s=cfg.lambda_s, depth_reduction=cfg.depth_reduction)
        sources = list(batch["sources"].unbind(1))
        poses = list(batch["T_s_t"].unbind(1))
        l1 = cfg.mode == "l1-photo"
        return total_loss(batch["rgb"], sources, poses, batch["pose_valid"], batch["K"],
                          sparse, out["inv_depth"][:cfg.loss_scales], lambda_d=cfg.lambda_d,
                          lambda_s=cfg.lambda_s, alpha=0.0 if l1 else cfg.alpha, lambda_p=cfg.lambda_p,
                          automask=cfg.automask and not l1, min_reproj=cfg.min_reproj and not l1,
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
        if self.cfg.ema_decay is not None:
            self._update_ema()
        return {k: float(v) for k, v in parts.items()}

    def _new_ema(self) -> torch.nn.Module:
        import copy

        ema = copy.deepcopy(self.model).eval()
        for p in ema.parameters():
            p.requires_grad_(False)
        return ema

    @torch.no_grad()
    def _update_ema(self) -> None:
        """``a <- d a + (1 - d) w`` for every floating-point entry of the state (weights and BatchNorm statistics),
        a copy for the others (BatchNorm's step counters); the first call starts ``a`` at the current weights."""
        if self.ema_model is None:
            self.ema_model = self._new_ema()
            return
        d = self.cfg.ema_decay
        for a, w in zip(self.ema_model.state_dict().values(), self.model.state_dict().values()):
            if a.is_floating_point():
                a.mul_(d).add_(w, alpha=1 - d)
            else:
                a.copy_(w)

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> dict:
        """Mean per-image depth metrics on ``val_data`` (metres), of the weights that predict from the checkpoint
        (the moving average with ``ema_decay``)."""
        from .metrics import aggregate_metrics, depth_metrics

        per_image = [depth_metrics(pred[0, 0].cpu(), item["gt"][0], min_depth=self.cfg.min_depth,
                                   max_depth=self.cfg.max_depth) for item, pred in self._predict(self.val_dataset)]
        return aggregate_metrics(per_image)

    def _predict(self, dataset: SequenceDataset) -> Iterator[tuple[dict, torch.Tensor]]:
        """``(item, (1, 1, H, W) depth)`` for every item of ``dataset``: the network in eval mode, with the weights
        that predict from the checkpoint (the moving average with ``ema_decay``). Call it without gradients."""
        net = self.ema_model if self.ema_model is not None else self.model
        self.net.eval()
        for i in range(len(dataset)):
            item = dataset[i]
            prior = item["prior"][None].to(self.device) if "prior" in item else None
            yield item, net(item["rgb"][None].to(self.device), item["sparse"][None].to(self.device), prior)["depth"]

    # ------------------------------------------------------------------ loop
    def _loader(self) -> torch.utils.data.DataLoader:
        workers = self.cfg.num_workers
        return torch.utils.data.DataLoader(self.dataset, batch_size=self.cfg.batch_size, sampler=self.sampler,
                                           num_workers=workers, collate_fn=collate, drop_last=True,
                                           worker_init_fn=_workers_ignore_interrupts if workers else None)

    def fit(self) -> dict:
        """Train until ``total_steps``, ``time_limit`` or an interrupt; returns the last logged values and
        ``"interrupted"``: whether a signal stopped the run (:attr:`interrupted` names it, else ``None``).

        An interrupt pauses the run: the first SIGINT (Ctrl-C, a Jupyter kernel interrupt) or SIGTERM lets the
        current step finish, writes the checkpoint, prints one line on stderr (``stopped at step N ...;
        `Trainer(cfg, resume=True).fit()` continues``, :attr:`resume_hint`) and returns; resuming then reaches
        exactly the weights of an uninterrupted run. A second one aborts at once with :class:`TrainingAborted`
        (a ``KeyboardInterrupt`` naming the last good checkpoint, which is intact on disk). The handlers are
        installed for the duration of ``fit`` in the main thread only (elsewhere nothing changes) and the
        previous ones are restored afterwards. Under torchrun all ranks stop after the same step.
        """
        with _PauseOnSignal(self.pause_on_interrupt) as pause:
            try:
                last, reason = self._train_loop(pause)
                self._select()
                self.save()
            except KeyboardInterrupt:
                how = "a second interrupt" if pause.received else "an interrupt"
                raise TrainingAborted(f"aborted at step {self.step} by {how}; {self._last_good_text()}") from None
        self.interrupted = reason if reason in _PauseOnSignal.SIGNALS else None
        if self.interrupted:
            self._notice(f"stopped at step {self.step} ({self.interrupted}); checkpoint {self.checkpoint_path}; "
                         f"{self.resume_hint} continues")
        elif self.rank == 0:
            self._plot()
        if self.select is not None and self.select["best_step"] is not None:
            sel = self.select
            lowest = sel["lowest_step"]
            within = ("" if lowest == sel["best_step"] else
                      f"; within {self.cfg.select_tolerance:g} standard "
                      f"error{'' if self.cfg.select_tolerance == 1 else 's'} of the lowest, "
                      f"{sel['lowest_score']:.5f} at step {lowest}")
            self._notice(f"best weights by the photometric error on the selection frames: step "
                         f"{sel['best_step']} of {self.step} (score {sel['best_score']:.5f}{within}), "
                         f"{self.best_path}")
        return {**last, "interrupted": self.interrupted is not None}

    def _train_loop(self, pause: _PauseOnSignal) -> tuple[dict, str | None]:
        """The epochs and steps of :meth:`fit`: (the last logged values, why it stopped early or ``None``)."""
        cfg = self.cfg
        show = progress_enabled(cfg.progress) and self.rank == 0
        bar = None
        if show:
            from tqdm import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True)
        last: dict = {}
        reason = None
        t_last, n_img = time.perf_counter(), 0
        t_start = t_last
        if self.step == 0:
            self._select()  # the untrained weights are a candidate too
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
                    if self.select is not None and self.step % cfg.select_every == 0:
                        self._select()
                    if self.step % cfg.checkpoint_every == 0:
                        self.save()
                    end_of_epoch = self.batch_in_epoch >= self.steps_per_epoch
                    if self.step >= self.total_steps and not end_of_epoch:
                        break
                    if reason := self._stop_reason(t_start, pause):
                        break
                else:
                    self.epoch += 1
                    self.batch_in_epoch = 0
                    if not cfg.val_every:
                        self._validate_and_log(epoch=self.epoch - 1)
                    if self.step < self.total_steps and not (reason := self._stop_reason(t_start, pause)):
                        continue
                break
        finally:
            if bar is not None:
                bar.close()
        return last, reason

    def _stop_reason(self, t_start: float, pause: _PauseOnSignal) -> str | None:
        """Why to stop after this step -- a signal's name, ``"time"`` (``time_limit``) or ``None`` -- agreed by all
        ranks (the largest of :data:`_STOP_REASONS`), so that they stop together."""
        reason = pause.received
        if reason is None and self.cfg.time_limit is not None and time.perf_counter() - t_start >= self.cfg.time_limit:
            reason = "time"
        if self.world > 1:
            code = torch.tensor([_STOP_REASONS.index(reason)], device=self.device)
            dist.all_reduce(code, op=dist.ReduceOp.MAX)
            reason = _STOP_REASONS[int(code.item())]
        return reason

    # ------------------------------------------------------------------ choosing the weights without gt
    def _split_selection(self, pose: str) -> SequenceDataset | None:
        """``select_frames``: the last frames of each training sequence (at least ``max(offsets) + 1``, so that one
        of them is a target with every source) leave training, and so does every training sample with one of them as
        a source; they become the frames the weights are scored on. Returns them as a dataset without augmentation,
        or None, with a notice, where the data is too small for that (no scoring sample, or fewer training samples
        than a batch per process): then every frame trains and the last weights are what the run keeps."""
        cfg, ds = self.cfg, self.dataset
        reach = max(cfg.offsets)
        cut = [len(seq) - max(reach + 1, round(cfg.select_frames * len(seq))) for seq in ds.sequences]
        sel = SequenceDataset(cfg.data, offsets=cfg.offsets, size=cfg.size, crop=cfg.crop, pose=pose,
                              pnp_method=cfg.pnp_method, augment=None, seed=cfg.seed, prior=cfg.prior,
                              prior_reach=cfg.prior_reach, cache_mb=cfg.cache_mb)  # exact: no augmentation
        train_items = [(k, t) for k, t in ds.items if t + reach < cut[k]]
        sel.items = [(k, t) for k, t in sel.items if t >= cut[k]]
        if not sel.items or len(train_items) < cfg.batch_size * self.world:
            if self.rank == 0:
                frames = sum(len(seq) for seq in ds.sequences)
                print(f"select_frames: {cfg.select_frames} of the {frames} training frames would leave "
                      f"{len(train_items)} training and {len(sel.items)} scoring samples with all sources "
                      f"{cfg.offsets} (at least {cfg.batch_size * self.world} and 1 needed): every frame trains, "
                      "no weights are chosen (no best.pt)", file=sys.stderr)
            return None
        ds.items = train_items
        return sel

    @torch.no_grad()
    def select_scores(self) -> np.ndarray:
        """``(N,)``: the gt-free score of the current weights on each of the N ``select_frames`` samples --
        :func:`selfdeco_lite.metrics.photometric_regions` of the network's depth on ``select_region`` (in eval mode,
        as it predicts; its moving average with ``ema_decay``), NaN for a sample without a pixel there that a source
        sees. Lower is better."""
        from .metrics import photometric_regions

        if self.select_dataset is None:
            raise RuntimeError("select_score: the run has no selection frames (select_frames = 0)")
        values = []
        for it, depth in self._predict(self.select_dataset):
            reg = photometric_regions(depth[0, 0].float().cpu(), it["rgb"], it["sources"], it["T_s_t"],
                                      it["pose_valid"], it["K"], it["sparse"][0].numpy())[self.cfg.select_region]
            values.append(math.nan if reg is None else reg)
        self.net.train()
        values = np.asarray(values, dtype=np.float64)
        if np.isnan(values).all():
            raise ValueError(f"select_region {self.cfg.select_region}: no scoring frame has a pixel there that a "
                             "source sees (for sparse input without a top scan line, use all)")
        return values

    def select_score(self) -> float:
        """The mean of :meth:`select_scores` over the samples that have one: the score :meth:`_select` compares."""
        return float(np.nanmean(self.select_scores()))

    @property
    def best_path(self) -> Path:
        return self.out / "best.pt"

    def _select(self) -> None:
        """Score the current weights once per step and keep them in ``best.pt`` (atomically, in the format of
        ``checkpoint.pt``) when they score lower than every earlier step, or, with ``select_tolerance`` k > 0, when
        their score is within k standard errors of the lowest so far: the mean of the per-sample differences
        ``d_i = s_i - s_i^lowest`` is at most ``k std(d) / sqrt(n_eff)`` (:func:`_within_tolerance`; ``n_eff``
        discounts the correlation of neighbouring frames). The latest such weights are kept: where the score cannot
        tell snapshots apart, the later one has trained longer."""
        if self.select is None or self.select["scored_step"] == self.step:
            return
        scores = self.select_scores() if self.rank == 0 else None
        score = float(np.nanmean(scores)) if scores is not None else math.nan
        sel = self.select
        keep = score < sel["lowest_score"]
        if keep:
            sel.update(lowest_score=score, lowest_step=self.step, lowest_scores=scores.tolist())
        elif scores is not None and self.cfg.select_tolerance > 0 and sel["lowest_scores"] is not None:
            keep = _within_tolerance(scores, np.asarray(sel["lowest_scores"]), self.cfg.select_tolerance,
                                     np.asarray([k for k, _ in self.select_dataset.items]))
        if keep:
            sel.update(best_score=score, best_step=self.step, scored_step=self.step)
            data = _serialise(self.state())  # with ema_decay, load_model predicts with its "ema" entry
            try:
                with io.atomic_write(self.best_path) as tmp:
                    tmp.write_bytes(data)
            except OSError as e:
                raise CheckpointError(_write_failure(self.best_path, len(data), e, self._last_good_text())) from None
        self.select["scored_step"] = self.step
        self._log("select.csv", {"step": self.step, "score": score, "best_step": self.select["best_step"],
                                 "best_score": self.select["best_score"],
                                 "lowest_step": self.select["lowest_step"]})
        if self.world > 1:
            dist.barrier()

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


class TrainingAborted(KeyboardInterrupt):
    """An interrupt stopped :meth:`Trainer.fit` at once (a second one, or the first with ``pause_on_interrupt``
    off); the message names the last good checkpoint, which is intact."""


_STOP_REASONS = (None, "time", "SIGINT", "SIGTERM")
"""Why a run stops early, in increasing precedence (the ranks agree on the largest)."""


class _PauseOnSignal:
    """``with _PauseOnSignal() as pause``: the first SIGINT or SIGTERM is only recorded (``pause.received``, its
    name) for the training loop to stop after its step; a second one raises ``KeyboardInterrupt`` at once.

    Installed only when ``enabled`` and in the main thread (``signal.signal`` works nowhere else; elsewhere nothing
    changes, ``pause.installed`` is ``False``); the previous handlers come back on exit.
    """

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self, enabled: bool = True):
        self.enabled = bool(enabled)

    def __enter__(self) -> _PauseOnSignal:
        self.received: str | None = None
        self._previous: dict = {}
        if self.enabled and threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                if hasattr(signal, name):
                    self._previous[getattr(signal, name)] = signal.signal(getattr(signal, name), self._handle)
        return self

    @property
    def installed(self) -> bool:
        return bool(self._previous)

    def _handle(self, signum: int, frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if previous is None else previous)


def _workers_ignore_interrupts(worker_id: int) -> None:
    """DataLoader workers leave SIGINT / SIGTERM to the main process, which finishes its step and then stops
    them (a terminal's Ctrl-C reaches every process of its group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _within_tolerance(scores: np.ndarray, lowest: np.ndarray, k: float, groups: np.ndarray | None = None) -> bool:
    """Whether ``scores`` (N,) is within ``k`` standard errors of ``lowest`` (N,), paired over the samples.

    With ``d`` the differences over the ``n`` samples both score (at least two): ``mean(d) <= k std(d, ddof=1) /
    sqrt(n_eff)``. The samples are neighbouring frames of a video, whose differences are correlated, so ``n_eff =
    n (1 - rho) / (1 + rho)`` (at least 1) with ``rho`` the lag-1 autocorrelation of ``d`` between neighbouring
    samples of one sequence (``groups`` (N,): the sequence of each sample, in frame order; none: one sequence),
    clipped at 0 from below: the effective sample size of an AR(1) series."""
    d = np.asarray(scores, dtype=np.float64) - np.asarray(lowest, dtype=np.float64)
    ok = np.isfinite(d)
    n = int(ok.sum())
    if n < 2:
        return False
    x = np.where(ok, d - d[ok].mean(), 0.0)
    g = np.zeros(d.size) if groups is None else np.asarray(groups)
    pair = ok[1:] & ok[:-1] & (g[1:] == g[:-1])
    var = float((x * x).sum())
    rho = max(float((x[1:] * x[:-1])[pair].sum()) / var, 0.0) if var > 0 and pair.any() else 0.0
    n_eff = max(n * (1 - rho) / (1 + rho), 1.0)
    return bool(d[ok].mean() <= k * d[ok].std(ddof=1) / math.sqrt(n_eff))


def _no_pose(seq: io.SequenceFolder, offsets) -> tuple[np.ndarray, np.ndarray]:
    """Validation needs no poses: all flagged invalid."""
    n = len(seq)
    return np.tile(np.eye(4), (n, len(offsets), 1, 1)), np.zeros((n, len(offsets)), dtype=bool)


CANDIDATES = ("no-holdout-top", "holdout-top")
"""The candidates of ``try_holdout_top``, in training order (``RUN/candidates/NAME``)."""
_WINNER_FILES = ("checkpoint.pt", *_RUN_OUTPUTS)
"""The files of the chosen candidate that :func:`train` copies into ``RUN``."""


def input_blind_top(data: str | Path, max_frames: int = 256) -> float:
    """The median over the training frames of :func:`selfdeco_lite.metrics.blind_top`: the fraction of the rows
    that lie above the top sparse point. At most ``max_frames`` frames, evenly spaced over every sequence folder
    under ``data``, are read; frames without a point are skipped (NaN when no frame has one)."""
    from .metrics import blind_top

    paths = [p for seq in io.find_sequences(data) for p in sorted((seq / "sparse").glob("*.png"))]
    if len(paths) > max_frames:
        paths = [paths[i] for i in np.linspace(0, len(paths) - 1, max_frames).round().astype(int)]
    fractions = np.array([blind_top(io.read_depth_png(p)) for p in paths])
    return float(np.nanmedian(fractions)) if np.isfinite(fractions).any() else float("nan")


def candidate_configs(cfg: TrainConfig) -> list[tuple[str, TrainConfig]] | None:
    """The runs :func:`train` makes of ``cfg``: None for one run in ``cfg.out``; with ``try_holdout_top`` (and
    ``select_frames`` to choose by, no ``holdout_top`` of its own, and a sparse input blind at the top: an
    :func:`input_blind_top` of at least ``try_min_blind_top``) the :data:`CANDIDATES` as (name, config): ``cfg``
    without a hold-out and ``cfg`` with ``holdout_top = try_holdout_top`` and ``select_tolerance =
    try_select_tolerance``, each in ``RUN/candidates/NAME`` with half of ``time_limit``. A ``try_holdout_top`` that
    does not apply is said in one line on stderr.

    Hiding the top of the scan teaches the network to extrapolate above the top points, which a sensor blind at
    the top needs beyond its top beam; points that reach the top rows leave nothing above them to extrapolate to,
    and there the score cannot tell the two runs apart (``benchmarks/README.md``)."""
    if cfg.try_holdout_top is None:
        return None
    why = None
    if cfg.holdout_top is not None:
        why = f"the run hides the top already (holdout_top {cfg.holdout_top})"
    elif cfg.select_frames <= 0:
        why = "there are no selection frames to choose by (select_frames 0)"
    elif cfg.try_min_blind_top > 0:
        blind = input_blind_top(cfg.data)
        if not blind >= cfg.try_min_blind_top:
            why = (f"the sparse input reaches the top of the image (in the median frame {blind:.3f} of the rows lie "
                   f"above the top point, under try_min_blind_top {cfg.try_min_blind_top})")
    if why is not None:
        if DistEnv.from_env().rank == 0:
            print(f"try_holdout_top: {why}; one run", file=sys.stderr, flush=True)
        return None
    half = None if cfg.time_limit is None else cfg.time_limit / len(CANDIDATES)
    base = dataclasses.replace(cfg, try_holdout_top=None, time_limit=half)
    hidden = dict(holdout_top=cfg.try_holdout_top, select_tolerance=cfg.try_select_tolerance)
    return [(name, dataclasses.replace(base, out=str(Path(cfg.out) / "candidates" / name), **kw))
            for name, kw in zip(CANDIDATES, ({}, hidden))]


def _copy_atomic(src: Path, dst: Path) -> None:
    with io.atomic_write(dst) as tmp:
        shutil.copyfile(src, tmp)


def _train_candidates(cfg: TrainConfig, candidates: list[tuple[str, TrainConfig]], resume: bool,
                      resume_hint: str | None) -> dict:
    """:func:`train` with candidates: each trained (or resumed) in turn, the one with the lowest score kept.

    A candidate's score is the lowest its weights reached on the selection frames; the weights it keeps
    (``best.pt``) are those of its ``select_tolerance``. ``RUN/choice.json`` records each finished candidate (its
    lowest score, the score and step of its kept weights, steps, last logged values) and,
    once all are, the chosen one, whose :data:`_WINNER_FILES` are then copied into ``RUN``. A candidate whose run
    has no selection frames (too little data) ends the choice: it is the one kept. An interrupt returns at once;
    ``resume`` continues the unfinished candidate and skips the finished ones, or, when the choice was made,
    continues every candidate (more ``steps``, another ``time_limit``) and chooses again.
    """
    out = Path(cfg.out)
    rank = DistEnv.from_env().rank
    record_path = out / "choice.json"
    record: dict = {"candidates": {}}
    if resume:
        if record_path.is_file():
            record = json.loads(record_path.read_text())
    elif rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        for name in (*_WINNER_FILES, "checkpoint.prev.pt", "choice.json"):  # a fresh run starts empty
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "candidates", ignore_errors=True)
        with io.atomic_write(out / "config.json") as tmp:
            tmp.write_text(json.dumps(dataclasses.asdict(cfg), indent=2))
    done = record["candidates"]
    finished = record.pop("chosen", None) is not None  # resuming a finished choice continues every candidate
    for k, (name, ccfg) in enumerate(candidates):
        if name in done and not finished:
            if done[name]["score"] is None:  # it had nothing to choose by: it is the one kept
                break
            continue
        resumed = resume and (k == 0 or (Path(ccfg.out) / "checkpoint.pt").is_file())
        trainer = Trainer(ccfg, resume=resumed)
        trainer.resume_hint = "`train(cfg, resume=True)`" if resume_hint is None else resume_hint
        last = trainer.fit()
        if trainer.interrupted:
            return {**last, "candidate": name}
        sel = trainer.select
        done[name] = {"score": None if sel is None else sel["lowest_score"],
                      "best_score": None if sel is None else sel["best_score"],
                      "best_step": None if sel is None else sel["best_step"], "steps": trainer.step,
                      "last": {k2: v for k2, v in last.items() if isinstance(v, (int, float))}}
        if rank == 0:
            with io.atomic_write(record_path) as tmp:
                tmp.write_text(json.dumps(record, indent=2))
        if sel is None:
            break
    scored = {n: c for n, c in done.items() if c["score"] is not None}
    chosen = min(scored, key=lambda n: scored[n]["score"]) if len(scored) == len(done) else list(done)[-1]
    if dist.is_initialized():  # the scores are rank 0's
        box = [chosen]
        dist.broadcast_object_list(box, src=0)
        chosen = box[0]
    if rank == 0:
        src = out / "candidates" / chosen
        for name in _WINNER_FILES:
            if (src / name).is_file():
                _copy_atomic(src / name, out / name)
            else:
                (out / name).unlink(missing_ok=True)
        record["chosen"] = chosen
        with io.atomic_write(record_path) as tmp:
            tmp.write_text(json.dumps(record, indent=2))
        scores = ", ".join(f"{n} {c['score']:.5f}" for n, c in scored.items())
        print(f"kept the candidate {chosen}" + (f" (lowest scores on the selection frames: {scores})" if scores else "")
              + f": its files are in {out}", file=sys.stderr, flush=True)
    if dist.is_initialized():
        dist.barrier()
    c = done[chosen]
    return {**c["last"], "step": c["steps"], "best_step": c["best_step"], "candidate": chosen, "interrupted": False}


def train(cfg: TrainConfig, resume: bool = False, resume_hint: str | None = None) -> dict:
    """Train ``cfg`` -- one run in ``cfg.out``, or with ``try_holdout_top`` its :func:`candidate_configs`, of which
    the one that scores better on the selection frames is kept (its files copied into ``cfg.out``) -- and clean up
    the process group under torchrun. Returns the kept run's last logged values with ``"step"``, ``"best_step"``
    (the step of ``RUN/best.pt``, or None), ``"candidate"`` (its name, or None for one run) and ``"interrupted"``;
    ``resume_hint``: see :attr:`Trainer.resume_hint`."""
    try:
        candidates = candidate_configs(cfg)
        if candidates is not None:
            return _train_candidates(cfg, candidates, resume, resume_hint)
        trainer = Trainer(cfg, resume=resume)
        if resume_hint is not None:
            trainer.resume_hint = resume_hint
        last = trainer.fit()
        best = trainer.select["best_step"] if trainer.select is not None else None
        return {**last, "step": trainer.step, "best_step": best, "candidate": None}
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
