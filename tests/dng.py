"""A minimal DNG writer for the tests: one uncompressed 16-bit Bayer (RGGB) image.

Only the tags LibRaw needs: TIFF baseline (size, strips, CFA photometric), the CFA pattern,
DNGVersion 1.4, black/white levels, an identity ColorMatrix1 and AsShotNeutral (the camera
white balance LibRaw reports as multipliers 1/neutral).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

_FORMATS = {1: "B", 3: "H", 4: "I", 5: "II", 10: "ii"}


def _entry(tag: int, kind: int, values) -> tuple[int, int, int, bytes]:
    if kind == 2:  # ASCII
        payload = values.encode() + b"\0"
        return tag, kind, len(payload), payload
    fmt = _FORMATS[kind]
    payload = b"".join(struct.pack("<" + fmt, *(v if kind in (5, 10) else (v,))) for v in values)
    return tag, kind, len(values), payload


def write_dng(
    path: Path, cfa_counts: np.ndarray, as_shot_neutral=(0.5, 1.0, 0.7), white_level: int = 4095
) -> Path:
    """Write ``cfa_counts`` (H, W) uint16 raw counts, RGGB, as ``path`` (little-endian TIFF)."""
    height, width = cfa_counts.shape
    pixels = cfa_counts.astype("<u2").tobytes()
    entries = [
        _entry(254, 4, [0]),
        _entry(256, 4, [width]),
        _entry(257, 4, [height]),
        _entry(258, 3, [16]),
        _entry(259, 3, [1]),
        _entry(262, 3, [32803]),
        _entry(271, 2, "hdfd"),
        _entry(272, 2, "test camera"),
        _entry(273, 4, [0]),
        _entry(274, 3, [1]),
        _entry(277, 3, [1]),
        _entry(278, 4, [height]),
        _entry(279, 4, [len(pixels)]),
        _entry(284, 3, [1]),
        _entry(33421, 3, [2, 2]),
        _entry(33422, 1, [0, 1, 1, 2]),
        _entry(50706, 1, [1, 4, 0, 0]),
        _entry(50708, 2, "hdfd test camera"),
        _entry(50714, 4, [0]),
        _entry(50717, 4, [white_level]),
        _entry(50721, 10, [(int(i == j), 1) for i in range(3) for j in range(3)]),
        _entry(50728, 5, [(round(v * 10000), 10000) for v in as_shot_neutral]),
        _entry(50778, 3, [21]),
    ]
    ifd_offset = 8
    extra_offset = ifd_offset + 2 + 12 * len(entries) + 4
    extra = b""
    fields = []
    for tag, kind, count, payload in entries:
        if len(payload) <= 4:
            fields.append(struct.pack("<HHI", tag, kind, count) + payload.ljust(4, b"\0"))
        else:
            fields.append(struct.pack("<HHII", tag, kind, count, extra_offset + len(extra)))
            extra += payload + b"\0" * (len(payload) % 2)
    pixel_offset = extra_offset + len(extra)
    strip = struct.pack("<HHII", 273, 4, 1, pixel_offset)
    fields = [strip if f[:2] == struct.pack("<H", 273) else f for f in fields]
    header = b"II*\0" + struct.pack("<IH", ifd_offset, len(entries))
    Path(path).write_bytes(header + b"".join(fields) + b"\0\0\0\0" + extra + pixels)
    return Path(path)


def bayer(rgb_counts: tuple[int, int, int], height: int = 64, width: int = 96) -> np.ndarray:
    """An RGGB mosaic of a flat colour, (H, W) uint16 counts."""
    red, green, blue = rgb_counts
    cfa = np.empty((height, width), np.uint16)
    cfa[0::2, 0::2], cfa[0::2, 1::2], cfa[1::2, 0::2], cfa[1::2, 1::2] = red, green, green, blue
    return cfa
