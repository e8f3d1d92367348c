"""Small helpers every module shares, written once: file digests, image -> tensor, ImageNet statistics,
Markdown tables and the one progress switch.

Progress bars have one name everywhere: a ``progress`` argument (``False`` switches the bar off; ``True`` or
``None`` leave it on) and one process-wide off switch, the environment variable ``SELFDECO_PROGRESS=0`` (the
notebooks set it, so their stored outputs hold no bars). Only :func:`progress_enabled` reads that variable.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Iterable, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "PROGRESS_ENV", "file_digest", "sha256_file", "image_to_tensor",
           "markdown_table", "markdown_header", "markdown_row", "progress_enabled", "progress_bar"]

#: Channel mean and standard deviation of ImageNet's RGB images in [0, 1] (torchvision's normalisation).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: The environment variable that switches progress bars off when set to ``0``.
PROGRESS_ENV = "SELFDECO_PROGRESS"


def file_digest(path: str | os.PathLike, algorithm: str = "sha256", chunk_size: int = 1 << 20) -> str:
    """Hex digest (``hashlib`` algorithm name) of a file, read in chunks of ``chunk_size`` bytes."""
    h = hashlib.new(algorithm)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk_size), b""):
            h.update(block)
    return h.hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file (:func:`file_digest` with ``"sha256"``)."""
    return file_digest(path, "sha256")


def image_to_tensor(rgb: np.ndarray, device: str | torch.device = "cpu") -> Tensor:
    """An (H, W, 3) uint8 RGB image -> a (1, 3, H, W) float32 tensor in [0, 1] on ``device``.

    >>> image_to_tensor(np.zeros((4, 6, 3), np.uint8)).shape
    torch.Size([1, 3, 4, 6])
    """
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"rgb: expected an (H, W, 3) uint8 image, got {a.dtype} with shape {a.shape}")
    return torch.from_numpy(np.ascontiguousarray(a)).to(device).permute(2, 0, 1)[None].float() / 255.0


def _cell(value, digits: int) -> str:
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def markdown_table(rows: Sequence[dict | Sequence], digits: int = 3, header: Sequence[str] | None = None) -> str:
    """A Markdown table; floats are written with ``digits`` decimals, everything else with ``str``.

    Rows are dicts (columns: the union of their keys, in first-seen order; a missing key is an empty cell)
    or sequences of cells under an explicit ``header``.

    >>> print(markdown_table([{"a": 1, "b": 0.5}]))
    | a | b |
    |---|---|
    | 1 | 0.500 |
    """
    rows = list(rows)
    if header is None:
        if not all(isinstance(r, dict) for r in rows):
            raise ValueError("markdown_table: rows that are not dicts need a header")
        header = list(dict.fromkeys(k for r in rows for k in r))
        cells = [[r.get(k, "") for k in header] for r in rows]
    else:
        header = list(header)
        cells = [[r.get(k, "") for k in header] if isinstance(r, dict) else list(r) for r in rows]
        bad = [len(c) for c in cells if len(c) != len(header)]
        if bad:
            raise ValueError(f"markdown_table: {len(header)} columns in the header but a row has {bad[0]}")
    return "\n".join([markdown_header(header), *(markdown_row(c, digits) for c in cells)])


def markdown_header(header: Sequence[str]) -> str:
    """The first two lines of a Markdown table (for tables printed row by row, e.g. long benchmarks)."""
    return "| " + " | ".join(header) + " |\n" + "|" + "---|" * len(header)


def markdown_row(cells: Sequence, digits: int = 3) -> str:
    """One Markdown table row; floats with ``digits`` decimals, everything else with ``str``."""
    return "| " + " | ".join(_cell(v, digits) for v in cells) + " |"


def progress_enabled(progress: bool | None = None) -> bool:
    """Whether to draw a progress bar: not if ``progress`` is ``False`` or the environment has
    ``SELFDECO_PROGRESS=0``."""
    return progress is not False and os.environ.get(PROGRESS_ENV, "1") != "0"


def progress_bar(iterable: Iterable | None = None, total: int | None = None, desc: str = "",
                 enabled: bool | None = None, **kw):
    """A tqdm bar on stderr, or a silent pass-through when :func:`progress_enabled` says no."""
    from tqdm import tqdm  # the text bar (tqdm.auto would want ipywidgets in notebooks)

    return tqdm(iterable, total=total, desc=desc, disable=not progress_enabled(enabled), file=sys.stderr,
                dynamic_ncols=True, **kw)
