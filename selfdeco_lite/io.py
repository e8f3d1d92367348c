"""Reading and writing sequence folders, depth PNGs, pose and intrinsics files.

Real datasets' own formats (NYUv2, KITTI) live in :mod:`selfdeco_lite.datasets`. Notebook: 01_lidar_projection
writes the first sequence folder; every later notebook reads them.

The sequence folder (``docs/conventions.md`` section 2)::

    <root>/<sequence>/
      intrinsics.txt        3x3 K, whitespace separated, for the stored image size
      rgb/000000.png ...    8-bit colour PNG (or .jpg), frames in sorted filename order
      sparse/000000.png     uint16 PNG, depth_m = value / 256, 0 = none
      gt/000000.png         optional, same encoding, evaluation only
      poses.txt             optional, TUM "timestamp tx ty tz qx qy qz qw", camera-to-world

Every writer is atomic (temporary file in the same folder, then ``os.replace``): a crash leaves the old file
or the new one, never half of one, and no temporary file. Text files, caches and checkpoints are also durable
(the file is fsynced before the rename and its folder after it, so a power cut cannot leave an empty file under
the final name); images skip the fsync (milliseconds each, for thousands of frames that a crashed data
preparation writes again), and a damaged one is named by the readers (and by the trainer's scan of its frames).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .geometry import make_pose, matrix_to_quaternion, quaternion_to_matrix, validate_intrinsics

__all__ = [
    "DEPTH_SCALE",
    "MAX_DEPTH_PNG",
    "read_depth_png",
    "write_depth_png",
    "read_rgb",
    "write_rgb",
    "read_intrinsics",
    "write_intrinsics",
    "read_tum_poses",
    "write_tum_poses",
    "Frame",
    "SequenceFolder",
    "read_sequence",
    "write_sequence",
    "SequenceWriter",
    "find_sequences",
    "atomic_write",
    "fsync_path",
]

DEPTH_SCALE = 256.0
"""KITTI depth PNG convention: ``depth_m = value / 256``."""
MAX_DEPTH_PNG = 65535 / DEPTH_SCALE
"""Largest storable depth, 255.996 m."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


# ----------------------------------------------------------------------------- atomic writes


