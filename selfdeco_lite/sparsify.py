"""Sparse-depth patterns read off ground truth: a virtual multi-beam LiDAR or uniform samples.

Any sequence folder with ``gt/`` (synthetic, converted NYUv2/KITTI, a user's own RGB-D recordings) can be
given the sparse input of another sensor: :func:`lidar_pattern` keeps the ground-truth pixels a LiDAR at the
camera centre would hit, :func:`uniform_pattern` keeps N uniformly drawn ones (the NYUv2 protocol), and
:func:`sparsify_sequence` / :func:`sparsify_dataset` write the result as new sequence folders with the same
rgb, gt, intrinsics and poses and a ``SPARSIFY.json`` saying how the sparse maps were made.

Conventions (``docs/conventions.md``):

* Depth in metres, float32, 0 = no measurement; arrays ``(H, W)``.
* Camera frame OpenCV (x right, y down, z forward); pixel ``(u, v)`` = (column, row), the centre of the
  top-left pixel is ``(0, 0)``.
* Elevation ``theta`` in degrees, positive above the optical axis (towards -y).

Notebook: 01_lidar_projection.
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from . import io
from .config import PATTERNS
from .geometry import sample_sparse, validate_intrinsics
from .utils import progress_bar

__all__ = ["PATTERNS", "SPARSIFY_FILE", "KITTI_ELEVATION", "beam_elevations", "lidar_beam_rows", "lidar_pattern",
           "uniform_pattern", "frame_rng", "sparsify_sequence", "sparsify_dataset"]

SPARSIFY_FILE = "SPARSIFY.json"
"""Written into every output sequence folder: the pattern, its parameters and points per frame."""
KITTI_ELEVATION = (-25.0, 3.0)
"""A KITTI-like vertical field of view in degrees (the Velodyne HDL-64E covers about +2 to -24.9 degrees);
use it with ``beams=64``. Only parameters: the KITTI LiDAR sits above and behind the camera, this one at it."""

_WRITTEN = ("rgb", "sparse", "gt", "intrinsics.txt", "poses.txt", SPARSIFY_FILE)


# ----------------------------------------------------------------------------- validation


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    return int(value)


def _check_gt(gt: np.ndarray) -> np.ndarray:
    g = np.asarray(gt)
    if g.ndim != 2 or not np.issubdtype(g.dtype, np.floating):
        raise ValueError(f"gt: expected an (H, W) float depth map in metres, got {g.dtype} with shape {g.shape}")
    return g


def _check_K(K: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    k = np.asarray(K, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"K: expected a (3, 3) intrinsics matrix, got shape {k.shape}")
    validate_intrinsics(k, "K", image_size=image_size)
    if k[0, 1] != 0:
        raise ValueError(f"K: the beam rows assume zero skew, got K[0, 1] = {k[0, 1]}")
    return k


def beam_elevations(beams: int, elevation: tuple[float, float]) -> np.ndarray:
    """Elevations of ``beams`` beams evenly spaced from ``elevation[0]`` to ``elevation[1]``, both included.

    Args:
        beams: number of beams, >= 1 (one beam needs ``elevation[0] == elevation[1]``: no silent choice).
        elevation: ``(lo, hi)`` degrees, ``-90 < lo <= hi < 90``.

    Returns:
        (beams,) float64 degrees, ascending.

    >>> beam_elevations(16, (-31.0, -1.0))[:3].tolist()
    [-31.0, -29.0, -27.0]
    """
    beams = _check_int("beams", beams, 1)
    lo, hi = (float(e) for e in elevation)
    if not (-90 < lo <= hi < 90):
        raise ValueError(f"elevation: expected -90 < lo <= hi < 90 degrees, got {tuple(elevation)}")
    if beams == 1 and lo != hi:
        raise ValueError(f"elevation: one beam needs lo == hi, got {tuple(elevation)}")
    return np.linspace(lo, hi, beams)


# ----------------------------------------------------------------------------- patterns


def lidar_beam_rows(K: np.ndarray, image_size: tuple[int, int], elevations_deg: Sequence[float],
                    column_step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Pixels hit by a virtual multi-beam LiDAR at the camera centre, with the camera's axes.

    A beam at elevation ``theta`` sweeps the cone of rays of constant elevation. The ray of pixel ``(u, v)``
    is ``(x, y, z) = ((u - c_x)/f_x, (v - c_y)/f_y, 1) z``; its elevation is given by
    ``tan theta = -y / sqrt(x^2 + z^2)``, so

    .. math:: -\\frac{v - c_y}{f_y} = \\tan\\theta \\sqrt{1 + \\left(\\frac{u - c_x}{f_x}\\right)^2}
              \\quad\\Longrightarrow\\quad
              v = c_y - f_y \\tan\\theta \\sqrt{1 + \\left(\\frac{u - c_x}{f_x}\\right)^2}

    (for ``z > 0`` the row is unique). Beams curve away from the horizon towards the image edges; a beam at
    ``theta = 0`` is the row ``c_y``. The row is rounded to the nearest pixel centre, ``floor(v + 0.5)``, as in
    :func:`selfdeco_lite.geometry.lidar_to_sparse_depth`.

    Args:
        K: (3, 3) intrinsics for ``image_size``, zero skew.
        image_size: ``(H, W)``.
        elevations_deg: beam elevations in degrees, each in (-90, 90), positive above the optical axis.
        column_step: sample the columns ``u = 0, column_step, 2 column_step, ...`` (an azimuth step of about
            ``column_step / f_x`` radians near the image centre).

    Returns:
        ``(u, v)``: (M,) int64 columns and rows, beam after beam in the order given; rows outside the image
        are dropped.

    Convention: pixel centres at integer coordinates, OpenCV camera frame, elevation positive = up (-y).
    """
    h, w = (int(s) for s in image_size)
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size: expected positive (H, W), got {image_size}")
    k = _check_K(K, (h, w))
    step = _check_int("column_step", column_step, 1)
    theta = np.asarray(elevations_deg, dtype=np.float64).reshape(-1)
    if not (np.abs(theta) < 90).all():
        raise ValueError(f"elevations_deg: expected degrees in (-90, 90), got {theta.tolist()}")
    u = np.arange(0, w, step)
    stretch = np.sqrt(1 + ((u - k[0, 2]) / k[0, 0]) ** 2)  # (U,)
    v = np.floor(k[1, 2] - k[1, 1] * np.tan(np.radians(theta))[:, None] * stretch + 0.5)  # (beams, U)
    uu = np.broadcast_to(u, v.shape)
    inside = (v >= 0) & (v < h)
    return uu[inside].astype(np.int64), v[inside].astype(np.int64)


