"""Disparity maps as pictures and points: the 16-bit disparity PNG (KITTI's ×256), the turbo
previews and their value range, and PLY point clouds.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hdfd_cli.errors import FormatError
from hdfd_cli.io.files import write_bytes
from hdfd_cli.io.images import read_png, write_png

DISPARITY_PNG_SCALE = 256.0
"""KITTI convention: a 16-bit disparity PNG stores round(d × 256), 0 meaning invalid."""


def write_disparity_png(
    path: str | os.PathLike[str], disparity_px: np.ndarray, compress: bool = True
) -> Path:
    """Write disparity as a 16-bit PNG holding round(d × 256); invalid (NaN, inf, ≤ 0) → 0.

    Values above 65535/256 ≈ 256 px are clipped. ``compress``: see :func:`write_png`.
    """
    d = np.asarray(disparity_px)
    if d.dtype != np.float32:  # float32 × 256 and rint are exact in float32 (and faster)
        d = d.astype(np.float64)
    if d.ndim != 2:
        raise TypeError(f"disparity must be (H, W), got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    with np.errstate(over="ignore"):  # huge float32 values become inf, then 65535
        scaled = np.where(valid, np.rint(d * DISPARITY_PNG_SCALE), 0.0)
    coded = np.clip(scaled, 0, 65535).astype(np.uint16)
    coded[valid & (coded == 0)] = 1  # a tiny valid disparity must not read back as invalid
    return write_png(path, coded, compress)


def read_disparity_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a 16-bit disparity PNG (×256) as float32 px with NaN where it stores 0.

    Raises:
        FormatError: the PNG is not single-channel 16-bit.
    """
    coded = read_png(path)
    if coded.dtype != np.uint16 or coded.ndim != 2:
        raise FormatError(
            f"{path}: a disparity PNG must be 16-bit grey, got {coded.dtype} "
            f"with shape {coded.shape}"
        )
    d = coded.astype(np.float32) / DISPARITY_PNG_SCALE
    d[coded == 0] = np.nan
    return d


def disparity_range(disparity_px: np.ndarray) -> tuple[float, float]:
    """Return (min, max) over the finite pixels (0, 1 when none are finite)."""
    d = np.asarray(disparity_px)
    finite = d[np.isfinite(d)]
    if finite.size == 0:
        return 0.0, 1.0
    return float(finite.min()), float(finite.max())


def disparity_preview(
    disparity_px: np.ndarray, value_range: tuple[float, float] | None = None
) -> np.ndarray:
    """Colour-map disparity for viewing: uint8 ``(H, W, 3)`` RGB, turbo colours, invalid black.

    ``value_range`` (low, high) in px maps low → dark blue, high → dark red; by default the
    finite minimum and maximum of this map. Use one shared range to compare maps.
    """
    import cv2

    d = np.asarray(disparity_px, dtype=np.float32)
    low, high = value_range if value_range is not None else disparity_range(d)
    span = max(float(high) - float(low), 1e-6)
    valid = np.isfinite(d)
    norm = np.where(valid, (d - low) / span, 0.0)
    levels = np.rint(np.clip(norm, 0.0, 1.0) * 255.0).astype(np.uint8)
    bgr = cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)
    bgr[~valid] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_disparity_preview(
    path: str | os.PathLike[str],
    disparity_px: np.ndarray,
    value_range: tuple[float, float] | None = None,
    compress: bool = True,
) -> Path:
    """Write :func:`disparity_preview` as an 8-bit PNG, atomically (``compress``: see
    :func:`write_png`)."""
    return write_png(path, disparity_preview(disparity_px, value_range), compress)


PLY_VERTEX = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
"""One vertex of :func:`write_ply`: float32 x, y, z then uint8 red, green, blue."""


def write_ply(path: str | os.PathLike[str], xyz: np.ndarray, rgb_u8: np.ndarray) -> Path:
    """Write a coloured point cloud as binary little-endian PLY, atomically.

    Args:
        path: the ``.ply`` file.
        xyz: (N, 3) positions (float, written as float32; hdfd uses metres).
        rgb_u8: (N, 3) uint8 colours.
    """
    xyz = np.asarray(xyz)
    rgb = np.asarray(rgb_u8)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape or rgb.dtype != np.uint8:
        raise TypeError(
            f"need (N, 3) points and (N, 3) uint8 colours, got {xyz.shape} and "
            f"{rgb.shape} {rgb.dtype}"
        )
    vertices = np.empty(len(xyz), PLY_VERTEX)
    for i, axis in enumerate("xyz"):
        vertices[axis] = xyz[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = rgb[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by hdfd\n"
        f"element vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n"
    )
    return write_bytes(path, header.encode("ascii") + vertices.tobytes())
