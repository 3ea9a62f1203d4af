"""Hot and defective sensor pixels that a capture's metadata lists, and their correction.

Where the lists are (every source that is present is used; coordinates are sensor pixels,
x right, y down, 0-based):

* the Illum frame's ``hotPixelRef`` chunk. Its layout is LF Toolbox's reading of it
  (``LFReadHotPixels``): little-endian u32 count N, then N u16 x coordinates, then N u16 y
  coordinates. A JSON chunk holding a list of ``[x, y]`` pairs or ``{"x", "y"}`` objects
  (bare, or under ``"hotPixels"``) is read too; anything else is ignored (logged);
* the metadata's ``devices.mla.defectArray`` (F01; empty in every published sample, entry
  format not public) and ``devices.sensor.defectArray``: entries that are pixel coordinates
  (``[x, y]`` or ``{"x", "y"}``) are read, the others skipped with a warning.

A listed pixel takes the weighted mean of its eight nearest same-colour Bayer neighbours (two
pixels away: (±2, 0), (0, ±2), (±2, ±2)) that are not listed themselves, in the spirit of LF
Toolbox's ``LFHotPixelCorrection`` (which weights the 3×3 neighbourhood). It is applied to the
raw mosaic before demosaicing, and to a white image of the same unit.

Numpy only.
"""

from __future__ import annotations

import json
import logging
import struct
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

_NEIGHBOURS = ((-2, 0), (2, 0), (0, -2), (0, 2), (-2, -2), (-2, 2), (2, -2), (2, 2))
_WEIGHTS = tuple(float(np.exp(-np.hypot(dy, dx) / 2)) for dy, dx in _NEIGHBOURS)


def parse_hot_pixel_chunk(data: bytes, where: str) -> np.ndarray:
    """(N, 2) int64 (x, y) of a ``hotPixelRef`` chunk (module docstring); (0, 2) if unknown."""
    if len(data) >= 4:
        (n,) = struct.unpack("<I", data[:4])
        if len(data) == 4 + 4 * n:
            xy = np.frombuffer(data, "<u2", count=2 * n, offset=4).astype(np.int64)
            return np.stack([xy[:n], xy[n:]], axis=1)
    try:
        obj = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        logger.info("%s: hotPixelRef chunk in an unknown layout; no hot pixels corrected", where)
        return np.empty((0, 2), np.int64)
    if isinstance(obj, dict):
        obj = obj.get("hotPixels", [])
    xy, skipped = _coordinates(obj if isinstance(obj, list) else [])
    if skipped:
        logger.info("%s: %d hotPixelRef entries are not pixel coordinates; skipped", where, skipped)
    return xy


def _coordinates(entries: list[Any]) -> tuple[np.ndarray, int]:
    """(x, y) of the entries that are ``[x, y]`` or ``{"x", "y"}`` whole numbers ≥ 0."""
    out, skipped = [], 0
    for e in entries:
        pair = (e.get("x"), e.get("y")) if isinstance(e, dict) else e
        if (
            isinstance(pair, (list, tuple))
            and len(pair) == 2
            and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v == v for v in pair
            )
            and all(0 <= v < 1 << 20 and float(v).is_integer() for v in pair)
        ):
            out.append((int(pair[0]), int(pair[1])))
        else:
            skipped += 1
    return np.array(out, np.int64).reshape(-1, 2), skipped


def metadata_defects(meta: dict, where: str) -> np.ndarray:
    """(N, 2) (x, y) from ``devices.mla.defectArray`` and ``devices.sensor.defectArray``."""
    found = []
    devices = meta.get("devices") if isinstance(meta, dict) else None
    for part in ("mla", "sensor"):
        node = devices.get(part) if isinstance(devices, dict) else None
        entries = node.get("defectArray") if isinstance(node, dict) else None
        if not isinstance(entries, list) or not entries:
            continue
        xy, skipped = _coordinates(entries)
        if skipped:
            logger.warning(
                "%s: %d of the %d entries of devices.%s.defectArray are not pixel "
                "coordinates; those are not corrected",
                where,
                skipped,
                len(entries),
                part,
            )
        found.append(xy)
    return np.concatenate(found) if found else np.empty((0, 2), np.int64)


def correct_pixels(dn: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, int]:
    """A copy of a Bayer mosaic with the listed pixels replaced by their neighbours.

    Args:
        dn: (H, W) raw digital numbers.
        xy: (N, 2) sensor (x, y) of the pixels to replace; those outside the sensor are
            ignored.

    Returns:
        (corrected copy, or `dn` itself when nothing is listed; pixels replaced).
    """
    h, w = dn.shape
    xy = np.asarray(xy, np.int64).reshape(-1, 2)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    if not inside.all():
        logger.warning(
            "%d listed defective pixels lie outside the sensor; ignored", int((~inside).sum())
        )
    x, y = xy[inside, 0], xy[inside, 1]
    if not len(x):
        return dn, 0
    listed = np.zeros((h, w), bool)
    listed[y, x] = True
    total = np.zeros(len(x), np.float64)
    weight = np.zeros(len(x), np.float64)
    for (dy, dx), wgt in zip(_NEIGHBOURS, _WEIGHTS, strict=True):
        ny, nx = y + dy, x + dx
        ok = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        ok[ok] &= ~listed[ny[ok], nx[ok]]
        total[ok] += wgt * dn[ny[ok], nx[ok]]
        weight[ok] += wgt
    out = dn.copy()
    fix = weight > 0
    out[y[fix], x[fix]] = np.rint(total[fix] / weight[fix]).astype(dn.dtype)
    return out, int(fix.sum())


def encode_hot_pixel_chunk(xy: np.ndarray) -> bytes:
    """The ``hotPixelRef`` layout `parse_hot_pixel_chunk` reads (for synthetic captures)."""
    xy = np.asarray(xy, np.int64).reshape(-1, 2)
    n = len(xy)
    return (
        struct.pack("<I", n) + xy[:, 0].astype("<u2").tobytes() + xy[:, 1].astype("<u2").tobytes()
    )
