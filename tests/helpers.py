"""Test helpers shared by several test modules (import them: ``from helpers import tiny_K``).

Fixtures live in ``conftest.py``; plain functions that build tiny inputs live here, so that no test module
imports another test module or ``conftest``.
"""

from __future__ import annotations

import io as pyio
import struct
import zlib
from pathlib import Path

import h5py
import numpy as np

from selfdeco_lite import io
from selfdeco_lite.datasets import kitti

H, W = 480, 640  # NYUv2's image size

__all__ = ["H", "W", "tiny_K", "tiny_poses", "tiny_frames", "nyu_frame", "write_official_layout", "MI", "mat5_element",
           "mat5_matrix", "mat5_bytes", "write_h5", "DRIVE", "write_selection", "write_kitti_drive", "FakeResponse"]


def tiny_K(height: int = 12, width: int = 16) -> np.ndarray:
    """A pinhole K with fx != fy and an off-centre principal point, valid for (height, width)."""
    return np.array([[20.0, 0.0, width / 2 - 0.7], [0.0, 18.0, height / 2 + 0.3], [0.0, 0.0, 1.0]])


def tiny_poses(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) random rigid camera-to-world poses (QR rotations with det +1)."""
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        if np.linalg.det(q) < 0:
            q[:, 0] = -q[:, 0]
        out[i, :3, :3] = q
        out[i, :3, 3] = rng.normal(size=3)
    return out


def tiny_frames(n: int, height: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random rgb (n,H,W,3) uint8, sparse (n,H,W) with ~30 % valid pixels and dense gt, in metres."""
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.5, 80.0, size=(n, height, width)).astype(np.float32)
    sparse = np.where(rng.random((n, height, width)) < 0.3, gt, 0.0).astype(np.float32)
    rgb = rng.integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)
    return {"rgb": rgb, "sparse": sparse, "gt": gt}


# ----------------------------------------------------------------------------- NYUv2 and KITTI files


