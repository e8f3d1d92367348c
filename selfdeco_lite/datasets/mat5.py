"""A minimal reader for MATLAB v5 MAT-files (``save -v6`` / ``-v7``), e.g. NYUv2's ``splits.mat``.

MATLAB v7.3 files are HDF5 and are read with h5py (:mod:`selfdeco_lite.datasets.nyuv2`); scipy's ``loadmat``
does the full v5 job but is not a dependency here.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["read_mat5"]

_MI_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 9: "f8", 12: "i8", 13: "u8"}
_MX_CLASSES = {6: "f8", 7: "f4", 8: "i1", 9: "u1", 10: "i2", 11: "u2", 12: "i4", 13: "u4", 14: "i8", 15: "u8"}
_MI_MATRIX, _MI_COMPRESSED = 14, 15


def _tag(buf: bytes, pos: int, e: str, where: str) -> tuple[int, bytes, int]:
    """One data element at ``pos``: ``(type, payload, position after it and its padding)``."""
    if pos + 8 > len(buf):
        raise ValueError(f"{where}: truncated MAT-file (data element tag at byte {pos})")
    first = struct.unpack_from(e + "I", buf, pos)[0]
    if first >> 16:  # small data element: 2-byte size, 2-byte type, 4 bytes of data
        return first & 0xFFFF, buf[pos + 4:pos + 4 + (first >> 16)], pos + 8
    mtype, nbytes = struct.unpack_from(e + "II", buf, pos)
    start, end = pos + 8, pos + 8 + nbytes
    if end > len(buf):
        raise ValueError(f"{where}: truncated MAT-file (element of {nbytes} bytes at byte {pos})")
    pad = 0 if mtype == _MI_COMPRESSED else (-nbytes) % 8
    return mtype, buf[start:end], end + pad


def _matrix(payload: bytes, e: str, where: str) -> tuple[str, np.ndarray | None]:
    """Parse a miMATRIX: ``(name, array)``; ``array`` is None for non-numeric classes (cells, structs, chars)."""
    _, flags, p = _tag(payload, 0, e, where)
    word = struct.unpack_from(e + "I", flags, 0)[0]
    mx_class, is_complex = word & 0xFF, bool(word & 0x0800)
    _, dims_b, p = _tag(payload, p, e, where)
    dims = tuple(int(v) for v in np.frombuffer(dims_b, dtype=e + "i4"))
    _, name_b, p = _tag(payload, p, e, where)
    name = name_b.rstrip(b"\0").decode("ascii", "replace")
    if mx_class not in _MX_CLASSES or is_complex:
        return name, None
    real_t, real_b, p = _tag(payload, p, e, where)
    if real_t not in _MI_DTYPES:
        raise ValueError(f"{where}: variable {name!r} has unsupported storage type {real_t}")
    data = np.frombuffer(real_b, dtype=np.dtype(_MI_DTYPES[real_t]).newbyteorder(e))
    if data.size != int(np.prod(dims)):
        raise ValueError(f"{where}: variable {name!r} holds {data.size} values for dimensions {dims}")
    return name, data.astype(_MX_CLASSES[mx_class]).reshape(dims, order="F")


def read_mat5(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the numeric arrays of a MATLAB v5 MAT-file (``save -v6`` / ``-v7``, e.g. NYU's ``splits.mat``).

    A minimal reader for real, non-sparse numeric matrices (double, single, (u)int8..64), compressed
    (``miCOMPRESSED``, zlib) or not, either byte order. Values stored in a narrower type (MATLAB saves a
    double array of small integers as uint8/uint16) are cast back to the array's class; the
    column-major data are reshaped with ``order="F"``. Other variables (char, cell, struct, sparse,
    complex) are skipped. scipy's ``loadmat`` does the full job; it is not a dependency here.

    Returns:
        ``{name: array}`` with MATLAB's dimensions (at least 2-D).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"MAT-file not found: {path}")
    buf = path.read_bytes()
    if len(buf) < 128:
        raise ValueError(f"{path}: too short for a MAT-file ({len(buf)} bytes)")
    if buf[:8] == b"\x89HDF\r\n\x1a\n" or b"MATLAB 7.3" in buf[:116]:
        raise ValueError(f"{path}: a MATLAB v7.3 (HDF5) file; open it with h5py instead")
    endian = {b"IM": "<", b"MI": ">"}.get(buf[126:128])
    if endian is None or not buf.startswith(b"MATLAB"):
        raise ValueError(f"{path}: not a MATLAB v5 MAT-file (bad header)")
    out: dict[str, np.ndarray] = {}
    pos = 128
    while pos + 8 <= len(buf):
        mtype, payload, pos = _tag(buf, pos, endian, str(path))
        if mtype == _MI_COMPRESSED:
            try:
                payload = zlib.decompress(payload)
            except zlib.error as e:
                raise ValueError(f"{path}: corrupt compressed variable ({e})") from None
            mtype, payload, _ = _tag(payload, 0, endian, str(path))
        if mtype == _MI_MATRIX:
            name, arr = _matrix(payload, endian, str(path))
            if arr is not None:
                out[name] = arr
    return out
