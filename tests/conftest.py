"""Shared test fixtures: the ``../shared`` data folder and tiny hand-made sequence folders."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from selfdeco_lite import io

# Small tensors: one thread is faster than two fighting over 2 cores (and results don't depend on it).
torch.set_num_threads(1)

SHARED = Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` next to the repository; tests that need it skip when it is absent."""
    if not SHARED.is_dir():
        pytest.skip(f"real-data test: the shared data folder {SHARED} (../shared next to the repo) is absent")
    return SHARED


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


@pytest.fixture
def make_sequence(tmp_path: Path) -> Callable[..., Path]:
    """Factory writing a tiny sequence folder with :func:`io.write_sequence`; returns its path.

    ``make_sequence(n=3, height=12, width=16, gt=True, poses=True, name="seq")``
    """

    def make(n: int = 3, height: int = 12, width: int = 16, gt: bool = True, poses: bool = True,
             name: str = "seq") -> Path:
        f = tiny_frames(n, height, width)
        return io.write_sequence(
            tmp_path / name, tiny_K(height, width), list(f["rgb"]), list(f["sparse"]),
            gts=list(f["gt"]) if gt else None, poses=list(tiny_poses(n)) if poses else None,
        )

    return make


@pytest.fixture
def tiny_sequence(make_sequence) -> Path:
    """A 3-frame 16x12 sequence folder with rgb/, sparse/, gt/, poses.txt and intrinsics.txt."""
    return make_sequence()
