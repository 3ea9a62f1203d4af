"""What `lf-extract` writes besides the optics: encoded PNGs, the 4D light field, ESLF.

Colour modes (``--color``):

* ``srgb``: clipped to [0, 1] and sRGB-encoded (the F01 metadata's gamma 0.4167 = 1/2.4 is
  the sRGB exponent); PNGs carry no colour chunk (PNG's default is sRGB);
* ``linear``: the linear values scaled by 1 / `LINEAR_PNG_RANGE` (PNG 65535 = 4 × the white
  image's level), always 16-bit, with a ``gAMA`` chunk of 1.0 and a ``cHRM`` chunk of the
  sRGB primaries and D65 white, so that colour-managed readers decode them as linear light;
  nothing is clipped but negatives and values above the range. ``lightfield.npy`` is then
  float16 *linear* and not clipped at all.

View axes (``--view-axes``): the decoder samples view (v, u) at ``((u − c)·â + (v − c)·n̂)``
from each lenslet centre (â along the lenslet rows, n̂ down across them): the *sensor*
convention, LF Toolbox's ``[t, s, v, u]`` order (s, t grow with the sample's sensor x, y).
``flipped`` reverses both view axes (u → N − 1 − u, v → N − 1 − v): views ordered by where
they look from in the main lens when the micro-images are inverted images of it. The
convention renames views and flips the sign of every per-view disparity the tool reads or
writes; the triplet does not change.

ESLF (``--eslf``, ``lightfield.eslf.png``): the lenslet-major mosaic of the Stanford light-field
archive and LF Toolbox's ``LFReadESLF``: pixel ``(Y·N + v, X·N + u)`` holds view (v, u) at
spatial pixel (Y, X), N = views per axis; alpha is 0 on the views the decoder marks invalid
(read with ``LFReadESLF(name, [N N], true)``).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli.choices import VIEW_AXES as VIEW_AXES
from hdfd_cli.color import linear_to_srgb
from hdfd_cli.errors import FormatError
from hdfd_cli.io import atomic_path, write_bytes

#: --color linear: PNG value 65535 is this linear level (1 = the white image's level)
LINEAR_PNG_RANGE = 4.0
#: light fields with more values than this are tiled into an 8-bit views.png (sRGB mode)
BIG_TILES_VALUES = 5e7


def view_axis_sign(view_axes: str) -> float:
    """+1 for the sensor convention, −1 for flipped (the sign of per-view disparities)."""
    if view_axes not in VIEW_AXES:
        raise ValueError(f"view axes {view_axes!r} not in {VIEW_AXES}")
    return 1.0 if view_axes == "sensor" else -1.0


def in_convention(array: np.ndarray, view_axes: str) -> np.ndarray:
    """A (V, U, ...) array of views re-indexed into the convention (a view, no copy)."""
    return array if view_axes == "sensor" else array[::-1, ::-1]


def display(linear: np.ndarray) -> np.ndarray:
    """Linear RGB → sRGB-encoded float32 in [0, 1] (clipped)."""
    return linear_to_srgb(np.clip(linear, 0.0, 1.0)).astype(np.float32)


def encode(linear: np.ndarray, color: str) -> np.ndarray:
    """Float image in [0, 1] for a PNG: sRGB-encoded and clipped, or linear / range."""
    if color == "linear":
        return np.clip(linear / LINEAR_PNG_RANGE, 0.0, 1.0).astype(np.float32)
    return display(linear)


def quantise(img: np.ndarray, bits: int) -> np.ndarray:
    """[0, 1] floats → uint8 / uint16 (rounded), as `hdfd_cli.io.write_image` does."""
    top, dtype = (255.0, np.uint8) if bits == 8 else (65535.0, np.uint16)
    return np.rint(np.clip(img, 0.0, 1.0) * top).astype(dtype)


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    """One PNG chunk: length, type, data, CRC-32 of type + data."""
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def linear_chunks() -> list[bytes]:
    """``gAMA`` 1.0 and ``cHRM`` (sRGB primaries, D65 white): "this PNG is linear sRGB"."""
    chrm = (31270, 32900, 64000, 33000, 30000, 60000, 15000, 6000)  # ×1e-5: W, R, G, B (x, y)
    return [
        png_chunk(b"gAMA", struct.pack(">I", 100000)),
        png_chunk(b"cHRM", struct.pack(">8I", *chrm)),
    ]


def png_bytes(pixels: np.ndarray, chunks: list[bytes] = ()) -> bytes:
    """Encode uint8/uint16 grey/RGB/RGBA pixels as PNG with extra chunks after IHDR.

    Raises:
        FormatError: OpenCV could not encode them.
    """
    a = pixels
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise FormatError("OpenCV could not encode a PNG")
    data = buf.tobytes()
    if not chunks:
        return data
    end_ihdr = 8 + 8 + 13 + 4  # signature, IHDR length + type, IHDR data, CRC
    return data[:end_ihdr] + b"".join(chunks) + data[end_ihdr:]


def write_png(path: Path, pixels: np.ndarray, color: str) -> Path:
    """Write pixels as PNG atomically; linear ones say so (`linear_chunks`)."""
    return write_bytes(path, png_bytes(pixels, linear_chunks() if color == "linear" else []))


def write_image(path: Path, linear: np.ndarray, color: str, bits: int) -> Path:
    """Encode (`encode`), quantise and write one linear RGB image."""
    return write_png(
        path, quantise(encode(linear, color), 16 if color == "linear" else bits), color
    )


def write_lightfield(
    out: Path,
    views: np.ndarray,
    valid: np.ndarray,
    color: str,
    bits: int,
    view_axes: str,
    tiles: bool = True,
    eslf: bool = False,
) -> list[Path]:
    """``lightfield.npy``, ``views.png`` (tiled, row v, column u) and ``lightfield.eslf.png``.

    Args:
        views: float32 (V, U, H, W, 3) linear RGB, not clipped, in the sensor convention.
        valid: bool (V, U) views the decoder trusts.
        tiles: write lightfield.npy and views.png; eslf: write the ESLF mosaic.

    ``lightfield.npy`` is float16 (V, U, H, W, 3): sRGB-encoded and clipped, or (linear)
    linear and not clipped. Everything is in the `view_axes` convention.
    """
    lf = in_convention(views, view_axes)
    ok = in_convention(valid, view_axes)
    n_v, n_u, h, w, _ = lf.shape
    files = []
    if tiles:
        with atomic_path(out / "lightfield.npy") as tmp:
            np.save(tmp, _npy_values(lf, color))
        files.append(out / "lightfield.npy")
        big = n_v * n_u * h * w * 3 > BIG_TILES_VALUES and color != "linear"
        tile_bits = 8 if bits == 8 or big else 16
        grid = np.empty((n_v * h, n_u * w, 3), np.uint8 if tile_bits == 8 else np.uint16)
        for v in range(n_v):
            for u in range(n_u):
                grid[v * h : (v + 1) * h, u * w : (u + 1) * w] = quantise(
                    encode(lf[v, u], color), tile_bits
                )
        files.append(write_png(out / "views.png", grid, color))
        del grid
    if eslf:
        files.append(write_eslf(out / "lightfield.eslf.png", lf, ok, color, bits))
    return files


def _npy_values(lf: np.ndarray, color: str) -> np.ndarray:
    out = np.empty(lf.shape, np.float16)
    for v in range(lf.shape[0]):
        for u in range(lf.shape[1]):
            out[v, u] = lf[v, u] if color == "linear" else display(lf[v, u])
    return out


def write_eslf(path: Path, lf: np.ndarray, valid: np.ndarray, color: str, bits: int) -> Path:
    """The ESLF mosaic of a (V, U, H, W, 3) light field (module docstring), RGBA."""
    n_v, n_u, h, w, _ = lf.shape
    b = 16 if color == "linear" else bits
    dtype = np.uint8 if b == 8 else np.uint16
    mosaic = np.empty((h, n_v, w, n_u, 4), dtype)
    for v in range(n_v):
        for u in range(n_u):
            mosaic[:, v, :, u, :3] = quantise(encode(lf[v, u], color), b)
            mosaic[:, v, :, u, 3] = np.iinfo(dtype).max if valid[v, u] else 0
    return write_png(path, mosaic.reshape(h * n_v, w * n_u, 4), color)


def read_eslf(path: Path, n_views: int) -> np.ndarray:
    """(V, U, H, W, C) views of an ESLF mosaic (the inverse of `write_eslf`; for tests)."""
    from hdfd_cli.io import read_png

    img = read_png(path)
    h, w = img.shape[0] // n_views, img.shape[1] // n_views
    c = img.shape[2] if img.ndim == 3 else 1
    blocks = img[: h * n_views, : w * n_views].reshape(h, n_views, w, n_views, c)
    return blocks.transpose(1, 3, 0, 2, 4)
