"""NYU Depth v2 (Silberman et al., ECCV 2012): the official files, the evaluation protocol and a converter.

* ``nyu_depth_v2_labeled.mat`` -- MATLAB v7.3, i.e. HDF5: :func:`read_nyuv2_labeled`. MATLAB stores
  arrays column-major, so HDF5 sees every axis reversed: ``images`` (480x640x3x1449 in MATLAB) is
  ``(1449, 3, 640, 480)`` and ``depths`` is ``(1449, 640, 480)``. Reading ``images[i]`` as if it were
  ``(H, W, 3)`` is the classic bug (a transposed, channel-scrambled image); we transpose back.
* ``splits.mat`` -- MATLAB v5 (not HDF5): :func:`read_nyuv2_split` (``testNdxs``: 654 1-based indices) with
  :func:`selfdeco_lite.datasets.mat5.read_mat5`. A plain-text list works too.
* The evaluation protocol: :func:`nyuv2_protocol` (240x320 resize + 228x304 centre crop, intrinsics
  adjusted) or the native 480x640.
* Ma and Karaman's sparse-to-dense HDF5 archive (``nyudepthv2/{train,val}/<scene>/NNNNN.h5``, keys
  ``rgb`` (3, H, W) uint8 and ``depth`` (H, W) metres): :func:`read_nyuv2_h5`, :func:`convert_nyuv2_h5`.

Notebook: 08_evaluation_nyuv2_kitti (section "NYUv2").
"""

from __future__ import annotations

import json
import os
import re
import struct
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from .. import io
from ..geometry import crop_intrinsics, resize_intrinsics, sample_sparse
from ..utils import progress_bar
from .mat5 import read_mat5

__all__ = [
    "NYU_K", "NYU_SIZE", "NYU_RESIZE", "NYU_CROP", "NYU_MAX_DEPTH", "NYU_NUM_LABELED", "NYU_NUM_TEST",
    "read_nyuv2_labeled", "nyuv2_labeled_count", "write_nyuv2_labeled", "read_nyuv2_split",
    "nyuv2_protocol", "nyuv2_sample_seed", "read_nyuv2_h5", "convert_nyuv2_h5",
]

# ----------------------------------------------------------------------------- NYUv2 constants

NYU_K = np.array([[518.8579, 0.0, 325.5824], [0.0, 519.4696, 253.7362], [0.0, 0.0, 1.0]])
"""Colour-camera intrinsics of NYU Depth v2 at 480x640 (the toolbox's ``camera_params.m``: fx_rgb,
fy_rgb, cx_rgb, cy_rgb). Used as published, as the literature does; the toolbox projects with MATLAB's
1-based pixel grid, so the principal point may be 1 px off our 0-based convention -- irrelevant for
evaluation, small for training."""
NYU_SIZE = (480, 640)
NYU_RESIZE = (240, 320)
NYU_CROP = (228, 304)
NYU_MAX_DEPTH = 10.0
"""The evaluation cap (metres) on ground truth and predictions."""
NYU_NUM_LABELED = 1449
NYU_NUM_TEST = 654


# ----------------------------------------------------------------------------- NYUv2 labeled .mat (v7.3)


def _open_h5(path: str | os.PathLike):
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"NYUv2 labeled file not found: {path}")
    if not h5py.is_hdf5(path):
        head = path.read_bytes()[:20] if path.stat().st_size else b""
        hint = " (this is a MATLAB v5 file; the labeled file is v7.3 = HDF5)" if head.startswith(b"MATLAB 5.0") else ""
        raise ValueError(f"{path}: not an HDF5 / MATLAB v7.3 file{hint}")
    f = h5py.File(path, "r")
    for key in ("images", "depths"):
        if key not in f:
            f.close()
            raise ValueError(f"{path}: no dataset {key!r}; is this nyu_depth_v2_labeled.mat?")
    imgs, deps = f["images"], f["depths"]
    if imgs.ndim != 4 or imgs.shape[1] != 3 or deps.ndim != 3 or deps.shape[0] != imgs.shape[0] \
            or deps.shape[1:] != imgs.shape[2:]:
        msg = f"got {imgs.shape} and {deps.shape}"
        f.close()
        raise ValueError(f"{path}: expected images (N, 3, W, H) and depths (N, W, H) as MATLAB writes them, {msg}")
    return f


