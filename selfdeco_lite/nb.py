"""Shared notebook set-up: seeding, thread counts, figure defaults, print options.

Every notebook's first code cell is::

    import selfdeco_lite as sd
    sd.nb.setup(seed=0)
"""

from __future__ import annotations

import os
import random
import warnings

import numpy as np
import torch

__all__ = ["setup", "seed_everything"]


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, NumPy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def setup(seed: int = 0, threads: int = 1, figsize: tuple[float, float] = (8.0, 4.0), dpi: int = 72) -> None:
    """Make a notebook deterministic and its outputs comparable under nbval.

    Seeds everything, fixes torch / OpenCV thread counts (results and speed then do not depend on the
    machine's core count; one thread by default: notebook tensors are small, and inside a Jupyter kernel
    two spinning OpenMP threads on two cores made a training step 0.2 s -> 1.9 s, measured), sets a fixed figure size and a low dpi (small stored PNGs), short NumPy
    and torch print formats, and silences tqdm bars (``SELFDECO_PROGRESS=0``).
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
    os.environ["SELFDECO_PROGRESS"] = "0"
    try:  # show returned Figures as PNG from the first one on
        from IPython import get_ipython

        ip = get_ipython()
        if ip is not None:
            ip.run_line_magic("matplotlib", "inline")
    except ImportError:  # pragma: no cover - plain Python
        pass
    warnings.filterwarnings("ignore", category=UserWarning, module="matplotlib")
