"""PFM, the float format of disparity and depth maps (FlyingThings3D's headers included)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from hdfd_cli.errors import FormatError
from hdfd_cli.io.files import require_file, write_bytes

_PFM_MAGIC = {b"PF": 3, b"Pf": 1}


def read_pfm(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a Portable Float Map.

    Accepts ``PF`` (colour) and ``Pf`` (grey), either endianness (negative scale = little
    endian), LF or CRLF line ends, and the FlyingThings3D header quirks (trailing spaces,
    ``-1.0`` scale). Rows are stored bottom-to-top on disk and returned top-to-bottom.

    Returns:
        float32 array ``(H, W)`` for ``Pf`` or ``(H, W, 3)`` for ``PF``.

    Raises:
        InputError: the file does not exist.
        FormatError: bad magic, bad dimensions, zero scale, truncated data or trailing bytes.
    """
    p = Path(path)
    require_file(p)
    with p.open("rb") as fh:
        channels, width, height, little = _read_pfm_header(fh, p)
        data = fh.read()
    expected = width * height * channels * 4
    if len(data) < expected:
        raise FormatError(f"{p}: truncated PFM data ({len(data)} of {expected} bytes)")
    if len(data) > expected:
        raise FormatError(f"{p}: {len(data) - expected} unexpected bytes after the PFM data")
    dtype = np.dtype("<f4" if little else ">f4")
    shape = (height, width, channels) if channels == 3 else (height, width)
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    return np.ascontiguousarray(array[::-1], dtype=np.float32)


def _read_pfm_header(fh, path: Path) -> tuple[int, int, int, bool]:
    magic = fh.readline(16).strip()
    if magic not in _PFM_MAGIC:
        raise FormatError(f"{path}: not a PFM file (magic {magic[:8]!r}, expected PF or Pf)")
    dims = fh.readline(64).split()
    if len(dims) != 2 or not all(re.fullmatch(rb"\d+", d) for d in dims):
        raise FormatError(f"{path}: bad PFM dimensions {b' '.join(dims)[:32]!r}")
    width, height = (int(d) for d in dims)
    if width <= 0 or height <= 0:
        raise FormatError(f"{path}: bad PFM dimensions {width}×{height}")
    try:
        scale = float(fh.readline(64).strip())
    except ValueError:
        raise FormatError(f"{path}: bad PFM scale line") from None
    if scale == 0.0 or not np.isfinite(scale):
        raise FormatError(f"{path}: PFM scale must be a non-zero number, got {scale}")
    return _PFM_MAGIC[magic], width, height, scale < 0


def write_pfm(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Write a float32 ``(H, W)`` or ``(H, W, 3)`` array as little-endian PFM, atomically.

    The header is ``Pf``/``PF``, ``W H``, ``-1`` (little endian) on three lines, as OpenCV
    writes it; rows go bottom-to-top.

    Raises:
        TypeError: the array is not floating point or has the wrong number of channels.
    """
    a = np.asarray(array)
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"write_pfm needs a float array, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise TypeError(f"write_pfm needs (H, W) or (H, W, 3), got shape {a.shape}")
    magic = b"PF" if a.ndim == 3 else b"Pf"
    header = magic + b"\n%d %d\n-1\n" % (a.shape[1], a.shape[0])
    body = np.ascontiguousarray(a[::-1], dtype="<f4").tobytes()
    return write_bytes(path, header + body)