def lidar_pattern(gt: np.ndarray, K: np.ndarray, beams: int = 16, elevation: tuple[float, float] = (-31.0, -1.0),
                  column_step: int = 2) -> np.ndarray:
    """Sparse depth of a virtual ``beams``-beam LiDAR at the camera centre, read off ground truth.

    .. math:: s(v, u) = g(v, u) \\text{ at the beam pixels of } :func:`lidar_beam_rows` \\text{ where } g > 0,
              \\text{ else } 0

    with the beams evenly spaced over ``elevation`` (:func:`beam_elevations`: 16 beams over -31..-1 degrees
    are 2 degrees apart). The defaults look down, as a LiDAR mounted above a robot's camera does; use
    ``beams=64, elevation=KITTI_ELEVATION`` for a KITTI-like pattern. The beams follow the camera: a camera
    pitched down sees them pitched down too. No parallax, so no occlusion artefacts of a real offset LiDAR.

    Args:
        gt: (H, W) depth in metres, 0 (or non-finite) = none.
        K: (3, 3) intrinsics for ``gt``'s size, zero skew.
        beams: number of beams, >= 1.
        elevation: ``(lo, hi)`` degrees, ``-90 < lo <= hi < 90``, positive above the optical axis.
        column_step: one point every ``column_step`` image columns per beam, >= 1.

    Returns:
        (H, W) float32 sparse depth in metres, 0 = none.
    """
    g = _check_gt(gt)
    theta = beam_elevations(beams, elevation)
    u, v = lidar_beam_rows(K, g.shape, theta, column_step)
    d = g[v, u]
    keep = np.isfinite(d) & (d > 0)
    out = np.zeros(g.shape, dtype=np.float32)
    out[v[keep], u[keep]] = d[keep]
    return out


def uniform_pattern(gt: np.ndarray, points: int = 500, seed: int | np.random.Generator = 0) -> np.ndarray:
    """Exactly ``points`` pixels drawn uniformly without replacement among the valid ground truth.

    The same draw as :func:`selfdeco_lite.geometry.sample_sparse` (the NYUv2 protocol): for a frame with at
    least ``points`` valid pixels the result equals ``sample_sparse(gt, points, seed)``. A frame with fewer
    valid pixels keeps **all** of them, without a warning (``sample_sparse`` raises there, as an evaluation
    protocol must); count ``(out > 0).sum()`` to know. :func:`sparsify_sequence` records such frames in its
    ``SPARSIFY.json``.

    Args:
        gt: (H, W) depth in metres, 0 (or non-finite) = none.
        points: number of samples, >= 1.
        seed: integer seed or a ``numpy.random.Generator``.

    Returns:
        (H, W) float32 sparse depth in metres with ``min(points, valid pixels)`` non-zero pixels.
    """
    g = _check_gt(gt)
    n = _check_int("points", points, 1)
    valid = int((np.isfinite(g) & (g > 0)).sum())
    return sample_sparse(g, min(n, valid), seed)