def nyu_frame(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Non-symmetric content: a transposition or channel mix-up changes every value."""
    r, c = np.mgrid[:H, :W]
    rgb = np.stack([(r * 7 + c * 3 + ch * 50 + 11 * i) % 256 for ch in range(3)], axis=-1).astype(np.uint8)
    depth = (1.0 + 3.0 * r / H + 5.0 * c / W + 0.5 * i).astype(np.float32)
    return rgb, depth


def write_official_layout(path: Path, n: int = 3, depth_dtype=np.float32) -> list[tuple[np.ndarray, np.ndarray]]:
    """What MATLAB -v7.3 writes for images (480x640x3xN) and depths (480x640xN): axes reversed in HDF5."""
    frames = [nyu_frame(i) for i in range(n)]
    with h5py.File(path, "w") as f:
        f["images"] = np.stack([rgb.transpose(2, 1, 0) for rgb, _ in frames])  # (N, 3, 640, 480)
        f["depths"] = np.stack([d.T for _, d in frames]).astype(depth_dtype)  # (N, 640, 480)
        f["labels"] = np.zeros((n, W, H), np.uint16)
    return frames


DRIVE = "2011_09_26_drive_0002_sync"


def write_selection(root: Path, keys, h: int = 12, w: int = 20, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    sel = root / "depth_selection" / "val_selection_cropped"
    truth = {}
    for drive, frame, cam in keys:
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        gt = np.where(rng.random((h, w)) < 0.3, rng.uniform(2, 80, (h, w)), 0).astype(np.float32)
        sparse = np.where(rng.random((h, w)) < 0.05, gt, 0).astype(np.float32)
        K = np.array([[30.0, 0, w / 2 - 0.3], [0, 30.0, h / 2 + 0.2], [0, 0, 1]])
        io.write_rgb(sel / "image" / kitti.kitti_selection_filename(drive, frame, cam, "image"), rgb)
        io.write_depth_png(sel / "velodyne_raw"
                           / kitti.kitti_selection_filename(drive, frame, cam, "velodyne_raw"), sparse)
        io.write_depth_png(sel / "groundtruth_depth"
                           / kitti.kitti_selection_filename(drive, frame, cam, "groundtruth_depth"), gt)
        kp = sel / "intrinsics" / kitti.kitti_selection_filename(drive, frame, cam, "intrinsics")
        kp.parent.mkdir(parents=True, exist_ok=True)
        kp.write_text(" ".join(f"{v:.6f}" for v in K.ravel()) + "\n")  # one line of 9 numbers, as released
        truth[(drive, frame, cam)] = {"rgb": rgb, "gt": gt, "sparse": sparse, "K": K}
    return truth


MI = {"int8": 1, "uint8": 2, "int16": 3, "uint16": 4, "int32": 5, "uint32": 6, "single": 7, "double": 9}
MX_DOUBLE, MX_CHAR = 6, 4


def mat5_element(mtype: int, data: bytes, e: str) -> bytes:
    """A data element: the 4-byte small format when it fits, else an 8-byte tag + data padded to 8."""
    if len(data) <= 4:
        return struct.pack(e + "I", (len(data) << 16) | mtype) + data.ljust(4, b"\0")
    return struct.pack(e + "II", mtype, len(data)) + data + b"\0" * ((-len(data)) % 8)


def mat5_matrix(name: str, arr: np.ndarray, mx_class: int, stored: str, e: str) -> bytes:
    flags = mat5_element(MI["uint32"], struct.pack(e + "II", mx_class, 0), e)
    dims = mat5_element(MI["int32"], struct.pack(e + f"{arr.ndim}i", *arr.shape), e)
    nm = mat5_element(MI["int8"], name.encode(), e)
    dt = np.dtype({"double": "f8", "uint8": "u1", "uint16": "u2", "int32": "i4"}[stored]).newbyteorder(e)
    real = mat5_element(MI[stored], np.asarray(arr).ravel(order="F").astype(dt).tobytes(), e)
    body = flags + dims + nm + real
    return struct.pack(e + "II", 14, len(body)) + body


def mat5_bytes(variables: dict, compress: bool = False, e: str = "<") -> bytes:
    """A MATLAB level-5 MAT-file: 116-byte text, 8-byte subsystem offset, version 0x0100, endian 'MI'."""
    text = b"MATLAB 5.0 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024"
    out = text.ljust(116, b" ") + b"\0" * 8 + struct.pack(e + "H", 0x0100) + struct.pack(e + "H", 0x4D49)
    for name, (arr, stored) in variables.items():
        stored = {9: "double", 2: "uint8", 4: "uint16", 5: "int32"}.get(stored, stored)
        if stored == "char":  # a char array: class mxCHAR, UTF-16 code units stored as uint16
            el = mat5_matrix(name, np.frombuffer(arr.encode("utf-16-le"), "<u2")[None, :], MX_CHAR, "uint16", e)
        else:
            el = mat5_matrix(name, np.atleast_2d(arr), MX_DOUBLE, stored, e)
        if compress:
            z = zlib.compress(el)
            el = struct.pack(e + "II", 15, len(z)) + z  # no padding after compressed elements
        out += el
    return out


def write_h5(path: Path, rgb: np.ndarray, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f["rgb"] = rgb.transpose(2, 0, 1)  # (3, H, W), as in Ma and Karaman's archive
        f["depth"] = depth


def write_kitti_drive(tmp_path: Path, ids_depth, ids_rgb, h: int = 12, w: int = 16) -> tuple[Path, Path, dict]:
    raw, dep = tmp_path / "raw", tmp_path / "depth"
    date = DRIVE[:10]
    (raw / date).mkdir(parents=True)
    (raw / date / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012 13:57:47\nR_rect_00: 1 0 0 0 1 0 0 0 1\n"
        f"S_rect_02: {w} {h}\nP_rect_02: 20.0 0 7.5 1.0 0 21.0 5.5 0.2 0 0 1 0.003\n")
    (raw / date / "calib_velo_to_cam.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    rng = np.random.default_rng(0)
    truth = {}
    for i in ids_rgb:
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        io.write_rgb(raw / date / DRIVE / "image_02" / "data" / f"{i:010d}.png", rgb)
        truth[i] = {"rgb": rgb}
    proj = dep / "train" / DRIVE / "proj_depth"
    for i in ids_depth:
        gt = rng.uniform(3, 60, (h, w)).astype(np.float32)
        sp = np.where(rng.random((h, w)) < 0.1, gt, 0).astype(np.float32)
        io.write_depth_png(proj / "groundtruth" / "image_02" / f"{i:010d}.png", gt)
        io.write_depth_png(proj / "velodyne_raw" / "image_02" / f"{i:010d}.png", sp)
        truth.setdefault(i, {}).update(gt=gt, sparse=sp)
    return raw, dep, truth


class FakeResponse(pyio.BytesIO):
    """A ``urllib`` response for download tests: ``status`` 200 (all of ``data``) or 206 (a range from ``start``
    of a ``total``-byte file), with the matching headers."""

    def __init__(self, data: bytes, status: int, start: int = 0, total: int | None = None):
        super().__init__(data)
        self.status = status
        self.headers = {"Content-Length": str(len(data))}
        if status == 206:
            self.headers["Content-Range"] = f"bytes {start}-{start + len(data) - 1}/{total}"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