class atomic_write:
    """Context manager yielding a temporary path next to ``path``; renamed onto ``path`` on success.

    The temporary name keeps ``path``'s suffix so that OpenCV and NumPy pick the right format. On an
    exception (an ``OSError`` such as a full disk, a ``KeyboardInterrupt``) the temporary file is removed
    and ``path`` is untouched.

    Args:
        path: the file to write.
        durable: fsync the written file before the rename and its folder after it (default), so that after
            a power cut ``path`` holds the old or the new content; ``False`` for many small re-creatable files.
    """

    def __init__(self, path: str | os.PathLike, durable: bool = True):
        self.path = Path(path)
        self.durable = bool(durable)

    def __enter__(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=f".tmp{self.path.suffix}", dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.tmp.unlink(missing_ok=True)
            return
        try:
            if self.durable:
                fsync_path(self.tmp)
            os.replace(self.tmp, self.path)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise
        if self.durable:
            fsync_path(self.path.parent)


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's or a folder's data and metadata to the disk (``os.fsync``).

    A folder is fsynced to make a rename inside it durable; where folders cannot be opened (Windows)
    that part is skipped.
    """
    path = Path(path)
    if path.is_dir() and os.name == "nt":
        return
    fd = os.open(path, os.O_RDWR if os.name == "nt" else os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _imwrite(path: Path, image: np.ndarray) -> None:
    with atomic_write(path, durable=False) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"could not write image {path}")


# ----------------------------------------------------------------------------- images


def read_depth_png(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI-convention depth PNG.

    Returns:
        (H, W) float32 depth in metres (``value / 256``), 0 = no measurement.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth PNG not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"could not read depth PNG (corrupt or not an image): {path}")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise ValueError(
            f"{path}: expected a single-channel uint16 depth PNG (depth_m = value / 256), "
            f"got dtype {img.dtype} with shape {img.shape}"
        )
    return img.astype(np.float32) / DEPTH_SCALE


def write_depth_png(path: str | os.PathLike, depth: np.ndarray) -> None:
    """Write depth (metres) as a uint16 PNG with ``value = round(depth * 256)``.

    Raises ``ValueError`` for non-2-D arrays, NaN/inf, negative values, values above 255.99 m
    (which uint16 cannot hold) or positive values up to 1/512 m (which round to 0, the code for
    "no measurement") -- never a silently clipped file.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) array in metres, got shape {d.shape}")
    if not np.isfinite(d).all():
        raise ValueError(f"depth: contains NaN or inf; use 0 for 'no measurement' ({path})")
    if d.size and d.min() < 0:
        raise ValueError(f"depth: negative values (min {d.min():.3f} m) cannot be stored ({path})")
    if d.size and d.max() > MAX_DEPTH_PNG:
        raise ValueError(
            f"depth: max {d.max():.3f} m exceeds {MAX_DEPTH_PNG:.3f} m, the largest value a uint16 PNG "
            f"with scale 256 holds (is it in millimetres?) ({path})"
        )
    stored = np.round(d.astype(np.float64) * DEPTH_SCALE)
    vanish = (d > 0) & (stored == 0)
    if vanish.any():
        raise ValueError(
            f"depth: {int(vanish.sum())} positive value(s) up to {0.5 / DEPTH_SCALE:.5f} m (min "
            f"{d[vanish].min():.2e} m) would be stored as 0 = 'no measurement' (is it in km?); set them to 0 "
            f"explicitly or rescale ({path})"
        )
    _imwrite(Path(path), stored.astype(np.uint16))


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit colour image as (H, W, 3) uint8 **RGB** (OpenCV's BGR is converted)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"could not read image (corrupt or not an image): {path}")
    if path.suffix.lower() in (".jpg", ".jpeg") and not _jpeg_has_end(path):
        raise ValueError(f"truncated JPEG (no end-of-image marker; OpenCV fills the missing part with grey): {path}")
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: expected an 8-bit colour image, got dtype {img.dtype}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def _jpeg_has_end(path: Path, window: int = 65536) -> bool:
    """Whether a JPEG file holds its end-of-image marker ``FF D9`` in its last part (a truncated one does not).

    Searches the last ``window`` bytes, at most the second half of the file (an embedded thumbnail ends near the
    start), so that data a camera appends after the image does not count as truncation. Inside the compressed
    data ``FF`` is always followed by ``00`` or a restart marker, so ``FF D9`` there is the real end.
    """
    size = path.stat().st_size
    n = min(window, size - size // 2)
    with open(path, "rb") as f:
        f.seek(size - n)
        return b"\xff\xd9" in f.read(n)


def write_rgb(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image (PNG or JPEG by suffix)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected an (H, W, 3) uint8 RGB image, got {rgb.dtype} with shape {rgb.shape}")
    _imwrite(Path(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


# ----------------------------------------------------------------------------- text files


def read_intrinsics(path: str | os.PathLike, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 3x3 intrinsics matrix (9 whitespace-separated numbers, any line layout).

    Args:
        image_size: optional ``(H, W)``: then the principal point must lie inside the image.

    Returns:
        (3, 3) float64 ``K``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"intrinsics file not found: {path}")
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{path}: intrinsics must be 9 numbers ({e})") from None
    if vals.size != 9:
        raise ValueError(f"{path}: expected 9 numbers (a 3x3 K), found {vals.size}")
    K = vals.reshape(3, 3)
    validate_intrinsics(K, name=str(path), image_size=image_size)
    return K


def write_intrinsics(path: str | os.PathLike, K: np.ndarray) -> None:
    """Write a 3x3 intrinsics matrix, one row per line, full precision."""
    K = np.asarray(K, dtype=np.float64)
    validate_intrinsics(K)
    with atomic_write(path) as tmp:
        np.savetxt(tmp, K, fmt="%.10g")


def read_tum_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: lines ``timestamp tx ty tz qx qy qz qw``; ``#`` lines are comments.

    Returns:
        ``(timestamps (N,) float64, poses (N, 4, 4) float64)``, poses camera-to-world (``T_world_cam``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pose file not found: {path}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: not a number in {line!r}") from None
    a = np.array(rows, dtype=np.float64).reshape(-1, 8)
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: NaN or inf in poses")
    qn = np.linalg.norm(a[:, 4:], axis=1)
    bad = np.flatnonzero(np.abs(qn - 1) > 1e-3)
    if bad.size:
        raise ValueError(f"{path}: quaternion on pose line {bad[0] + 1} has norm {qn[bad[0]]:.4f}, expected 1")
    q = torch.from_numpy(a[:, 4:])
    poses = make_pose(quaternion_to_matrix(q), torch.from_numpy(a[:, 1:4])).numpy()
    return a[:, 0].copy(), poses


def write_tum_poses(path: str | os.PathLike, poses: np.ndarray, timestamps: np.ndarray | None = None) -> None:
    """Write (N, 4, 4) camera-to-world poses as a TUM trajectory (timestamps default to 0, 1, 2, ...)."""
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected (N, 4, 4), got {P.shape}")
    ts = np.arange(len(P), dtype=np.float64) if timestamps is None else np.asarray(timestamps, dtype=np.float64)
    if ts.shape != (len(P),):
        raise ValueError(f"timestamps: expected shape ({len(P)},), got {ts.shape}")
    R = P[:, :3, :3]
    if not np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-5):
        raise ValueError("poses: rotation blocks are not orthonormal")
    if (np.linalg.det(R) < 0).any():
        raise ValueError("poses: rotation blocks have determinant -1 (a reflection, not a rotation)")
    q = matrix_to_quaternion(torch.from_numpy(R)).numpy()
    rows = np.concatenate([ts[:, None], P[:, :3, 3], q], axis=1)
    with atomic_write(path) as tmp:
        with open(tmp, "w") as f:
            f.write("# timestamp tx ty tz qx qy qz qw (camera-to-world, metres)\n")
            np.savetxt(f, rows, fmt="%.9f")


# ----------------------------------------------------------------------------- sequence folders


@dataclass
class Frame:
    """One frame of a sequence folder (NumPy arrays, I/O convention)."""

    rgb: np.ndarray  # (H, W, 3) uint8 RGB
    sparse: np.ndarray  # (H, W) float32 metres, 0 = none
    gt: np.ndarray | None  # (H, W) float32 metres or None
    stem: str
    index: int


def _stems(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """Frame stem -> file for the files of ``folder`` with one of ``suffixes``; two files with one stem
    (``0001.png`` and ``0001.jpg``) are an error, never a silent choice."""
    stems: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in suffixes and not p.name.startswith("."):
            if p.stem in stems:
                raise ValueError(f"{folder}: {stems[p.stem].name} and {p.name} are both frame {p.stem!r}; "
                                 "keep one of them")
            stems[p.stem] = p
    return stems


def _stem_mismatch(name_a: str, a: dict, name_b: str, b: dict) -> str:
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    msg = []
    if only_a:
        msg.append(f"{len(only_a)} frame(s) in {name_a}/ missing from {name_b}/: {only_a[:5]}")
    if only_b:
        msg.append(f"{len(only_b)} frame(s) in {name_b}/ missing from {name_a}/: {only_b[:5]}")
    return "; ".join(msg)


class SequenceFolder:
    """A sequence folder opened for reading. Use :func:`read_sequence`.

    Attributes:
        root: the folder.
        K: (3, 3) float64 intrinsics for ``image_size``.
        image_size: ``(H, W)`` of every frame.
        stems: frame stems in order.
        poses: (N, 4, 4) camera-to-world (``T_world_cam``) or ``None``.
        timestamps: (N,) or ``None``.
        has_gt: whether ``gt/`` exists.
    """

    def __init__(self, root: str | os.PathLike, lenient: bool = False):
        self.root = Path(root)
        self._lenient = bool(lenient)
        if not self.root.is_dir():
            raise FileNotFoundError(f"sequence folder not found: {self.root}")
        for sub in ("rgb", "sparse"):
            if not (self.root / sub).is_dir():
                raise FileNotFoundError(f"{self.root}: missing folder {sub}/ "
                                        "(a sequence folder holds rgb/, sparse/, intrinsics.txt)")
        self._rgb = _stems(self.root / "rgb", IMAGE_SUFFIXES)
        self._sparse = _stems(self.root / "sparse", (".png",))
        if not self._rgb:
            raise ValueError(f"{self.root}/rgb: no images (.png, .jpg)")
        if set(self._rgb) != set(self._sparse):
            raise ValueError(f"{self.root}: stems differ between rgb/ and sparse/: "
                             + _stem_mismatch("rgb", self._rgb, "sparse", self._sparse))
        self._gt = None
        if (self.root / "gt").is_dir():
            self._gt = _stems(self.root / "gt", (".png",))
            if set(self._gt) != set(self._rgb):
                raise ValueError(f"{self.root}: stems differ between rgb/ and gt/: "
                                 + _stem_mismatch("rgb", self._rgb, "gt", self._gt))
        self.stems = sorted(self._rgb)
        self.image_size: tuple[int, int] = self._first_image_size()
        self.K = read_intrinsics(self.root / "intrinsics.txt", image_size=self.image_size)
        self.poses = self.timestamps = None
        if (self.root / "poses.txt").is_file():
            self.timestamps, self.poses = read_tum_poses(self.root / "poses.txt")
            if len(self.poses) != len(self.stems):
                raise ValueError(f"{self.root}/poses.txt has {len(self.poses)} poses but the sequence has "
                                 f"{len(self.stems)} frames")

    def _first_image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the first RGB frame; ``lenient``: of the first readable one (a damaged first frame is then
        named when it is read, e.g. by the trainer's scan); if none can be read, the first one's error."""
        first_error: ValueError | None = None
        for stem in self.stems if self._lenient else self.stems[:1]:
            try:
                return read_rgb(self._rgb[stem]).shape[:2]
            except ValueError as e:
                first_error = first_error or e
        raise first_error

    @property
    def has_gt(self) -> bool:
        return self._gt is not None

    @property
    def name(self) -> str:
        return self.root.name

    def __len__(self) -> int:
        return len(self.stems)

    def __iter__(self) -> Iterator[Frame]:
        return (self.frame(i) for i in range(len(self)))

    def __repr__(self) -> str:
        h, w = self.image_size
        return (f"SequenceFolder({str(self.root)!r}, frames={len(self)}, size={w}x{h}, "
                f"poses={self.poses is not None}, gt={self.has_gt})")

    def _check_size(self, arr: np.ndarray, path: Path) -> np.ndarray:
        if arr.shape[:2] != self.image_size:
            h, w = self.image_size
            raise ValueError(f"{path}: image is {arr.shape[1]}x{arr.shape[0]} but the sequence is {w}x{h}")
        return arr

    def frame(self, i: int) -> Frame:
        """Frame ``i`` (negative indices count from the end)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for a sequence of {n} frames")
        i %= n
        stem = self.stems[i]
        rgb = self._check_size(read_rgb(self._rgb[stem]), self._rgb[stem])
        sparse = self._check_size(read_depth_png(self._sparse[stem]), self._sparse[stem])
        gt = None if self._gt is None else self._check_size(read_depth_png(self._gt[stem]), self._gt[stem])
        return Frame(rgb=rgb, sparse=sparse, gt=gt, stem=stem, index=i)

    def pose(self, i: int) -> np.ndarray:
        """Camera-to-world pose of frame ``i`` (4, 4); an error when the folder has no poses.txt."""
        if self.poses is None:
            raise ValueError(f"{self.root}: no poses.txt")
        return self.poses[i]


def read_sequence(path: str | os.PathLike, lenient: bool = False) -> SequenceFolder:
    """Open a sequence folder, checking layout, stems, intrinsics, image size and pose count.

    ``lenient``: a damaged first RGB frame does not stop the folder from opening (the image size comes from the
    first readable frame; the damaged one raises when it is read); by default it is an error here.
    """
    return SequenceFolder(path, lenient=lenient)


class SequenceWriter:
    """Write a sequence folder frame by frame (streaming, so data preparation needs little memory).

    >>> w = SequenceWriter(root, K)            # doctest: +SKIP
    >>> w.add(rgb, sparse, gt=gt, pose=T_w_c)  # doctest: +SKIP
    >>> w.close()                              # writes poses.txt  # doctest: +SKIP
    """

    def __init__(self, root: str | os.PathLike, K: np.ndarray, suffix: str = ".png"):
        self.root = Path(root)
        self.K = np.asarray(K, dtype=np.float64)
        validate_intrinsics(self.K)
        if suffix not in IMAGE_SUFFIXES:
            raise ValueError(f"suffix: expected one of {IMAGE_SUFFIXES}, got {suffix!r}")
        self.suffix = suffix
        self.count = 0
        self.image_size: tuple[int, int] | None = None
        self._poses: list[np.ndarray] = []
        self._timestamps: list[float] = []
        self._with_gt: bool | None = None
        for sub in ("rgb", "sparse"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        write_intrinsics(self.root / "intrinsics.txt", self.K)

    def add(self, rgb: np.ndarray, sparse: np.ndarray, gt: np.ndarray | None = None,
            pose: np.ndarray | None = None, timestamp: float | None = None) -> str:
        """Append one frame; returns its stem (``000000``, ``000001``, ...)."""
        rgb, sparse = np.asarray(rgb), np.asarray(sparse)
        if self.image_size is None:
            self.image_size = rgb.shape[:2]
            validate_intrinsics(self.K, image_size=self.image_size)
        for name, arr in (("rgb", rgb), ("sparse", sparse), ("gt", gt)):
            if arr is not None and np.asarray(arr).shape[:2] != self.image_size:
                raise ValueError(f"{name}: shape {np.asarray(arr).shape} does not match the sequence size "
                                 f"{self.image_size}")
        if self._with_gt is None:
            self._with_gt = gt is not None
        if self._with_gt != (gt is not None):
            raise ValueError("gt: give it for every frame or for none")
        if (pose is None) != (not self._poses) and self.count > 0:
            raise ValueError("pose: give it for every frame or for none")
        stem = f"{self.count:06d}"
        write_rgb(self.root / "rgb" / f"{stem}{self.suffix}", rgb)
        write_depth_png(self.root / "sparse" / f"{stem}.png", sparse)
        if gt is not None:
            write_depth_png(self.root / "gt" / f"{stem}.png", gt)
        if pose is not None:
            self._poses.append(np.asarray(pose, dtype=np.float64))
            self._timestamps.append(float(self.count if timestamp is None else timestamp))
        self.count += 1
        return stem

    def close(self) -> Path:
        """Write ``poses.txt`` (if poses were given) and return the folder."""
        if self._poses:
            write_tum_poses(self.root / "poses.txt", np.stack(self._poses), np.array(self._timestamps))
        return self.root

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


def write_sequence(root: str | os.PathLike, K: np.ndarray, rgbs, sparses, gts=None, poses=None,
                   timestamps=None) -> Path:
    """Write a whole sequence folder from lists of frames (see :class:`SequenceWriter`)."""
    n = len(rgbs)
    if len(sparses) != n or (gts is not None and len(gts) != n) or (poses is not None and len(poses) != n):
        raise ValueError("write_sequence: rgbs, sparses, gts and poses must have the same length")
    with SequenceWriter(root, K) as w:
        for i in range(n):
            w.add(rgbs[i], sparses[i], None if gts is None else gts[i], None if poses is None else poses[i],
                  None if timestamps is None else timestamps[i])
    return Path(root)


def find_sequences(root: str | os.PathLike) -> list[Path]:
    """All sequence folders at or below ``root`` (folders holding ``intrinsics.txt`` and ``rgb/``), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"data folder not found: {root}")
    found = sorted(p.parent for p in root.rglob("intrinsics.txt") if (p.parent / "rgb").is_dir())
    return found
