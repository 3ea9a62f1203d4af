"""Images: PNG 8/16-bit, the other raster formats OpenCV reads, DSLR RAW (rawpy, linear),
and their conversion to float32 ``H×W×3`` RGB in [0, 1] (BGR never leaves this module).
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.io.files import atomic_path, require_file
from hdfd_cli.io.headers import ORIENTATION_NAMES, apply_orientation, check_header
from hdfd_cli.limits import check_pixel_count

logger = logging.getLogger("hdfd_cli.io")

RASTER_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".webp", ".bmp", ".ppm", ".pgm")


RAW_SUFFIXES = (
    ".dng", ".cr2", ".cr3", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf", ".orf", ".rw2",
    ".pef", ".srw", ".3fr", ".iiq", ".rwl", ".erf", ".kdc", ".mrw", ".x3f",
)  # fmt: skip


def read_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an 8- or 16-bit image exactly as stored (also TIFF/JPEG/WebP through OpenCV).

    The header is checked first (`hdfd_cli.io.headers`): an image declaring more pixels than
    the limit (``HDFD_MAX_PIXELS``) is refused before any pixel is decoded. An EXIF
    orientation (JPEG, PNG, WebP) is applied, as image viewers do, so the pixels come back
    upright; float TIFFs (16/32/64-bit) come back as float32.

    Returns:
        uint8, uint16 or float32 array, ``(H, W)`` grey, ``(H, W, 3)`` RGB or ``(H, W, 4)``
        RGBA.

    Raises:
        InputError: the file does not exist, or it has more pixels than the limit.
        FormatError: an unrecognised or damaged header, a sample type other than unsigned
            8/16-bit or float (signed or 32-bit integer TIFFs), or OpenCV cannot decode it.
    """
    import cv2

    p = Path(path)
    require_file(p)
    header = check_header(p)  # before any pixel is allocated
    if header.kind == "tiff" and header.orientation > 4:
        raise FormatError(
            f"{p}: TIFF orientation {header.orientation} "
            f"({ORIENTATION_NAMES[header.orientation]}) cannot be decoded; save the image upright"
        )
    image = _imread_quietly(cv2, p)
    if image is None:
        raise FormatError(f"{p}: cannot decode image (corrupt file or unsupported format)")
    check_pixel_count(p, image.shape[1], image.shape[0])  # what was decoded, not only declared
    image = _supported_pixels(p, image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    if header.kind != "tiff" and header.orientation != 1:  # OpenCV turns TIFFs itself
        logger.debug(
            "%s: EXIF orientation %d (%s) applied",
            p,
            header.orientation,
            ORIENTATION_NAMES[header.orientation],
        )
        image = apply_orientation(image, header.orientation)
    return image


SUPPORTED_PIXEL_TYPES = ("uint8", "uint16", "float16", "float32", "float64")
"""Sample types an input image may have; floats become float32 (then checked finite)."""


def _supported_pixels(path: Path, image: np.ndarray) -> np.ndarray:
    """Refuse signed or 32-bit integer samples and odd channel counts; floats → float32.

    Raises:
        FormatError: the sample type or channel count is not one hdfd reads.
    """
    if image.dtype.name not in SUPPORTED_PIXEL_TYPES:
        raise FormatError(
            f"{path}: {image.dtype.name} samples are not supported (use 8- or 16-bit "
            "unsigned integers, or floats in [0, 1])"
        )
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        channels = image.shape[2] if image.ndim == 3 else image.ndim
        raise FormatError(f"{path}: {channels} channels; expected grey, RGB or RGBA")
    if image.dtype.kind == "f" and image.dtype != np.float32:
        with np.errstate(over="ignore"):  # beyond float32: inf, refused by read_image
            image = image.astype(np.float32)
    return image


def _imread_quietly(cv2, path: Path) -> np.ndarray | None:
    """``cv2.imread`` (unchanged depth and channels) with OpenCV's own logging silenced: a
    damaged file would otherwise print codec warnings on stderr beside hdfd's one line."""
    log = cv2.utils.logging
    before = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        return None
    finally:
        log.setLogLevel(before)


IMAGE_OUTPUT_SUFFIXES = {
    8: (".png", ".tif", ".tiff", ".jpg", ".jpeg"),
    16: (".png", ".tif", ".tiff"),
}
"""Suffixes an image of 8 or 16 bits per channel can be written as (OpenCV chooses the codec
by suffix; JPEG has no 16-bit form)."""


def check_output_image(path: str | os.PathLike[str], bits: int = 16) -> Path:
    """Refuse an output image path before any work: a folder, or a suffix without a
    writer for ``bits`` per channel.

    Raises:
        InputError: naming the path and the suffixes that work.
    """
    p = Path(path)
    suffixes = IMAGE_OUTPUT_SUFFIXES[bits]
    if p.is_dir():
        raise InputError(f"{p}: is a folder; give an image file name (e.g. {p / 'image.png'})")
    if p.suffix.lower() not in suffixes:
        raise InputError(
            f"{p}: cannot write {'an' if bits == 8 else 'a'} {bits}-bit image as "
            f"{p.suffix or 'a file without a suffix'}; "
            f"use {', '.join(suffixes)}"
        )
    return p


def write_png(path: str | os.PathLike[str], array: np.ndarray, compress: bool = True) -> Path:
    """Write a uint8 or uint16 grey/RGB/RGBA array as PNG (or by suffix), atomically.

    ``compress`` False stores the PNG pixels without deflate compression or filtering: about
    ten times faster to write (1.4 ms instead of 14 ms for 960×540 16-bit grey), files the
    size of the raw pixels.

    Raises:
        TypeError: the array is not uint8/uint16 (floats are never quantised silently; use
            :func:`write_image` to quantise on purpose) or has an unsupported shape.
        FormatError: OpenCV failed to write the file.
    """
    import cv2

    a = np.asarray(array)
    if a.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_png needs uint8 or uint16 pixels, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_RGBA2BGRA)
    elif a.ndim != 2:
        raise TypeError(f"write_png needs (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    final = check_output_image(path, 8 if a.dtype == np.uint8 else 16)
    params = [] if compress else _png_stored_params(cv2)
    with atomic_path(final) as tmp:
        try:
            written = cv2.imwrite(str(tmp), a, params)
        except cv2.error as err:
            reason = (str(err).strip().splitlines() or ["OpenCV error"])[-1][:160]
            raise FormatError(f"{final}: OpenCV could not write the image ({reason})") from None
        if not written:
            raise FormatError(f"{final}: OpenCV could not write the image")
    return final


def png_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """(width, height) px from a PNG file's header (no decoding); None for a file that is not
    a ``.png`` or whose header is damaged."""
    p = Path(path)
    if p.suffix.lower() != ".png":
        return None
    with p.open("rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


def _png_stored_params(cv2) -> list[int]:
    """imwrite flags for an uncompressed PNG: zlib level 0 and no row filter (choosing the
    filters costs as much as compressing; OpenCV builds without the filter flag keep it)."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, 0]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    return params


def to_float_rgb(pixels: np.ndarray) -> np.ndarray:
    """Convert integer or float pixels to float32 ``(H, W, 3)`` RGB in [0, 1].

    Grey becomes three equal channels; an alpha channel is dropped.
    """
    a = np.asarray(pixels)
    if a.dtype in (np.uint8, np.uint16):  # one pass, same float32 values as astype then /
        out = np.divide(a, np.float32(np.iinfo(a.dtype).max), dtype=np.float32)
    elif np.issubdtype(a.dtype, np.floating):
        out = a.astype(np.float32)
    else:
        raise TypeError(f"unsupported pixel type {a.dtype}")
    if out.ndim == 2:
        out = np.repeat(out[:, :, None], 3, axis=2)
    elif out.ndim == 3 and out.shape[2] == 4:
        out = out[:, :, :3]
    elif out.ndim == 3 and out.shape[2] == 1:
        out = np.repeat(out, 3, axis=2)
    return np.ascontiguousarray(out)


def read_image(
    path: str | os.PathLike[str], raw_white_balance: list[float] | None = None
) -> np.ndarray:
    """Read any supported image as float32 ``(H, W, 3)`` RGB in [0, 1].

    PNG (8/16-bit), TIFF, JPEG, WebP and friends are returned as stored (normally
    sRGB-encoded). DSLR RAW files (``.dng``, ``.cr2``, ``.nef``, …) are developed linearly
    by :func:`read_raw` with ``raw_white_balance`` (camera white balance when ``None``).

    Raises:
        InputError: missing file or unknown suffix.
        FormatError: undecodable file, or a float image with NaN or infinite pixels.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in RAW_SUFFIXES:
        return read_raw(p, white_balance=raw_white_balance)
    if suffix not in RASTER_SUFFIXES:
        raise InputError(f"{p}: unsupported image type {suffix!r}")
    rgb = to_float_rgb(read_png(p))
    if not np.isfinite(rgb).all():
        bad = int((~np.isfinite(rgb)).any(axis=2).sum())
        raise FormatError(f"{p}: {bad} pixels are NaN or infinite (a float image must be finite)")
    return rgb


def write_image(path: str | os.PathLike[str], rgb: np.ndarray, bits: int = 16) -> Path:
    """Quantise a float image in [0, 1] to ``bits`` (8 or 16) per channel and write it.

    Values outside [0, 1] are clipped; NaN is refused.
    """
    a = np.asarray(rgb)
    if not np.issubdtype(a.dtype, np.floating):
        raise TypeError(f"write_image needs float pixels in [0, 1], got {a.dtype}")
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: image has NaN or infinite pixels")
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    top = 255.0 if bits == 8 else 65535.0
    dtype = np.uint8 if bits == 8 else np.uint16
    return write_png(path, np.rint(np.clip(a, 0.0, 1.0) * top).astype(dtype))


def raw_camera_white_balance(path: str | os.PathLike[str]) -> list[float]:
    """Return the as-shot white-balance multipliers (R, G, B, G2) of a RAW file."""
    raw = _open_raw(Path(path))
    with raw:
        return [float(v) for v in raw.camera_whitebalance]


def read_raw(path: str | os.PathLike[str], white_balance: list[float] | None = None) -> np.ndarray:
    """Develop a DSLR RAW file to *linear* float32 ``(H, W, 3)`` RGB in [0, 1].

    LibRaw (through rawpy) demosaics with gamma 1, no auto-brightening, 16-bit output.
    ``white_balance`` (four multipliers) fixes the white balance — pass the same list for
    every image of a triplet so their colours agree; ``None`` uses the camera's as-shot one.
    """
    p = Path(path)
    raw = _open_raw(p)
    kwargs: dict[str, Any] = {"output_bps": 16, "gamma": (1, 1), "no_auto_bright": True}
    if white_balance is None:
        kwargs["use_camera_wb"] = True
    else:
        kwargs["user_wb"] = [float(v) for v in white_balance]
    with raw:
        _check_raw_size(p, raw)
        try:
            rgb16 = raw.postprocess(**kwargs)
        except Exception as err:  # rawpy raises its own LibRaw* exception family
            raise FormatError(f"{p}: cannot develop RAW file ({err})") from None
    return to_float_rgb(rgb16)


def _check_raw_size(path: Path, raw) -> None:
    """The pixel limit on a RAW file's developed size (and its sensor's), before developing."""
    try:
        sizes = raw.sizes
        width, height = max(sizes.width, sizes.iwidth), max(sizes.height, sizes.iheight)
        sensor = (sizes.raw_width, sizes.raw_height)
    except Exception as err:  # a LibRaw error on a damaged file
        raise FormatError(f"{path}: not a readable RAW file ({err})") from None
    check_pixel_count(path, width, height)
    check_pixel_count(f"{path} (sensor)", *sensor)


def _open_raw(path: Path):
    import rawpy

    require_file(path)
    try:
        return rawpy.imread(str(path))
    except Exception as err:  # LibRawFileUnsupportedError, LibRawIOError, ...
        raise FormatError(f"{path}: not a readable RAW file ({err})") from None
