"""Training data: a dataset over sequence folders yielding target, sources, sparse depth, K and poses.

Notebook: 07_training.

One sample is frame ``t`` of a sequence with its source frames ``t + o`` for each offset ``o``
(default ``(-1, +1)``), the relative poses ``T_s_t`` (target -> source) from the PnP cache (or from
``poses.txt`` when ``pose="gt"``) with their validity, ``K`` for the returned image size, and the
sparse depth of the target. ``gt`` is only returned when ``with_gt=True`` (evaluation): training never
reads ``gt/``.

Geometry is kept exact under every transform (docs/conventions.md):

* **resize** to ``size``: RGB by area/bilinear interpolation, ``K`` by :func:`resize_intrinsics`,
  sparse depth by :func:`resize_sparse_depth` (points move, depths never mix across edges);
* **crop** (``crop=(H, W)``, random when augmenting, centred otherwise): ``c_x, c_y`` shift;
* **horizontal flip** (augmentation): ``u' = W - 1 - u`` so ``c_x' = W - 1 - c_x``, and every pose is
  conjugated by ``F = diag(-1, 1, 1, 1)``: ``T_s_t' = F T_s_t F`` (the flipped camera sees the
  mirrored world, and mirrored points move with the mirrored motion);
* **colour jitter** (augmentation): the same random brightness / contrast / saturation / hue for the
  target and its sources, applied to ``rgb_aug`` (the network input) only; the losses compare the
  un-augmented ``rgb`` and ``sources`` (as Monodepth2 does).

With ``one_source=True`` (Ma et al. 2019's loader) a sample has one source, drawn at random among its offsets.

Randomness: each sample's augmentation comes from ``numpy.random.default_rng((seed, epoch, index))``,
so it is the same whatever the number of workers or the order of loading; call :meth:`set_epoch`. The
one-source draw and the ``fresh_points`` draw are seeded by the frame's identity (sequence, frame) and the epoch.

Damaged data: :meth:`SequenceDataset.check_frames` reads every file the samples use once (the trainer calls it
before training), names each damaged file, and leaves out the samples whose target frame has no sparse point
at all (a sensor drop-out: no PnP pose and nothing for a prior to fill from); a damaged file then stops the
run before it starts, or (``skip_damaged=True``) its samples are left out too.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from . import io
from .config import FILLS
from .geometry import crop_intrinsics, relative_pose, resize_intrinsics, resize_sparse_depth, sample_sparse
from .utils import image_to_tensor

__all__ = ["AugmentConfig", "FrameCheck", "SequenceDataset", "flip_pose", "collate"]

PoseReader = Callable[[io.SequenceFolder, Seq[int]], tuple[np.ndarray, np.ndarray]]
"""``(sequence, offsets) -> (T_s_t (N, S, 4, 4), valid (N, S))`` for every frame of a sequence."""


@dataclass
class AugmentConfig:
    """Training-time augmentation.

    ``brightness=0.2`` multiplies the image by a factor drawn from [0.8, 1.2], ``contrast`` and
    ``saturation`` likewise; ``hue=0.05`` shifts the hue by up to 0.05 of a turn. ``holdout=(0.1, 0.4)``
    (beyond the paper; 0 or ``None`` switches it off) hides a random fraction drawn from that range of
    the sparse points from the network's input; the losses still see every point (``sparse_all``), so
    the hidden ones teach the network to interpolate -- a label-free signal, since the sparse depth is
    the sensor's own input. ``holdout_top=(0.0, 0.6)`` (beyond the paper) hides every point above a random
    row ``v_cut = v_min + f (v_max - v_min)``, ``f`` drawn from that range, ``v_min`` / ``v_max`` the rows of
    the sample's top and bottom points: the network must extrapolate the hidden top of the scan from the
    image and the points below it, which is what it does beyond the sensor's top beam at test time.
    ``holdout_top_p`` is the probability that a sample's top is hidden (1: every sample); the others keep
    every point, as at test time. ``holdout_supervised=False`` drops the hidden points from the losses too
    (``sparse_all`` is then the network's input): the hold-out only changes what the network sees, and the
    region it hides is taught by the images and the smoothness alone, as beyond the sensor at test time.
    """

    flip: bool = True
    crop: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    holdout: tuple[float, float] | None = None
    holdout_top: tuple[float, float] | None = None
    holdout_top_p: float = 1.0
    holdout_supervised: bool = True


@dataclass
class FrameCheck:
    """What :meth:`SequenceDataset.check_frames` found, and which samples it left out.

    Attributes:
        damaged: ``{file: reason}`` for every file that cannot be read (truncated, not an image, wrong size).
        no_points: ``<sequence>/<stem>`` of every target frame whose sparse map has no point at the dataset's size.
        n_samples: samples before the check; ``kept``: after it; ``left_out_damaged``: left out for a damaged
            file (``skip_damaged``), the others of ``no_points``.
        seconds: how long the check took.
    """

    damaged: dict[str, str] = field(default_factory=dict)
    no_points: list[str] = field(default_factory=list)
    n_samples: int = 0
    kept: int = 0
    left_out_damaged: int = 0
    seconds: float = 0.0

    def damaged_line(self, limit: int = 5) -> str:
        """The damaged files as one line: ``file (reason); ...`` (the first ``limit``, then how many more)."""
        items = [f"{path} ({reason})" for path, reason in self.damaged.items()]
        more = f"; and {len(items) - limit} more" if len(items) > limit else ""
        return "; ".join(items[:limit]) + more

    def no_points_line(self, what: str = "training", limit: int = 5) -> str:
        """``N of M training frames have no sparse point ...`` as one line, or ``""`` when there is none."""
        if not self.no_points:
            return ""
        more = f" and {len(self.no_points) - limit} more" if len(self.no_points) > limit else ""
        return (f"{len(self.no_points)} of {self.n_samples} {what} frames have no sparse point and are not used as "
                f"targets (they still serve as source frames): {', '.join(self.no_points[:limit])}{more}")


def flip_pose(T: np.ndarray) -> np.ndarray:
    """Pose(s) (..., 4, 4) after mirroring both cameras horizontally: ``F T F``, ``F = diag(-1,1,1,1)``."""
    F = np.diag([-1.0, 1.0, 1.0, 1.0])
    return F @ T @ F


def gt_pose_reader(seq: io.SequenceFolder, offsets: Seq[int]) -> tuple[np.ndarray, np.ndarray]:
    """Relative poses from ``poses.txt`` (the ablation "what if poses were perfect")."""
    if seq.poses is None:
        raise ValueError(f"{seq.root}: pose='gt' needs poses.txt, which this sequence folder lacks")
    P = torch.from_numpy(seq.poses)
    n = len(seq)
    T = np.full((n, len(offsets), 4, 4), np.nan)
    valid = np.zeros((n, len(offsets)), dtype=bool)
    for j, o in enumerate(offsets):
        t = np.arange(max(0, -o), min(n, n - o))
        T[t, j] = relative_pose(P[t + o], P[t]).numpy()
        valid[t, j] = True
    return T, valid


def _resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to ``size = (H, W)`` (cv2 takes ``(W, H)``)."""
    h, w = size
    interp = cv2.INTER_AREA if w < rgb.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(rgb, (w, h), interpolation=interp)


def _resize_gt(gt: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to ``size = (H, W)`` taking, for each output pixel, the input pixel whose centre is nearest."""
    h, w = size
    return cv2.resize(gt, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)  # the pixel whose centre is nearest


class SequenceDataset(torch.utils.data.Dataset):
    """Samples (target, sources, sparse, K, poses) from one or more sequence folders.

    Args:
        roots: a data folder (every sequence folder under it is used) or a list of sequence folders.
        offsets: source frame offsets; a target is used only if all its sources exist (with ``one_source``: if
            one of them does).
        size: ``(H, W)`` to resize to (``None``: stored size), the order of ``SequenceFolder.image_size`` and
            :mod:`selfdeco_lite.geometry` (the command line's ``WxH`` text is converted once, by the CLI).
        crop: ``(H, W)`` crop after resizing (``None``: no crop). Random with augmentation, else centred.
        pose: ``"pnp"`` (the cached PnP poses of ``python -m selfdeco_lite poses``), ``"gt"``
            (``poses.txt``) or a :data:`PoseReader`.
        pnp_method: which PnP cache to read (``"xfeat"``, ...).
        augment: an :class:`AugmentConfig` or ``None`` (no augmentation: evaluation).
        with_gt: also return ``gt`` (evaluation only).
        seed: augmentation seed.
        prior: also return ``prior``, the (fill, mask) maps (:func:`selfdeco_lite.baselines.prior_maps`,
            ``"linear"`` or ``"nearest"``) of the network's sparse input, for a model with a prior; ``None``: none.
        prior_reach: the prior's ``reach`` (:func:`selfdeco_lite.baselines.prior_maps`).
        cache_mb: memory (MiB) for keeping decoded, resized frames and prior maps between epochs (0: none).
            Only what does not depend on the random draw is kept -- the resized RGB and sparse depth of a
            frame, and its prior maps per (crop window, flip) when there is no point hold-out -- so every
            item is exactly what it would be without the cache. Entries are added until the budget is
            spent, never evicted; each DataLoader worker process has its own.
        fresh_points: draw the target's sparse input afresh each time the frame is loaded: exactly this many
            pixels, uniformly among the valid pixels of its ``gt/`` depth in the (resized, cropped, flipped)
            view, from a generator seeded by ``(seed, epoch, frame)`` -- Ma and Karaman's NYUv2 loader, with a
            reproducible draw. The frames' own ``sparse/`` maps then only serve the PnP poses. Needs ``gt/``;
            ``None`` (default): the stored ``sparse/`` maps.
        one_source: return one source per sample instead of all (Ma et al. 2019's loader picks one nearby frame
            at random, dataloaders/kitti_loader.py:201-226): drawn uniformly among the offsets whose frame
            exists and whose pose is valid (among the existing ones when no pose is valid; the sample then has
            no valid pose), from a generator seeded by ``(seed, epoch, sequence, frame)``, a new draw every epoch.
            ``sources``, ``T_s_t`` and ``pose_valid`` then hold S = 1 source and ``offset`` says which.

    Each item is a dict: ``rgb`` (3,H,W) float [0,1] target, ``rgb_aug`` (3,H,W) network input,
    ``sources`` (S,3,H,W), ``sparse`` (1,H,W) metres (the network's input), ``sparse_all`` (1,H,W)
    every measured point (differs from ``sparse`` only with ``augment.holdout`` / ``holdout_top``, unless
    ``holdout_supervised`` is off; the losses use it),
    ``K`` (3,3), ``T_s_t`` (S,4,4), ``pose_valid`` (S,) bool, ``index``, ``prior`` (2,H,W) when asked and
    ``gt`` (1,H,W) when asked, ``offset`` (int) with ``one_source``.
    """

    def __init__(self, roots: str | Path | Seq[str | Path], offsets: Seq[int] = (-1, 1),
                 size: tuple[int, int] | None = None, crop: tuple[int, int] | None = None,
                 pose: str | PoseReader = "pnp", pnp_method: str = "xfeat",
                 augment: AugmentConfig | None = None, with_gt: bool = False, seed: int = 0,
                 prior: str | None = None, prior_reach: float = 0.15, cache_mb: float = 1024.0,
                 fresh_points: int | None = None, one_source: bool = False):
        if isinstance(roots, (str, Path)):
            roots = io.find_sequences(roots)
            if not roots:
                raise FileNotFoundError("no sequence folders (intrinsics.txt + rgb/) found under the data folder")
        if not offsets or 0 in offsets:
            raise ValueError(f"offsets: expected non-zero frame offsets such as (-1, 1), got {tuple(offsets)}")
        self.offsets = tuple(int(o) for o in offsets)
        self.size, self.crop, self.augment, self.with_gt, self.seed = size, crop, augment, with_gt, seed
        if prior is not None and prior not in FILLS:
            raise ValueError(f"prior: expected None or one of {FILLS}, got {prior!r}")
        self.prior, self.prior_reach = prior, float(prior_reach)
        if not cache_mb >= 0:
            raise ValueError(f"cache_mb: expected a memory budget >= 0 MiB, got {cache_mb}")
        self.cache_bytes = int(cache_mb * 2**20)
        self._cache: dict[tuple, np.ndarray] = {}
        self._cached_bytes = 0
        if augment is not None and augment.holdout:
            lo, hi = augment.holdout
            if not 0 <= lo <= hi < 1:
                raise ValueError("augment.holdout: expected a range 0 <= lo <= hi < 1 of point fractions, "
                                 f"got {augment.holdout}")
        if augment is not None and augment.holdout_top:
            lo, hi = augment.holdout_top
            if not 0 <= lo <= hi < 1:
                raise ValueError("augment.holdout_top: expected a range 0 <= lo <= hi < 1 of the points' row "
                                 f"extent, got {augment.holdout_top}")
            if not 0 <= augment.holdout_top_p <= 1:
                raise ValueError("augment.holdout_top_p: expected a probability in [0, 1], "
                                 f"got {augment.holdout_top_p}")
        if fresh_points is not None and (int(fresh_points) != fresh_points or fresh_points < 1):
            raise ValueError(f"fresh_points: expected a positive number of points or None, got {fresh_points!r}")
        self.fresh_points = None if fresh_points is None else int(fresh_points)
        self.one_source = bool(one_source)
        self.epoch = 0
        if pose == "gt":
            reader: PoseReader = gt_pose_reader
        elif pose == "pnp":
            reader = _pnp_reader(pnp_method)
        elif callable(pose):
            reader = pose
        else:
            raise ValueError(f"pose: expected 'pnp', 'gt' or a callable, got {pose!r}")
        self.sequences = [io.read_sequence(r, lenient=True) for r in roots]  # check_frames names damaged frames
        self.items: list[tuple[int, int]] = []
        self.poses: list[tuple[np.ndarray, np.ndarray]] = []
        for k, seq in enumerate(self.sequences):
            if with_gt and not seq.has_gt:
                raise ValueError(f"{seq.root}: with_gt=True but the sequence has no gt/ folder")
            if self.fresh_points and not seq.has_gt:
                raise ValueError(f"{seq.root}: fresh_points draws the sparse input from gt/, and the sequence has "
                                 "no gt/ folder")
            self.poses.append(reader(seq, self.offsets))
            usable = any if self.one_source else all
            self.items += [(k, t) for t in range(len(seq)) if usable(0 <= t + o < len(seq) for o in self.offsets)]
        if not self.items:
            raise ValueError(f"no frame has {'a source among' if self.one_source else 'all its sources'} "
                             f"{self.offsets}: sequences are too short")
        if crop is not None:
            h, w = size or self.sequences[0].image_size
            if crop[0] > h or crop[1] > w:
                raise ValueError(f"crop (H, W) = {tuple(crop)} is larger than the image (H, W) = {(h, w)}")

    def check_frames(self, skip_damaged: bool = False, keep_decoded: bool = True, progress: bool | None = None,
                     threads: int | None = None) -> FrameCheck:
        """Read every file the samples use once; name the damaged ones and leave out the unusable samples.

        Reads (decodes) the RGB of every target and source frame, the sparse map of every target (and its gt
        with ``with_gt`` or ``fresh_points``), as training will, at the dataset's ``size``. A sample is left out
        when its target's sparse map has no point at all (a sensor drop-out: PnP has no 3-D point to estimate its
        poses from and a prior nothing to fill from; the frame still serves as a source of its neighbours), and, with
        ``skip_damaged``, when one of its files is damaged. Measured: 0.5 s for 280 frames of 270x180 on a
        busy 2-core machine; with ``keep_decoded`` that is work the first epoch then does not repeat.

        Args:
            skip_damaged: leave out the samples of damaged files; ``False``: raise instead.
            keep_decoded: keep what was read in the frame cache (``cache_mb``), so the first epoch reads nothing
                again; ``False`` when DataLoader worker processes load the data (each has its own cache).
            progress: a progress bar (default: on unless ``SELFDECO_PROGRESS=0``).
            threads: decoding threads (OpenCV releases the GIL); default ``min(8, CPU count)``.

        Returns:
            A :class:`FrameCheck`; ``self.items`` keeps only the usable samples.

        Raises:
            ValueError: a damaged file (each one named, with its reason) and ``skip_damaged=False``; or no usable
                sample left.
        """
        t0 = time.perf_counter()
        report = FrameCheck(n_samples=len(self.items))
        frames = sorted({(k, t + o) for k, t in self.items for o in (0, *self._existing_offsets(k, t))})
        targets = sorted(set(self.items))
        jobs = [(k, t, "rgb") for k, t in frames] + [(k, t, "sparse") for k, t in targets]
        jobs += [(k, t, "gt") for k, t in targets] if self.with_gt or self.fresh_points else []
        bad: set[tuple[int, int, str]] = set()
        empty: set[tuple[int, int]] = set()
        for (k, t, kind), (img, error) in zip(jobs, self._read_all(jobs, progress, threads)):
            if error is not None:
                path = str(_image_path(self.sequences[k], t, kind))
                report.damaged[path] = error.replace(path, "").strip(" :")
                bad.add((k, t, kind))
                continue
            if keep_decoded and (kind, k, t) not in self._cache:
                self._remember((kind, k, t), img)
            if kind == "sparse" and not (img > 0).any():
                empty.add((k, t))
                report.no_points.append(f"{self.sequences[k].name}/{self.sequences[k].stems[t]}")
        if report.damaged and not skip_damaged:
            raise ValueError(f"{len(report.damaged)} damaged file(s) in the data under {self._data_name()}: "
                             f"{report.damaged_line()}. Replace or remove them, or leave out their frames with "
                             "--skip-bad-frames (TrainConfig.skip_bad_frames)")
        usable = [(k, t) for k, t in self.items if not ({(k, t, "sparse"), (k, t, "gt")} & bad
                                                        or any((k, t + o, "rgb") in bad
                                                               for o in (0, *self._existing_offsets(k, t))))]
        report.left_out_damaged = len(self.items) - len(usable)
        self.items = [item for item in usable if item not in empty]
        report.kept, report.seconds = len(self.items), time.perf_counter() - t0
        if not self.items:
            raise ValueError(f"no usable sample left in {self._data_name()} after leaving out {report.n_samples} "
                             f"with damaged files or without any sparse point")
        return report

    def _read_all(self, jobs: list[tuple[int, int, str]], progress: bool | None, threads: int | None):
        """``(image at the dataset's size, None)`` or ``(None, what is wrong)`` for each ``(k, t, kind)``, in order,
        decoded by a thread pool."""
        from concurrent.futures import ThreadPoolExecutor

        from .utils import progress_bar

        def read(job: tuple[int, int, str]) -> tuple[np.ndarray | None, str | None]:
            k, t, kind = job
            size = self.size or self.sequences[k].image_size
            try:
                return _resize(_read_image(self.sequences[k], t, kind), kind, size), None
            except (ValueError, OSError) as e:  # FileNotFoundError (removed since the listing) is an OSError
                return None, str(e) or type(e).__name__

        workers = threads or min(8, os.cpu_count() or 1)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            yield from progress_bar(pool.map(read, jobs), total=len(jobs), desc="check frames", unit="file",
                                    enabled=progress)

    def _data_name(self) -> str:
        roots = sorted({str(seq.root.parent) for seq in self.sequences})
        return roots[0] if len(roots) == 1 else f"{len(self.sequences)} sequence folders"

    def _existing_offsets(self, k: int, t: int) -> tuple[int, ...]:
        """The offsets whose source frame exists for target ``t`` of sequence ``k`` (all of them without
        ``one_source``)."""
        n = len(self.sequences[k])
        return tuple(o for o in self.offsets if 0 <= t + o < n)

    def _draw_source(self, k: int, t: int, valid: np.ndarray) -> int:
        """``one_source``: the index (into ``offsets``) of this epoch's source of target ``t`` of sequence ``k``."""
        n = len(self.sequences[k])
        exists = np.array([0 <= t + o < n for o in self.offsets])
        pool = np.flatnonzero(exists & valid)
        if not len(pool):
            pool = np.flatnonzero(exists)
        rng = np.random.default_rng((self.seed, _ONE_SOURCE_STREAM, self.epoch, k, t))
        return int(pool[rng.integers(len(pool))])

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw, the one-source draw and the fresh points (call once per epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def _geometry(self, seq: io.SequenceFolder, rng: np.random.Generator | None):
        """Resize factors, crop window and flip decided once per sample."""
        h0, w0 = seq.image_size
        h, w = self.size or (h0, w0)
        K = resize_intrinsics(seq.K, (h0, w0), (h, w))
        top = left = 0
        if self.crop is not None:
            ch, cw = self.crop
            if rng is not None and self.augment.crop:
                top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
            else:
                top, left = (h - ch) // 2, (w - cw) // 2
            K = crop_intrinsics(K, top, left)
        flip = bool(rng is not None and self.augment.flip and rng.random() < 0.5)
        return (h, w), (top, left), flip, K

    def _resized(self, k: int, t: int, kind: str, size: tuple[int, int]) -> np.ndarray:
        """Frame ``t`` of sequence ``k``: its ``kind`` ("rgb", "sparse" or "gt") image resized to ``size``
        (cached). Reads only that image (training never opens ``gt/``)."""
        key = (kind, k, t)
        img = self._cache.get(key)
        if img is not None:
            return img
        img = _resize(_read_image(self.sequences[k], t, kind), kind, size)
        self._remember(key, img)
        return img

    def _remember(self, key: tuple, value: np.ndarray) -> None:
        if self._cached_bytes + value.nbytes <= self.cache_bytes:
            value.setflags(write=False)  # cached arrays are shared between items: never modified
            self._cache[key] = value
            self._cached_bytes += value.nbytes

    def _image(self, k: int, t: int, geo, kind: str) -> np.ndarray:
        size, (top, left), flip, _ = geo
        img = self._resized(k, t, kind, size)
        if self.crop is not None:
            img = img[top:top + self.crop[0], left:left + self.crop[1]]
        return np.array(img[:, ::-1] if flip else img, order="C")  # a copy, never the cached array

    def _prior(self, k: int, t: int, geo, sparse_in: np.ndarray, cacheable: bool) -> np.ndarray:
        """(2, H, W) prior maps of the network's sparse input (cached per crop window and flip when the input
        is not randomised: a fill does not commute with a flip, Delaunay and nearest-point ties break
        differently in the mirror image)."""
        from .baselines import prior_maps

        key = ("prior", k, t, geo[1], geo[2])
        maps = self._cache.get(key) if cacheable else None
        if maps is None:
            if (sparse_in > 0).any():
                maps = prior_maps(sparse_in, self.prior, self.prior_reach)
            else:
                maps = self._prior_beyond_crop(k, t, geo)
            if cacheable:
                self._remember(key, maps)
        return maps

    def _prior_beyond_crop(self, k: int, t: int, geo) -> np.ndarray:
        """Prior maps of a crop that holds none of the frame's points: the fill of the whole (resized) frame,
        cropped and flipped like the image, with weight 0 everywhere -- no point in view, so the fill is only
        an extrapolation, as outside the hull of an ordinary crop's points."""
        from .baselines import prior_maps

        size, (top, left), flip, _ = geo
        sparse = self._resized(k, t, "sparse", size)
        if not (sparse > 0).any():
            raise ValueError(f"{_image_path(self.sequences[k], t, 'sparse')}: no sparse point at all; a model with "
                             "a prior needs at least one (SequenceDataset.check_frames leaves such frames out)")
        maps = prior_maps(sparse, self.prior, self.prior_reach)
        if self.crop is not None:
            maps = maps[:, top:top + self.crop[0], left:left + self.crop[1]]
        maps = np.array(maps[:, :, ::-1] if flip else maps, dtype=np.float32, order="C")
        maps[1] = 0.0
        return maps

    def __getitem__(self, index: int) -> dict:
        k, t = self.items[index]
        seq = self.sequences[k]
        rng = np.random.default_rng((self.seed, self.epoch, index)) if self.augment is not None else None
        geo = self._geometry(seq, rng)
        (h, w), _, flip, K = geo
        rgb = self._image(k, t, geo, "rgb")
        T_all, valid_all = self.poses[k]
        chosen = [self._draw_source(k, t, valid_all[t])] if self.one_source else list(range(len(self.offsets)))
        sources = [self._image(k, t + self.offsets[j], geo, "rgb") for j in chosen]
        T = T_all[t][chosen].copy()
        valid = valid_all[t][chosen].copy()
        if flip:
            out_w = self.crop[1] if self.crop is not None else w
            K = K.copy()
            K[0, 2] = out_w - 1 - K[0, 2]
            K[0, 1] = -K[0, 1]
            T = flip_pose(T)
        T = np.where(valid[:, None, None], T, np.eye(4))  # invalid poses are flagged, never used
        sparse = self._sparse(k, t, geo)
        held_out = rng is not None and bool(self.augment.holdout or self.augment.holdout_top)
        sparse_in = self._holdout(sparse, rng) if held_out else sparse
        to_t = lambda a: image_to_tensor(a)[0]  # (3, H, W) float in [0, 1]
        rgb_t = to_t(rgb)
        item = {
            "rgb": rgb_t,
            "rgb_aug": self._jitter(rgb_t, rng) if rng is not None else rgb_t,
            "sources": torch.stack([to_t(s) for s in sources]),
            "sparse": torch.from_numpy(sparse_in)[None].float(),
            "sparse_all": torch.from_numpy(sparse if not held_out or self.augment.holdout_supervised
                                           else sparse_in)[None].float(),
            "K": torch.from_numpy(K).float(),
            "T_s_t": torch.from_numpy(T).float(),
            "pose_valid": torch.from_numpy(valid),
            "index": index,
        }
        if self.one_source:
            item["offset"] = self.offsets[chosen[0]]
        if self.prior is not None:
            # the prior of an input the hold-out left whole (holdout_top_p < 1, or a cut above the top point) is the
            # un-held-out one, so it comes from the cache too
            cacheable = self.fresh_points is None and (not held_out or np.array_equal(sparse_in, sparse))
            item["prior"] = torch.from_numpy(self._prior(k, t, geo, sparse_in, cacheable=cacheable).copy())
        if self.with_gt:
            item["gt"] = torch.from_numpy(self._image(k, t, geo, "gt"))[None].float()
        return item

    def _sparse(self, k: int, t: int, geo) -> np.ndarray:
        """The target's sparse depth in the sample's view: its ``sparse/`` map, or with ``fresh_points`` a new
        draw of exactly that many valid ``gt/`` pixels, seeded by ``(seed, epoch, sequence, frame)`` (the frame's
        identity, not its sample index, so leaving out other samples never changes its draws)."""
        if self.fresh_points is None:
            return self._image(k, t, geo, "sparse").astype(np.float32)
        gt = self._image(k, t, geo, "gt").astype(np.float32)
        n = min(self.fresh_points, int((gt > 0).sum()))  # a frame with fewer valid pixels keeps all of them
        return sample_sparse(gt, n, np.random.default_rng((self.seed, 7919, self.epoch, k, t)))

    def _holdout(self, sparse: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Hide the points above a random row (``augment.holdout_top``, with probability ``holdout_top_p``), then a
        random fraction (drawn from ``augment.holdout``) of the rest; keep at least one point (the bottom row's, for
        the first)."""
        out = sparse.copy()
        p = self.augment.holdout_top_p
        if self.augment.holdout_top and (p >= 1 or float(rng.uniform()) < p):  # p = 1 draws nothing extra
            lo, hi = self.augment.holdout_top
            rows = np.nonzero((out > 0).any(axis=1))[0]
            if len(rows):
                v_cut = rows[0] + float(rng.uniform(lo, hi)) * (rows[-1] - rows[0])
                out[:min(int(np.ceil(v_cut)), rows[-1])] = 0  # rows v < v_cut; the bottom row always stays
        if self.augment.holdout:
            lo, hi = self.augment.holdout
            v, u = np.nonzero(out)
            n_hide = min(len(u) - 1, int(round(float(rng.uniform(lo, hi)) * len(u))))
            if n_hide > 0:
                hide = rng.choice(len(u), size=n_hide, replace=False)
                out[v[hide], u[hide]] = 0
        return out

    def _jitter(self, img: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        import kornia.enhance as ke

        a = self.augment
        x = img[None]
        x = (x * float(rng.uniform(1 - a.brightness, 1 + a.brightness))).clamp(0, 1) if a.brightness else x
        x = (ke.adjust_contrast(x, float(rng.uniform(1 - a.contrast, 1 + a.contrast)), clip_output=True)
             if a.contrast else x)
        x = ke.adjust_saturation(x, float(rng.uniform(1 - a.saturation, 1 + a.saturation))) if a.saturation else x
        x = ke.adjust_hue(x, float(rng.uniform(-a.hue, a.hue)) * 2 * np.pi) if a.hue else x
        return x[0].clamp(0, 1)


_ONE_SOURCE_STREAM = 6007
"""Keeps the one-source draw's generator apart from the augmentation's and ``fresh_points``'."""


def _image_path(seq: io.SequenceFolder, t: int, kind: str) -> Path:
    """The file of frame ``t``'s ``kind`` image (``"rgb"``, ``"sparse"`` or ``"gt"``)."""
    files = {"rgb": seq._rgb, "sparse": seq._sparse, "gt": seq._gt}[kind]
    return files[seq.stems[t]]


def _read_image(seq: io.SequenceFolder, t: int, kind: str) -> np.ndarray:
    """One image of frame ``t``: ``"rgb"`` (H, W, 3) uint8, ``"sparse"`` / ``"gt"`` (H, W) metres
    (what :meth:`io.SequenceFolder.frame` reads, one image at a time)."""
    path = _image_path(seq, t, kind)
    image = io.read_rgb(path) if kind == "rgb" else io.read_depth_png(path)
    return seq._check_size(image, path)


def _resize(img: np.ndarray, kind: str, size: tuple[int, int]) -> np.ndarray:
    """A frame's ``kind`` image resized to ``size = (H, W)`` the way that kind is resized (itself if it fits)."""
    if img.shape[:2] == tuple(size):
        return img
    if kind == "rgb":
        return _resize_rgb(img, size)
    return resize_sparse_depth(img, size) if kind == "sparse" else _resize_gt(img, size)


def _pnp_reader(method: str) -> PoseReader:
    def read(seq: io.SequenceFolder, offsets: Seq[int]) -> tuple[np.ndarray, np.ndarray]:
        from .pose_cache import read_pose_cache

        cache = read_pose_cache(seq.root, method=method, offsets=offsets)
        return cache.T_s_t, cache.valid

    return read


def collate(items: list[dict]) -> dict:
    """Stack a list of samples into a batch (tensors stacked, ``index`` as a tensor)."""
    out = {}
    for key in items[0]:
        vals = [it[key] for it in items]
        out[key] = torch.stack(vals) if isinstance(vals[0], torch.Tensor) else torch.tensor(vals)
    return out
