"""KITTI: raw Velodyne scans and calibration, and the depth-completion benchmark's files (Uhrig et al., 3DV 2017).

* Raw drives: :func:`read_kitti_velodyne` (``.bin`` float32 ``x, y, z, reflectance``) and
  :func:`read_kitti_calib` (``calib_cam_to_cam.txt`` + ``calib_velo_to_cam.txt`` -> :class:`KittiCalib`).
* ``depth_selection/val_selection_cropped/{image,velodyne_raw,groundtruth_depth,intrinsics}``:
  :func:`list_kitti_val_selection`, :func:`read_kitti_selection_frame`.
* Raw synced drives + ``data_depth_annotated`` + ``data_depth_velodyne``: :func:`list_kitti_dc_drives`,
  :func:`convert_kitti_drive` (to sequence folders).

Notebook: 01_lidar_projection (a real scan), 08_evaluation_nyuv2_kitti (the benchmark).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io
from ..geometry import validate_intrinsics
from ..utils import progress_bar

__all__ = [
    "read_kitti_velodyne", "read_kitti_calib", "KittiCalib",
    "KittiSelectionFrame", "kitti_selection_filename", "find_kitti_val_selection", "list_kitti_val_selection",
    "read_kitti_selection_frame", "list_kitti_dc_drives", "convert_kitti_drive",
]

# ----------------------------------------------------------------------------- KITTI raw


def read_kitti_velodyne(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI Velodyne scan (``.bin``: float32 records ``x, y, z, reflectance``).

    Returns:
        (N, 4) float32; x, y, z in metres in the Velodyne frame (x forward, y left, z up).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"velodyne scan not found: {path}")
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise ValueError(f"{path}: {raw.size} float32 values is not a multiple of 4 (x, y, z, reflectance); "
                         "truncated file?")
    return raw.reshape(-1, 4)


def _read_calib_file(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"KITTI calibration file not found: {path}")
    out = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array(value.split(), dtype=np.float64)
        except ValueError:
            pass  # e.g. calib_time
    return out


def _need(calib: dict, key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib or calib[key].size != size:
        raise ValueError(f"{path}: missing or malformed entry {key!r} (expected {size} numbers)")
    return calib[key]


@dataclass
class KittiCalib:
    """Rectified camera-2 calibration of a KITTI raw drive."""

    K: np.ndarray  # (3, 3) rectified camera-2 intrinsics (P_rect_02[:, :3])
    T_cam2_velo: np.ndarray  # (4, 4) Velodyne -> rectified camera 2
    image_size: tuple[int, int]  # (H, W) of the rectified images (S_rect_02)


def read_kitti_calib(cam_to_cam_file: str | os.PathLike, velo_to_cam_file: str | os.PathLike,
                     camera: int = 2) -> KittiCalib:
    """Intrinsics and LiDAR extrinsics of a rectified KITTI camera (default: camera 2, left colour).

    KITTI projects a Velodyne point by ``x = P_rect_0c @ R_rect_00 @ T_cam0_velo @ X``. With
    ``P_rect_0c = K [I | t]`` (``t = K^{-1} P[:, 3]``, the baseline from rectified camera 0) this is
    ``x = K @ (T_camc_velo @ X)[:3]`` with ``T_camc_velo = [I | t] @ R_rect_00 @ T_cam0_velo``.

    Args:
        cam_to_cam_file: ``calib_cam_to_cam.txt`` of the drive's date.
        velo_to_cam_file: ``calib_velo_to_cam.txt``.
        camera: 2 or 3 (colour), or 0/1 (grey).
    """
    p1, p2 = Path(cam_to_cam_file), Path(velo_to_cam_file)
    c2c, v2c = _read_calib_file(p1), _read_calib_file(p2)
    P = _need(c2c, f"P_rect_0{camera}", 12, p1).reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _need(c2c, "R_rect_00", 9, p1).reshape(3, 3)
    size = _need(c2c, f"S_rect_0{camera}", 2, p1)
    T_cam0_velo = np.eye(4)
    T_cam0_velo[:3, :3] = _need(v2c, "R", 9, p2).reshape(3, 3)
    T_cam0_velo[:3, 3] = _need(v2c, "T", 3, p2)
    K = P[:, :3].copy()
    validate_intrinsics(K, name=f"{p1}:P_rect_0{camera}")
    T_baseline = np.eye(4)
    T_baseline[:3, 3] = np.linalg.solve(K, P[:, 3])
    return KittiCalib(K=K, T_cam2_velo=T_baseline @ R_rect @ T_cam0_velo, image_size=(int(size[1]), int(size[0])))


# ----------------------------------------------------------------------------- KITTI val_selection_cropped

_SEL_RE = re.compile(r"^(?P<drive>\d{4}_\d{2}_\d{2}_drive_\d{4}_sync)_(?P<kind>image|velodyne_raw|groundtruth_depth)_"
                     r"(?P<frame>\d{10})_(?P<cam>image_0[23])\.(?P<ext>png|txt)$")
_SEL_DIRS = {"image": ("image", "png"), "velodyne_raw": ("velodyne_raw", "png"),
             "groundtruth_depth": ("groundtruth_depth", "png"), "intrinsics": ("image", "txt")}


@dataclass(frozen=True)
class KittiSelectionFrame:
    """One frame of ``val_selection_cropped`` and its four files."""

    drive: str  # e.g. "2011_09_26_drive_0002_sync"
    frame: int  # raw frame number, e.g. 5
    camera: str  # "image_02" or "image_03"
    image: Path
    velodyne_raw: Path
    groundtruth_depth: Path
    intrinsics: Path

    @property
    def name(self) -> str:
        """``<drive>_<frame:010d>_<camera>``, unique within the selection."""
        return f"{self.drive}_{self.frame:010d}_{self.camera}"


def kitti_selection_filename(drive: str, frame: int, camera: str, kind: str) -> str:
    """The official file name, e.g. ``("2011_09_26_drive_0002_sync", 5, "image_02", "velodyne_raw")`` ->
    ``2011_09_26_drive_0002_sync_velodyne_raw_0000000005_image_02.png``; ``kind="intrinsics"`` gives the
    ``.txt`` named after the image."""
    if kind not in _SEL_DIRS:
        raise ValueError(f"kind: expected one of {sorted(_SEL_DIRS)}, got {kind!r}")
    word, ext = _SEL_DIRS[kind]
    return f"{drive}_{word}_{int(frame):010d}_{camera}.{ext}"


def find_kitti_val_selection(root: str | os.PathLike) -> Path:
    """``root`` itself, ``root/val_selection_cropped`` or ``root/depth_selection/val_selection_cropped``."""
    root = Path(root)
    for cand in (root, root / "val_selection_cropped", root / "depth_selection" / "val_selection_cropped"):
        if all((cand / d).is_dir() for d in _SEL_DIRS):
            return cand
    raise FileNotFoundError(f"{root}: no val_selection_cropped/ with {sorted(_SEL_DIRS)} folders "
                            "(from data_depth_selection.zip) at or below it")


def list_kitti_val_selection(root: str | os.PathLike) -> list[KittiSelectionFrame]:
    """All frames of ``val_selection_cropped`` (1000 in the official release), sorted by name.

    Files are matched through their official names; a frame missing any of its four files is an error
    naming it, and files with other names are an error too (so nothing is silently skipped).
    """
    sel = find_kitti_val_selection(root)
    found: dict[tuple[str, int, str], dict[str, Path]] = {}
    for sub, (word, ext) in _SEL_DIRS.items():
        for p in sorted((sel / sub).iterdir()):
            if p.name.startswith("."):
                continue
            m = _SEL_RE.match(p.name)
            if not m or m["kind"] != word or m["ext"] != ext:
                raise ValueError(f"{p}: not an official {sub}/ file name (expected e.g. "
                                 f"{kitti_selection_filename('2011_09_26_drive_0002_sync', 5, 'image_02', sub)})")
            found.setdefault((m["drive"], int(m["frame"]), m["cam"]), {})[sub] = p
    incomplete = [(k, sorted(set(_SEL_DIRS) - set(v))) for k, v in sorted(found.items()) if len(v) != len(_SEL_DIRS)]
    if incomplete:
        (drive, frame, cam), missing = incomplete[0]
        raise ValueError(f"{sel}: {len(incomplete)} frame(s) lack files, e.g. {drive} frame {frame} {cam} "
                         f"has no {missing}")
    if not found:
        raise ValueError(f"{sel}: no frames")
    return [KittiSelectionFrame(d, f, c, **v) for (d, f, c), v in sorted(found.items())]


def read_kitti_selection_frame(frame: KittiSelectionFrame) -> dict:
    """``{"name", "rgb" (H, W, 3) uint8, "sparse" (H, W) m, "gt" (H, W) m, "K" (3, 3)}`` for one frame."""
    rgb = io.read_rgb(frame.image)
    sparse, gt = io.read_depth_png(frame.velodyne_raw), io.read_depth_png(frame.groundtruth_depth)
    if sparse.shape != rgb.shape[:2] or gt.shape != rgb.shape[:2]:
        raise ValueError(f"{frame.name}: image {rgb.shape[:2]}, velodyne_raw {sparse.shape} and "
                         f"groundtruth_depth {gt.shape} differ in size")
    K = io.read_intrinsics(frame.intrinsics, image_size=rgb.shape[:2])
    return {"name": frame.name, "rgb": rgb, "sparse": sparse, "gt": gt, "K": K}


# ----------------------------------------------------------------------------- KITTI raw + depth -> sequences


def list_kitti_dc_drives(depth_root: str | os.PathLike) -> dict[str, str]:
    """``{drive: split}`` for every drive of the extracted depth archives
    (``depth_root/{train,val}/<drive>/proj_depth``)."""
    depth_root = Path(depth_root)
    out = {}
    for split in ("train", "val"):
        d = depth_root / split
        if d.is_dir():
            out.update({p.name: split for p in sorted(d.iterdir()) if (p / "proj_depth").is_dir()})
    if not out:
        raise FileNotFoundError(f"{depth_root}: no train/<drive>/proj_depth or val/<drive>/proj_depth folders "
                                "(extract data_depth_annotated.zip and data_depth_velodyne.zip here)")
    return out


def _runs(ids: list[int]) -> list[list[int]]:
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][-1] + 1:
            runs[-1].append(i)
        else:
            runs.append([i])
    return runs


def convert_kitti_drive(raw_root: str | os.PathLike, depth_root: str | os.PathLike, drive: str,
                        out: str | os.PathLike, camera: int = 2, max_frames: int | None = None,
                        progress: bool | None = None) -> list[Path]:
    """One KITTI drive as sequence folder(s): raw RGB + projected velodyne (sparse) + annotated depth (gt).

    * rgb: ``raw_root/<date>/<drive>/image_0c/data/%010d.png``
    * sparse: ``depth_root/<split>/<drive>/proj_depth/velodyne_raw/image_0c/%010d.png``
    * gt: ``depth_root/<split>/<drive>/proj_depth/groundtruth/image_0c/%010d.png``
    * K: ``P_rect_0c`` from ``raw_root/<date>/calib_cam_to_cam.txt`` (:func:`read_kitti_calib`)

    Only frames with annotations are written (the first and last 5 of a drive have none: the ground
    truth accumulates 11 scans). Consecutive frame numbers form one sequence ``out/<drive>_image_0c``;
    a gap (rare) starts a new one (``..._part1``). ``source.json`` records the raw frame numbers.

    Returns:
        The sequence folders written.
    """
    raw_root, depth_root, out = Path(raw_root), Path(depth_root), Path(out)
    cam = f"image_0{int(camera)}"
    date = drive[:10]
    splits = [s for s in ("train", "val") if (depth_root / s / drive / "proj_depth").is_dir()]
    if not splits:
        raise FileNotFoundError(f"{depth_root}: drive {drive} is in neither train/ nor val/ (proj_depth missing)")
    proj = depth_root / splits[0] / drive / "proj_depth"
    sparse_dir, gt_dir = proj / "velodyne_raw" / cam, proj / "groundtruth" / cam
    rgb_dir = raw_root / date / drive / cam / "data"
    for d, what in ((sparse_dir, "data_depth_velodyne"), (gt_dir, "data_depth_annotated"),
                    (rgb_dir, "the raw drive zip")):
        if not d.is_dir():
            raise FileNotFoundError(f"{d} not found (from {what})")
    calib = read_kitti_calib(raw_root / date / "calib_cam_to_cam.txt", raw_root / date / "calib_velo_to_cam.txt",
                                camera=int(camera))
    s_ids = {int(p.stem) for p in sparse_dir.glob("*.png")}
    g_ids = {int(p.stem) for p in gt_dir.glob("*.png")}
    ids = sorted(s_ids & g_ids)[:max_frames]
    if not ids:
        raise ValueError(f"{drive}: no frame has both velodyne_raw and groundtruth "
                         f"({len(s_ids)} and {len(g_ids)} files)")
    missing = [i for i in ids if not (rgb_dir / f"{i:010d}.png").is_file()]
    if missing:
        raise FileNotFoundError(f"{rgb_dir}: {len(missing)} annotated frame(s) have no image, "
                                f"e.g. {missing[0]:010d}.png")
    written = []
    for k, run in enumerate(_runs(ids)):
        dst = out / (f"{drive}_{cam}" + (f"_part{k}" if k else ""))
        with io.SequenceWriter(dst, calib.K) as w:
            for i in progress_bar(run, desc=f"{drive} {cam}", enabled=progress):
                name = f"{i:010d}.png"
                w.add(io.read_rgb(rgb_dir / name), io.read_depth_png(sparse_dir / name),
                      gt=io.read_depth_png(gt_dir / name))
        with io.atomic_write(dst / "source.json") as tmp:
            tmp.write_text(json.dumps({"source": "KITTI raw + depth completion", "drive": drive, "split": splits[0],
                                       "camera": cam, "frames": run}, indent=1))
        written.append(dst)
    return written