def frame_rng(seed: int, index: int, key: str = "") -> np.random.Generator:
    """The generator of frame ``index``'s uniform pattern: ``default_rng([seed, index])``, or
    ``default_rng([seed, crc32(key), index])`` with a sequence ``key``.

    Per frame, so a subset of the frames draws exactly the same points (as
    :func:`selfdeco_lite.datasets.nyuv2.nyuv2_sample_seed`); the key keeps two sequences of one dataset from
    drawing the same pixels.
    """
    entropy = [int(seed), int(index)] if not key else [int(seed), zlib.crc32(key.encode()), int(index)]
    return np.random.default_rng(entropy)


# ----------------------------------------------------------------------------- sequence folders


def _check_paths(src: Path, out: Path, overwrite: bool) -> None:
    """``out`` must not overlap ``src`` and must be absent or empty (or ``overwrite``)."""
    s, o = src.resolve(), out.resolve()
    if s == o or s in o.parents or o in s.parents:
        raise ValueError(f"out: {out} overlaps the source {src}; write the sparsified copy elsewhere")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"out: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"out: {out} exists and is not empty (pass overwrite=True / --overwrite to replace it)")


def _clear(out: Path) -> None:
    """Remove what a previous run wrote into ``out`` (only those names), so no stale frame survives."""
    for name in _WRITTEN:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _copy(src: Path, dst: Path) -> None:
    with io.atomic_write(dst) as tmp:
        shutil.copyfile(src, tmp)


