"""Lytro raw bit packing: F01 12-bit "big" (2 pixels in 3 bytes), Illum 10-bit "little"
(4 pixels in 5 bytes, the MIPI RAW10 arrangement), and plain 16-bit.

`hdfd_cli.lightfield.container` re-exports every public name.
"""

from __future__ import annotations

import numpy as np

from hdfd_cli.errors import FormatError, InputError


def raw_nbytes(width: int, height: int, bits: int) -> int:
    """Bytes of a packed raw image of `width`×`height` pixels at `bits` per pixel."""
    return width * height * bits // 8


def unpack_raw(
    buf: bytes | memoryview, width: int, height: int, bits: int, endianness: str, where: str
) -> np.ndarray:
    """Unpack Lytro raw bits into uint16 (height, width) digital numbers.

    Args:
        buf: packed bytes, row-major, no row padding.
        width, height: image size in pixels (from the metadata).
        bits, endianness: 12/"big" (F01) or 10/"little" (Illum); 16 (either) is accepted too.
        where: file/chunk name for error messages.

    Raises:
        FormatError: unsupported packing or a byte count that disagrees with the size.
    """
    packing = (int(bits), str(endianness).lower())
    if packing not in ((12, "big"), (10, "little"), (16, "big"), (16, "little")):
        raise FormatError(f"{where}: unsupported raw packing {bits}-bit {endianness!r}")
    expected = raw_nbytes(width, height, bits)
    if (width * height * bits) % 8 or len(buf) != expected:
        raise FormatError(
            f"{where}: raw data has {len(buf)} bytes but the metadata says {width}x{height} "
            f"pixels at {bits} bits = {expected} bytes"
        )
    b = np.frombuffer(buf, dtype=np.uint8)
    if packing == (12, "big"):
        out = _unpack12(b)
    elif packing == (10, "little"):
        out = _unpack10(b)
    else:
        out = b.view(">u2" if packing[1] == "big" else "<u2").astype(np.uint16)
    return out.reshape(height, width)


def _unpack12(b: np.ndarray) -> np.ndarray:
    t = b.reshape(-1, 3)
    out = np.empty((t.shape[0], 2), dtype=np.uint16)
    b1 = t[:, 1]
    np.left_shift(t[:, 0], 4, out=out[:, 0], dtype=np.uint16)
    out[:, 0] |= b1 >> 4
    np.left_shift(b1 & 0x0F, 8, out=out[:, 1], dtype=np.uint16)
    out[:, 1] |= t[:, 2]
    return out


def _unpack10(b: np.ndarray) -> np.ndarray:
    t = b.reshape(-1, 5)
    out = np.empty((t.shape[0], 4), dtype=np.uint16)
    low = t[:, 4]
    for k in range(4):
        np.left_shift(t[:, k], 2, out=out[:, k], dtype=np.uint16)
        out[:, k] |= (low >> (2 * k)) & 3
    return out


def pack_raw(image: np.ndarray, bits: int, endianness: str) -> bytes:
    """Pack uint16 (H, W) digital numbers into Lytro raw bytes (inverse of `unpack_raw`)."""
    v = np.ascontiguousarray(image, dtype=np.uint16).reshape(-1)
    if int(v.max(initial=0)) >= (1 << bits):
        raise InputError(f"raw values exceed {bits} bits")
    packing = (int(bits), str(endianness).lower())
    if packing == (12, "big"):
        p = v.reshape(-1, 2)
        out = np.empty((p.shape[0], 3), dtype=np.uint8)
        out[:, 0] = p[:, 0] >> 4
        out[:, 1] = ((p[:, 0] & 0x0F) << 4) | (p[:, 1] >> 8)
        out[:, 2] = p[:, 1] & 0xFF
    elif packing == (10, "little"):
        p = v.reshape(-1, 4)
        out = np.empty((p.shape[0], 5), dtype=np.uint8)
        out[:, :4] = p >> 2
        out[:, 4] = (
            (p[:, 0] & 3) | ((p[:, 1] & 3) << 2) | ((p[:, 2] & 3) << 4) | ((p[:, 3] & 3) << 6)
        )
    elif bits == 16:
        return v.astype(">u2" if packing[1] == "big" else "<u2").tobytes()
    else:
        raise InputError(f"unsupported raw packing {bits}-bit {endianness!r}")
    return out.tobytes()
