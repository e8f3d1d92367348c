"""Shared notebook set-up: seeding, thread counts, figure defaults, print options.

Every notebook's first code cell is::

    import selfdeco_lite as sd
    sd.nb.setup(seed=0)
"""

from __future__ import annotations

import os
import random
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from .utils import PROGRESS_ENV

__all__ = ["setup", "seed_everything", "LIVE", "course_dir", "live_data", "live_config", "live_run"]


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def setup(seed: int = 0, threads: int = 1, figsize: tuple[float, float] = (8.0, 4.0), dpi: int = 72) -> None:
    """Make a notebook deterministic and its outputs comparable under nbval.

    Seeds everything, fixes torch / OpenCV thread counts (results and speed then do not depend on the
    machine's core count; one thread by default: notebook tensors are small, and two spinning OpenMP threads
    inside a Jupyter kernel slow a training step down many times, see ``benchmarks/README.md``), sets a fixed
    figure size and a low dpi (small stored PNGs), short NumPy and torch print formats, and silences tqdm
    bars (``SELFDECO_PROGRESS=0``).
    """
    import cv2
    import matplotlib

    seed_everything(seed)
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    matplotlib.rcParams.update({"figure.figsize": figsize, "figure.dpi": dpi, "savefig.dpi": dpi,
                                "image.interpolation": "nearest", "axes.titlesize": 10})
    np.set_printoptions(precision=4, suppress=True, linewidth=100)
    torch.set_printoptions(precision=4, sci_mode=False, linewidth=100)
    os.environ[PROGRESS_ENV] = "0"
    try:  # show returned Figures as PNG from the first one on
        from IPython import get_ipython

        ip = get_ipython()
        if ip is not None:
            ip.run_line_magic("matplotlib", "inline")
    except ImportError:  # pragma: no cover - plain Python
        pass
    warnings.filterwarnings("ignore", category=UserWarning, module="matplotlib")


# ----------------------------------------------------------------------------- the course's live run
# Notebook 07 trains this run and notebook 08 evaluates it: both get it from here, so they agree, and 08
# works on its own (it trains the run itself, identically, when 07 has not left it behind).

LIVE: dict = {"width": 96, "height": 72, "train_sequences": 2, "train_seed": 700, "frames": 12,
              "val_seed": 800, "val_frames": 8, "steps": 60}
"""The live run's data (tiny synthetic rooms) and length."""


def _code_fingerprint() -> str:
    """12 hex digits of the sha256 of the package's Python sources: a new library version gets new runs."""
    import hashlib

    h = hashlib.sha256()
    root = Path(__file__).parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode() + f.read_bytes())
    return h.hexdigest()[:12]


def course_dir() -> Path:
    """Where the course's shared files go: ``$SELFDECO_COURSE_DIR`` or ``<tmp>/selfdeco_course``, in a
    sub-folder per library version (:func:`_code_fingerprint`), so runs made by other code are never reused."""
    base = Path(os.environ.get("SELFDECO_COURSE_DIR") or Path(tempfile.gettempdir()) / "selfdeco_course")
    return base / _code_fingerprint()


def live_data(root: str | Path | None = None, progress: bool = False) -> Path:
    """The live run's rooms under ``root`` (default :func:`course_dir`): ``train/`` (2 sequences with a PnP
    pose cache, XFeat) and ``val/`` (1 held-out sequence with ``gt/``). Written once, reused after.
    Returns ``root``."""
    from . import pose_cache, synthetic

    root = Path(root) if root is not None else course_dir()
    L = LIVE
    if not (root / "train" / ".complete").is_file():
        synthetic.write_synthetic_dataset(root / "train", L["train_sequences"], seed=L["train_seed"],
                                          frames=L["frames"], width=L["width"], height=L["height"])
        synthetic.write_synthetic(root / "val" / "seq_000", seed=L["val_seed"], frames=L["val_frames"],
                                  width=L["width"], height=L["height"])
        pose_cache.precompute_poses(root / "train", progress=progress)
        (root / "train" / ".complete").write_text("written by selfdeco_lite.nb.live_data\n")
    return root


def live_config(root: str | Path | None = None, name: str = "live", **overrides):
    """The live run's :class:`selfdeco_lite.train.TrainConfig`: the CPU recipe on :func:`live_data` with PnP
    poses, augmentation on, ``LIVE["steps"]`` steps, run folder ``root/runs/<name>``; ``overrides`` on top
    (e.g. ``lambda_p=0`` for the ablation without the photometric term; ``None`` clears a recipe value, e.g.
    ``outside_bound=None``, as ``--outside-bound none`` does on the command line). The recipe's choice of weights
    is off (``select_frames=0``, ``ema_decay=None``): on two 12-frame sequences and a few dozen steps every frame
    trains and the course studies the last weights."""
    from .train import load_config

    root = Path(root) if root is not None else course_dir()
    values = {"size": None, "batch_size": 4, "pose": "pnp", "augment": True, "progress": False,
              "steps": LIVE["steps"], "checkpoint_every": 10**6, "select_frames": 0.0, "ema_decay": None,
              **overrides}
    return load_config(None, recipe="cpu", clear=[k for k, v in values.items() if v is None],
                       data=str(root / "train"), out=str(root / "runs" / name), **values)


def live_run(root: str | Path | None = None, name: str = "live", **overrides) -> Path:
    """The live run's checkpoint: reused when ``root/runs/<name>`` holds a finished run of the same config,
    else trained now (deterministic: the same weights as notebook 07's). Returns the checkpoint path."""
    import dataclasses
    import json

    from .train import Trainer, load_checkpoint

    root = live_data(root)
    cfg = live_config(root, name, **overrides)
    ckpt = Path(cfg.out) / "checkpoint.pt"
    if ckpt.is_file():
        saved = load_checkpoint(ckpt)
        if saved["step"] == cfg.steps and json.loads(saved["config"]) == json.loads(
                json.dumps(dataclasses.asdict(cfg))):
            return ckpt
    import shutil

    shutil.rmtree(cfg.out, ignore_errors=True)
    trainer = Trainer(cfg)
    trainer.fit()
    if trainer.interrupted:  # a kernel interrupt paused it: never hand a half-trained model to the next cell
        raise KeyboardInterrupt(f"the {name} run stopped at step {trainer.step} of {cfg.steps}; run the cell again "
                                "to train it")
    return ckpt