def _files(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """Stem -> frame file of a folder the reader has already checked (one file per stem)."""
    return {p.stem: p for p in folder.iterdir() if p.suffix.lower() in suffixes and not p.name.startswith(".")}


def _pose_lines(text: str, keep: list[int]) -> str:
    """The comment lines and the ``keep``-th pose lines of a TUM file, bytes unchanged."""
    lines, i, keep = [], 0, set(keep)
    for line in text.splitlines(keepends=True):
        data = bool(line.strip()) and not line.lstrip().startswith("#")
        if not data or i in keep:
            lines.append(line)
        i += data
    return "".join(lines)


def _write_frames(seq: io.SequenceFolder, out: Path, idx: list[int], make: Callable[[np.ndarray, int], np.ndarray],
                  progress: bool | None) -> list[int]:
    """Copy frames ``idx``' rgb and gt files into ``out``, write ``make(gt, i)`` as their sparse depth; points
    per frame."""
    rgb_files, gt_files = _files(seq.root / "rgb", io.IMAGE_SUFFIXES), _files(seq.root / "gt", (".png",))
    counts = []
    for i in progress_bar(idx, desc=f"sparsify {seq.name}", enabled=progress):
        fr = seq.frame(i)
        sparse = make(fr.gt, i)
        _copy(rgb_files[fr.stem], out / "rgb" / rgb_files[fr.stem].name)
        _copy(gt_files[fr.stem], out / "gt" / f"{fr.stem}.png")
        io.write_depth_png(out / "sparse" / f"{fr.stem}.png", sparse)
        counts.append(int((sparse > 0).sum()))
    return counts


def _pattern_params(pattern: str, beams: int, elevation: tuple[float, float], column_step: int, points: int,
                    seed: int, key: str) -> dict:
    if pattern == "lidar":
        _check_int("column_step", column_step, 1)
        return {"beams": beams, "elevation_deg": [float(e) for e in elevation], "column_step": column_step,
                "beam_elevations_deg": [round(float(t), 6) for t in beam_elevations(beams, elevation)],
                "lidar_origin": "camera centre, camera axes"}
    if pattern == "uniform":
        _check_int("points", points, 1)
        return {"points": points, "seed": seed, "sequence_key": key,
                "frame_seed": "numpy.random.default_rng([seed, frame index] or [seed, crc32(sequence_key), "
                              "frame index])"}
    raise ValueError(f"pattern: expected one of {PATTERNS}, got {pattern!r}")


def sparsify_sequence(src: str | os.PathLike, out: str | os.PathLike, pattern: str = "lidar", *, beams: int = 16,
                      elevation: tuple[float, float] = (-31.0, -1.0), column_step: int = 2, points: int = 500,
                      seed: int = 0, frames: Iterable[int] | None = None, overwrite: bool = False,
                      sequence_key: str = "", progress: bool | None = None) -> Path:
    """Copy a sequence folder with ``gt/`` to ``out``, its ``sparse/`` replaced by a pattern read off ``gt``.

    ``out`` gets the source's rgb and gt files, ``intrinsics.txt`` and ``poses.txt`` (if present) copied
    byte for byte, ``sparse/`` from :func:`lidar_pattern` (``beams``, ``elevation``, ``column_step``) or
    :func:`uniform_pattern` (``points``, frame ``i`` seeded by :func:`frame_rng` ``(seed, i, sequence_key)``,
    so the result does not depend on which frames are written), and ``SPARSIFY.json``. Frames keep their
    stems. Other files (``meta.json``, pose caches, which depend on the sparse depth) are not copied. Every
    file is written atomically.

    Args:
        src: a sequence folder with ``gt/``.
        out: the new sequence folder; absent or empty unless ``overwrite`` (then what an earlier run wrote
            there -- rgb/, sparse/, gt/ and the text files -- is removed first). Must not overlap ``src``.
        pattern: ``"lidar"`` or ``"uniform"``.
        frames: indices of the source frames to write (default all; sorted, duplicates dropped).
        progress: ``False`` switches the progress bar off.

    Returns:
        ``out``.
    """
    src, out = Path(src), Path(out)
    params = _pattern_params(pattern, beams, elevation, column_step, points, seed, sequence_key)
    seq = io.read_sequence(src)
    if not seq.has_gt:
        raise FileNotFoundError(f"src: {src} has no gt/ folder; sparsify reads its patterns off ground truth")
    idx = list(range(len(seq))) if frames is None else sorted({int(i) for i in frames})
    if not idx or idx[0] < 0 or idx[-1] >= len(seq):
        raise ValueError(f"frames: expected indices in 0..{len(seq) - 1}, got {idx[:5]}{'...' if len(idx) > 5 else ''}")
    if pattern == "lidar":
        _check_K(seq.K, seq.image_size)
        make = lambda gt, i: lidar_pattern(gt, seq.K, beams, elevation, column_step)
    else:
        make = lambda gt, i: uniform_pattern(gt, points, frame_rng(seed, i, sequence_key))
    _check_paths(src, out, overwrite)
    _clear(out)
    counts = _write_frames(seq, out, idx, make, progress)
    _copy(src / "intrinsics.txt", out / "intrinsics.txt")
    if seq.poses is not None:
        with io.atomic_write(out / "poses.txt") as tmp:
            tmp.write_bytes(_pose_lines((src / "poses.txt").read_bytes().decode(), idx).encode())
    info = {"generator": "selfdeco_lite.sparsify", "source": str(src), "pattern": pattern, "params": params,
            "frames": len(idx), "source_frames": idx if frames is not None else "all",
            "points_per_frame": {"mean": float(np.mean(counts)), "min": min(counts), "max": max(counts)},
            "points": counts}
    if pattern == "uniform":
        info["frames_below_points"] = sum(c < points for c in counts)
    with io.atomic_write(out / SPARSIFY_FILE) as tmp:
        tmp.write_text(json.dumps(info, indent=2))
    return out


def sparsify_dataset(src_root: str | os.PathLike, out_root: str | os.PathLike, pattern: str = "lidar", *,
                     overwrite: bool = False, **kwargs) -> list[Path]:
    """:func:`sparsify_sequence` on every sequence folder at or below ``src_root``, same relative layout.

    All sources are opened and all outputs checked before anything is written. A ``src_root`` that is itself
    a sequence folder is written to ``out_root``. For ``uniform`` each sequence's relative path is its
    ``sequence_key``, so two sequences never draw the same pixels.

    Args:
        src_root: a sequence folder or a folder of them, each with ``gt/``.
        out_root: the output root; must not overlap ``src_root``.
        kwargs: the pattern parameters, ``frames`` and ``progress`` of :func:`sparsify_sequence`.

    Returns:
        The written sequence folders, sorted like :func:`selfdeco_lite.io.find_sequences`.
    """
    src_root, out_root = Path(src_root), Path(out_root)
    sources = io.find_sequences(src_root)
    if not sources:
        raise FileNotFoundError(f"src_root: no sequence folders (intrinsics.txt + rgb/) at or below {src_root}")
    _check_paths(src_root, out_root, overwrite=True)  # overlap only; each output is checked below
    for s in sources:
        if not io.read_sequence(s).has_gt:
            raise FileNotFoundError(f"src_root: {s} has no gt/ folder; sparsify reads its patterns off ground truth")
        _check_paths(s, out_root / s.relative_to(src_root), overwrite)
    rels = [s.relative_to(src_root) for s in sources]
    return [sparsify_sequence(s, out_root / rel, pattern, overwrite=overwrite,
                              sequence_key="" if rel == Path(".") else rel.as_posix(), **kwargs)
            for s, rel in zip(sources, rels)]
