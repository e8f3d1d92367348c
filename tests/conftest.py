"""Shared test fixtures: the ``../shared`` data folder and tiny hand-made sequence folders."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from helpers import tiny_frames, tiny_K, tiny_poses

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


@pytest.fixture(scope="session")
def synthetic_rooms(tmp_path_factory) -> Path:
    """Two synthetic rooms (5 frames each, 64x48, seeds 0 and 1) written once per test session: a folder of
    sequence folders with rgb/, sparse/, gt/, poses.txt and intrinsics.txt. Tests must not write into it
    (copy it first: training runs, pose caches)."""
    from selfdeco_lite import synthetic

    root = tmp_path_factory.mktemp("synthetic_rooms")
    synthetic.write_synthetic_dataset(root, 2, frames=5, width=64, height=48)
    return root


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
