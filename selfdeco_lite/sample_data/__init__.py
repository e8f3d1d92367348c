"""Small real data shipped with the package (see ``MANIFEST.md`` beside this file for source and licence).

>>> from selfdeco_lite import io, sample_data
>>> seq = io.read_sequence(sample_data.real_indoor())
>>> len(seq), seq.image_size
(36, (180, 270))
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["real_indoor", "ROOT"]

ROOT = Path(__file__).resolve().parent
"""The folder holding the samples."""


def real_indoor() -> Path:
    """Path of a 36-frame real indoor sequence folder (HoloLens, 270x180, 500 sparse samples per frame,
    semi-dense sensor gt, device poses; MIT, from DeepVideoMVS). Raises ``FileNotFoundError`` when the
    package was installed without its data."""
    path = ROOT / "hololens_000"
    if not (path / "rgb").is_dir():
        raise FileNotFoundError(f"{path}: the real indoor sample is missing (install selfdeco_lite from its "
                                "repository or a wheel with package data)")
    return path