def nyuv2_labeled_count(path: str | os.PathLike) -> int:
    """Number of images in a labeled ``.mat`` (1449 in the official file)."""
    with _open_h5(path) as f:
        return int(f["images"].shape[0])


def read_nyuv2_labeled(path: str | os.PathLike, indices: Sequence[int] | None = None) -> Iterator[dict]:
    """Iterate over images of ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3 / HDF5, read with h5py).

    Args:
        path: the ``.mat`` file.
        indices: **0-based** image indices (default: all, in order). The official split file is 1-based;
            :func:`read_nyuv2_split` converts.

    Yields:
        ``{"index": int, "rgb": (480, 640, 3) uint8, "depth": (480, 640) float32 metres}``.

    Convention: HDF5 holds ``images`` as ``(N, 3, W, H)`` and ``depths`` as ``(N, W, H)`` (MATLAB's
    column-major axes reversed); ``rgb = images[i].transpose(2, 1, 0)``, ``depth = depths[i].T``.
    """
    with _open_h5(path) as f:
        imgs, deps = f["images"], f["depths"]
        n = imgs.shape[0]
        for i in range(n) if indices is None else indices:
            i = int(i)
            if not 0 <= i < n:
                raise IndexError(f"indices: {i} is out of range for {n} images (indices are 0-based)")
            rgb = np.ascontiguousarray(np.asarray(imgs[i]).transpose(2, 1, 0)).astype(np.uint8)
            depth = np.ascontiguousarray(np.asarray(deps[i]).T).astype(np.float32)
            yield {"index": i, "rgb": rgb, "depth": depth}


def _matlab_userblock() -> bytes:
    text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created by: selfdeco_lite, HDF5 schema 1.00 ."
    return text.ljust(116, b" ") + b" " * 8 + struct.pack("<H", 0x0200) + b"IM"


def write_nyuv2_labeled(path: str | os.PathLike, rgbs: Sequence[np.ndarray], depths: Sequence[np.ndarray]) -> Path:
    """Write a (tiny) file in exactly the layout of ``nyu_depth_v2_labeled.mat``, for tests and notebooks.

    A 512-byte MATLAB user block, then HDF5 datasets ``images`` (N, 3, W, H) uint8 and ``depths``
    (N, W, H) float32 with MATLAB's class attributes -- what MATLAB's ``save -v7.3`` produces for
    ``images`` (H x W x 3 x N) and ``depths`` (H x W x N).
    """
    import h5py

    rgb = np.stack([np.asarray(r) for r in rgbs])
    dep = np.stack([np.asarray(d, dtype=np.float32) for d in depths])
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8 or dep.shape != rgb.shape[:3]:
        raise ValueError(f"rgbs: expected (H, W, 3) uint8 images and depths (H, W) of the same size, "
                         f"got {rgb.shape} {rgb.dtype} and {dep.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with io.atomic_write(path) as tmp:
        with h5py.File(tmp, "w", userblock_size=512) as f:
            d = f.create_dataset("images", data=rgb.transpose(0, 3, 2, 1))
            d.attrs["MATLAB_class"] = np.bytes_("uint8")
            d = f.create_dataset("depths", data=dep.transpose(0, 2, 1))
            d.attrs["MATLAB_class"] = np.bytes_("single")
        with open(tmp, "r+b") as fh:
            fh.write(_matlab_userblock())
    return path


# ----------------------------------------------------------------------------- splits.mat


def _as_indices(values: np.ndarray, where: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0 or not np.all(np.isfinite(v)) or not np.all(v == np.round(v)) or v.min() < 1:
        raise ValueError(f"{where}: expected positive integer (1-based) image indices")
    idx = v.astype(np.int64) - 1
    if np.unique(idx).size != idx.size:
        raise ValueError(f"{where}: duplicate indices")
    return idx


def read_nyuv2_split(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The official NYUv2 train/test split as **0-based** indices into the labeled file.

    Args:
        path: ``splits.mat`` (MATLAB v5 with ``trainNdxs`` (795) and ``testNdxs`` (654), 1-based) or a
            text file of whitespace-separated 1-based test indices (``#`` starts a comment).

    Returns:
        ``{"test": (654,) int64}``, plus ``"train"`` when the file has it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"NYUv2 split file not found: {path}")
    if path.read_bytes()[:6] == b"MATLAB":
        mat = read_mat5(path)
        if "testNdxs" not in mat:
            raise ValueError(f"{path}: no variable 'testNdxs' (found {sorted(mat)})")
        out = {"test": _as_indices(mat["testNdxs"], f"{path}:testNdxs")}
        if "trainNdxs" in mat:
            out["train"] = _as_indices(mat["trainNdxs"], f"{path}:trainNdxs")
        return out
    text = "\n".join(line.split("#", 1)[0] for line in path.read_text().splitlines())
    try:
        vals = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: expected whitespace-separated 1-based image indices") from None
    return {"test": _as_indices(vals, str(path))}


# ----------------------------------------------------------------------------- NYUv2 protocol


def nyuv2_protocol(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray = NYU_K, size: str = "crop"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bring a labeled NYUv2 frame to the evaluation geometry.

    ``size="crop"`` (Ma and Karaman; the usual NYUv2 depth-completion protocol): resize to 240x320
    (colour: area average; depth: nearest, so no depth is ever mixed across an edge), then a 228x304
    centre crop (6 rows and 8 columns off each side). ``K`` follows exactly:
    ``K' = crop(resize(K, 480x640 -> 240x320), top=6, left=8)``, with the pixel-centre resize
    ``c' = s (c + 0.5) - 0.5`` (NLSPN writes ``c/2 - 8``: 0.25 px apart). ``size="native"``: unchanged
    480x640 (the resolution the paper trains at).

    Args:
        rgb: (H, W, 3) uint8; depth: (H, W) metres; K: (3, 3) for (H, W).

    Returns:
        ``(rgb, depth, K)`` at the protocol size.

    Convention: nearest-neighbour depth takes source pixel ``2x`` for target ``x`` (cv2), i.e. sits
    0.5 px from the exact centre ``2x + 0.5`` -- the unavoidable cost of never interpolating depth.
    """
    rgb, depth = np.asarray(rgb), np.asarray(depth, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError("rgb/depth: expected (H, W, 3) and (H, W) of the same size, "
                         f"got {rgb.shape} and {depth.shape}")
    if size == "native":
        return rgb.copy(), depth.copy(), np.array(K, dtype=np.float64)
    if size != "crop":
        raise ValueError(f"size: expected 'crop' (228x304) or 'native' (480x640), got {size!r}")
    (h, w), (rh, rw), (ch, cw) = depth.shape, NYU_RESIZE, NYU_CROP
    rgb_r = cv2.resize(rgb, (rw, rh), interpolation=cv2.INTER_AREA)
    depth_r = cv2.resize(depth, (rw, rh), interpolation=cv2.INTER_NEAREST)
    top, left = (rh - ch) // 2, (rw - cw) // 2
    K2 = crop_intrinsics(resize_intrinsics(np.asarray(K, dtype=np.float64), (h, w), (rh, rw)), top, left)
    return (np.ascontiguousarray(rgb_r[top:top + ch, left:left + cw]),
            np.ascontiguousarray(depth_r[top:top + ch, left:left + cw]), K2)


def nyuv2_sample_seed(seed: int, index: int) -> np.random.Generator:
    """The generator for image ``index``'s sparse samples: ``default_rng([seed, index])``.

    Per image, so a subset or another order of the test set draws exactly the same points.
    """
    return np.random.default_rng([int(seed), int(index)])


# ----------------------------------------------------------------------------- sparse-to-dense HDF5


def read_nyuv2_h5(path: str | os.PathLike) -> dict:
    """One frame of Ma and Karaman's NYUv2 HDF5 archive: ``{"rgb": (H, W, 3) uint8, "depth": (H, W) float32}``.

    The file holds ``rgb`` as (3, H, W) uint8 and ``depth`` as (H, W) metres.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"HDF5 frame not found: {path}")
    with h5py.File(path, "r") as f:
        if "rgb" not in f or "depth" not in f:
            raise ValueError(f"{path}: expected datasets 'rgb' and 'depth', found {sorted(f)}")
        rgb, depth = np.asarray(f["rgb"]), np.asarray(f["depth"])
    if rgb.ndim != 3 or rgb.shape[0] != 3 or depth.shape != rgb.shape[1:]:
        raise ValueError(f"{path}: expected rgb (3, H, W) and depth (H, W), got {rgb.shape} and {depth.shape}")
    return {"rgb": np.ascontiguousarray(rgb.transpose(1, 2, 0)).astype(np.uint8),
            "depth": np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)}


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def convert_nyuv2_h5(src: str | os.PathLike, out: str | os.PathLike, split: str = "train", samples: int = 500,
                     seed: int = 0, size: str = "crop", scenes: Sequence[str] | None = None,
                     max_frames: int | None = None, progress: bool | None = None) -> list[Path]:
    """Convert the sparse-to-dense archive's scenes into sequence folders for self-supervised training.

    ``src/<split>/<scene>/*.h5`` -> ``out/<split>/<scene>/`` with ``rgb/``, ``sparse/`` (exactly
    ``samples`` uniform points of the depth within 10 m, seeded per scene and frame), ``gt/`` (the
    archive's depth, evaluation only), ``intrinsics.txt`` (:data:`NYU_K`, adjusted when ``size="crop"``)
    and ``source.json``. Frames keep the archive's file-name order, which is temporal (the archive
    holds a subsample of the raw videos, so neighbours are further apart than consecutive video
    frames; check the motion before relying on them as t-1, t+1); there are no poses.
    ``val/official`` holds the 654 test images, which are not a sequence. Scenes already converted with
    the same settings are skipped. ``size="crop"`` (default) is the evaluation protocol's 228x304 crop,
    so training and evaluation see the same density of points (500 points are 4.4x denser there than
    at 480x640, and unnormalised sparse convolutions respond to density); ``"native"`` keeps 480x640.

    Returns:
        The sequence folders, sorted.
    """
    src, out = Path(src), Path(out)
    root = src / split
    if not root.is_dir():
        raise FileNotFoundError(f"{root} not found: expected the extracted archive 'nyudepthv2/' "
                                f"with {split}/<scene>/*.h5")
    scene_dirs = sorted(p for p in root.iterdir() if p.is_dir() and (scenes is None or p.name in scenes))
    if not scene_dirs:
        raise ValueError(f"{root}: no scene folders" + (f" named {list(scenes)}" if scenes else ""))
    settings = {"source": "sparse-to-dense HDF5 (Ma and Karaman)", "samples": int(samples), "seed": int(seed),
                "size": size, "max_depth": NYU_MAX_DEPTH, "max_frames": max_frames}
    written = []
    for scene in progress_bar(scene_dirs, desc=f"NYUv2 {split} scenes", enabled=progress):
        files = sorted(scene.glob("*.h5"), key=_natural_key)[:max_frames]
        dst = out / split / scene.name
        meta = dst / "source.json"
        if meta.is_file() and json.loads(meta.read_text()).get("settings") == settings:
            written.append(dst)
            continue
        if not files:
            continue
        scene_id = zlib.crc32(scene.name.encode())
        writer = None
        for i, fpath in enumerate(files):
            fr = read_nyuv2_h5(fpath)
            rgb, depth, K = nyuv2_protocol(fr["rgb"], fr["depth"], NYU_K, size=size)
            capped = np.where(depth <= NYU_MAX_DEPTH, depth, 0.0)
            n = min(int(samples), int((capped > 0).sum()))
            sparse = sample_sparse(capped, n, np.random.default_rng([int(seed), scene_id, i]))
            if writer is None:
                writer = io.SequenceWriter(dst, K)
            writer.add(rgb, sparse, gt=depth)
        writer.close()
        with io.atomic_write(meta) as tmp:
            tmp.write_text(json.dumps({"settings": settings, "files": [f.name for f in files]}, indent=1))
        written.append(dst)
    return written
