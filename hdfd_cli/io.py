"""Files ↔ numpy: PFM, PNG 8/16-bit, disparity PNG, previews, DSLR RAW, JSON, triplets.

Layer 0 of the package: imports numpy, OpenCV and (lazily) rawpy, never torch.

Conventions (see DESIGN.md):

* Images in memory are float32 ``H×W×3`` **RGB** in [0, 1]; BGR never leaves this module.
  PNG/JPEG/TIFF pixels are returned as stored (sRGB-encoded for ordinary photographs);
  DSLR RAW files are returned as *linear* RGB.
* Disparity maps are float32 ``H×W`` in pixels, positive, left view as reference; invalid
  pixels are NaN or inf.
* Every writer goes through :func:`atomic_path`: the data is written under a temporary name
  in the destination folder (keeping the real suffix, which OpenCV needs to pick a codec) and
  renamed into place, so an interrupted or failed write never leaves a file that looks done.

A *triplet* is a folder::

    <triplet>/
      left.png        all-focus left view   (8- or 16-bit; .tif/.jpg/RAW also read)
      right.png       all-focus right view
      defocus.png     defocused left view
      disparity.pfm   ground-truth left disparity, px (optional)
      meta.json       how it was made (optional for user captures)

A *dataset* is a folder with ``train/`` and ``test/`` folders of triplets and a
``manifest.json`` written last.
"""

from __future__ import annotations

import contextlib
import glob
import json
import logging
import os
import re
import secrets
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lock import TEMP_HEX_DIGITS, TEMP_TAG

logger = logging.getLogger(__name__)

IMAGE_NAMES = ("left", "right", "defocus")
"""The three images of a triplet, by file stem."""

RASTER_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".webp", ".bmp", ".ppm", ".pgm")
RAW_SUFFIXES = (
    ".dng", ".cr2", ".cr3", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf", ".orf", ".rw2",
    ".pef", ".srw", ".3fr", ".iiq", ".rwl", ".erf", ".kdc", ".mrw", ".x3f",
)  # fmt: skip
DISPARITY_PNG_SCALE = 256.0
"""KITTI convention: a 16-bit disparity PNG stores round(d × 256), 0 meaning invalid."""


# ----------------------------------------------------------------------------- atomic writes


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it into place when the block succeeds.

    The temporary name keeps the real suffix (``.left.hdfd-tmp-<16 hex digits>.png``) so
    that writers that choose a codec by extension still work; the ``hdfd-tmp`` tag and the
    exact digit count are what `lock.remove_orphans` recognises, so a user's own
    ``.notes.tmp-backup.txt`` is never taken for one. If the block raises, or leaves no file behind,
    the temporary file is removed and nothing appears at ``path``.

    Raises:
        FormatError: the block finished without writing the temporary file.
    """
    final = Path(path)
    token = secrets.token_hex(TEMP_HEX_DIGITS // 2)
    tmp = final.with_name(f".{final.stem}.{TEMP_TAG}{token}{final.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise FormatError(f"{final}: the writer produced no file")
        os.replace(tmp, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and return the path."""
    final = Path(path)
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)
    return final


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file.

    Raises:
        InputError: the file does not exist.
        FormatError: the file is not valid JSON.
    """
    p = Path(path)
    _require_file(p)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FormatError(f"{p}: not valid JSON ({err})") from None
    except RecursionError:
        raise FormatError(f"{p}: not valid JSON (nested too deeply)") from None


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as pretty JSON (sorted keys, 2-space indent) atomically.

    NaN and infinity are refused (they are not JSON); convert them to ``None`` first.
    """
    text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"
    return write_bytes(path, text.encode("utf-8"))


def _require_file(path: Path) -> None:
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "no such file"
        raise InputError(f"{path}: {what}")


# ----------------------------------------------------------------------------- PFM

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
    _require_file(p)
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


# ----------------------------------------------------------------------------- PLY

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


# ----------------------------------------------------------------------------- PNG and images


def read_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an 8- or 16-bit image exactly as stored (also TIFF/JPEG through OpenCV).

    Returns:
        uint8 or uint16 array, ``(H, W)`` grey, ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA.

    Raises:
        InputError: the file does not exist.
        FormatError: OpenCV cannot decode it.
    """
    import cv2

    p = Path(path)
    _require_file(p)
    image = _imread_quietly(cv2, p)
    if image is None:
        raise FormatError(f"{p}: cannot decode image (corrupt file or unsupported format)")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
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
    final = Path(path)
    params = [] if compress else _png_stored_params(cv2)
    with atomic_path(final) as tmp:
        if not cv2.imwrite(str(tmp), a, params):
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


# ----------------------------------------------------------------------------- DSLR RAW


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
    try:
        with raw:
            rgb16 = raw.postprocess(**kwargs)
    except Exception as err:  # rawpy raises its own LibRaw* exception family
        raise FormatError(f"{p}: cannot develop RAW file ({err})") from None
    return to_float_rgb(rgb16)


def _open_raw(path: Path):
    import rawpy

    _require_file(path)
    try:
        return rawpy.imread(str(path))
    except Exception as err:  # LibRawFileUnsupportedError, LibRawIOError, ...
        raise FormatError(f"{path}: not a readable RAW file ({err})") from None


# ----------------------------------------------------------------------------- disparity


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


# ----------------------------------------------------------------------------- triplets


@dataclass
class Triplet:
    """One sample: the all-focus stereo pair, the defocused left view, optional ground truth.

    Images are float32 ``(H, W, 3)`` RGB in [0, 1] (``None`` when not loaded); ``disparity``
    is float32 ``(H, W)`` px with NaN/inf where invalid, or ``None``.
    """

    left: np.ndarray | None = None
    right: np.ndarray | None = None
    defocus: np.ndarray | None = None
    disparity: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def image(self, name: str) -> np.ndarray:
        """Return the image called ``name`` (``left``, ``right`` or ``defocus``)."""
        value = getattr(self, name)
        if value is None:
            raise InputError(f"{self.path}: triplet has no {name} image loaded")
        return value

    @property
    def size_hw(self) -> tuple[int, int]:
        """(H, W) of the loaded images."""
        for name in IMAGE_NAMES:
            value = getattr(self, name)
            if value is not None:
                return value.shape[0], value.shape[1]
        if self.disparity is not None:
            return self.disparity.shape
        raise InputError(f"{self.path}: triplet has nothing loaded")


def write_triplet(out_dir: str | os.PathLike[str], triplet: Triplet, bits: int = 16) -> Path:
    """Write a triplet folder: the images present, ``disparity.pfm`` if any, ``meta.json`` last.

    Every file is written atomically, and ``meta.json`` only after all the others, so a folder
    with ``meta.json`` is complete.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in IMAGE_NAMES:
        image = getattr(triplet, name)
        if image is not None:
            write_image(out / f"{name}.png", image, bits=bits)
    if triplet.disparity is not None:
        write_pfm(out / "disparity.pfm", triplet.disparity.astype(np.float32))
    write_json(out / "meta.json", triplet.meta)
    return out


def find_image(triplet_dir: Path, stem: str) -> Path | None:
    """Find ``<stem>.<any supported suffix>`` in a triplet folder (None when absent).

    Raises:
        InputError: several files share the stem (``left.png`` and ``left.jpg``).
    """
    found = [
        p
        for p in sorted(triplet_dir.glob(f"{stem}.*"))
        if p.suffix.lower() in RASTER_SUFFIXES + RAW_SUFFIXES
    ]
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise InputError(f"{triplet_dir}: ambiguous {stem} image ({names})")
    return found[0] if found else None


def is_triplet_dir(path: Path) -> bool:
    """True when ``path`` is a folder holding at least a left or defocused image."""
    return path.is_dir() and any(find_image(path, stem) is not None for stem in ("left", "defocus"))


def read_triplet(
    triplet_dir: str | os.PathLike[str],
    images: Iterable[str] = IMAGE_NAMES,
    need_disparity: bool = False,
    read_disparity: bool = True,
    ground_truth_px: np.ndarray | None = None,
) -> Triplet:
    """Read and validate a triplet folder.

    Args:
        triplet_dir: the folder.
        images: which of ``left``, ``right``, ``defocus`` to load; each must exist.
        need_disparity: require ``disparity.pfm`` (otherwise it is loaded when present).
        read_disparity: with False (and not ``need_disparity``) ``disparity.pfm`` is not
            read even when present (``Triplet.disparity`` is None), for callers that never
            use the ground truth.
        ground_truth_px: the folder's ``disparity.pfm`` already read (by
            :func:`read_ground_truth`): used instead of reading the file again (its size is
            still checked against the images).

    Raises:
        InputError: a required file is missing, the sizes differ, or the disparity is not a
            usable ``(H, W)`` map (no valid pixel, or negative values).
        FormatError: a file cannot be decoded.
    """
    folder = Path(triplet_dir)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such triplet folder")
    paths = _triplet_image_paths(folder, tuple(images))
    white_balance = _shared_raw_white_balance(paths)
    loaded, depths = {}, {}
    for name, p in paths.items():
        loaded[name], depths[name] = _read_with_depth(p, white_balance)
    _check_bit_depths(folder, paths, depths)
    wanted = read_disparity or need_disparity
    disparity = ground_truth_px
    if disparity is None and wanted:
        disparity = _read_triplet_disparity(folder, need_disparity)
    meta_path = folder / "meta.json"
    meta = read_json(meta_path) if meta_path.is_file() else {}
    if not isinstance(meta, dict):
        raise FormatError(f"{meta_path}: must hold a JSON object, got {type(meta).__name__}")
    triplet = Triplet(disparity=disparity, meta=meta, path=folder, **loaded)
    _check_triplet_sizes(triplet)
    return triplet


def _triplet_image_paths(folder: Path, names: tuple[str, ...]) -> dict[str, Path]:
    paths = {}
    for name in names:
        if name not in IMAGE_NAMES:
            raise ValueError(f"unknown triplet image {name!r}; expected one of {IMAGE_NAMES}")
        found = find_image(folder, name)
        if found is None:
            raise InputError(f"{folder}: missing {name} image ({name}.png or similar)")
        paths[name] = found
    return paths


def _read_with_depth(path: Path, white_balance: list[float] | None) -> tuple[np.ndarray, str]:
    """`read_image` plus the stored sample type (``uint8``, ``uint16``...; ``raw`` for RAW)."""
    if path.suffix.lower() in RAW_SUFFIXES:
        return read_raw(path, white_balance=white_balance), "raw"
    if path.suffix.lower() not in RASTER_SUFFIXES:
        raise InputError(f"{path}: unsupported image type {path.suffix.lower()!r}")
    pixels = read_png(path)
    return to_float_rgb(pixels), str(pixels.dtype)


def _check_bit_depths(folder: Path, paths: dict[str, Path], depths: dict[str, str]) -> None:
    """Warn when the stereo pair was stored at different bit depths (8- beside 16-bit).

    The views are then quantised differently (a 16-bit left view beside an 8-bit right one
    usually means one was re-saved); the defocused image may differ (exposure matching and
    DSLR captures make that common). RAW images (developed to 16 bits) are not compared.
    """
    pair = {n: depths[n] for n in ("left", "right") if n in depths and depths[n] != "raw"}
    if len(set(pair.values())) > 1:
        listing = ", ".join(f"{paths[n].name} {_depth_text(d)}" for n, d in pair.items())
        logger.warning(
            "%s: the stereo pair differs in bit depth (%s); the views are quantised differently",
            folder,
            listing,
        )


def _depth_text(dtype: str) -> str:
    return {"uint8": "8-bit", "uint16": "16-bit"}.get(dtype, dtype)


def _shared_raw_white_balance(paths: dict[str, Path]) -> list[float] | None:
    """One white balance for all RAW images of a triplet: the first RAW image's as-shot one."""
    raws = [p for p in paths.values() if p.suffix.lower() in RAW_SUFFIXES]
    return raw_camera_white_balance(raws[0]) if raws else None


def read_ground_truth(triplet_dir: str | os.PathLike[str]) -> np.ndarray:
    """A triplet's ``disparity.pfm``, checked: float32 ``(H, W)`` px, NaN/inf where invalid.

    Raises:
        InputError: the file is missing, has several channels, no finite pixel or negative
            values.
        FormatError: it is not a readable PFM.
    """
    return _read_triplet_disparity(Path(triplet_dir), need_disparity=True)


def _read_triplet_disparity(folder: Path, need_disparity: bool) -> np.ndarray | None:
    path = folder / "disparity.pfm"
    if not path.is_file():
        if need_disparity:
            raise InputError(f"{folder}: missing ground truth disparity.pfm")
        return None
    disparity = read_pfm(path)
    if disparity.ndim != 2:
        raise InputError(f"{path}: disparity must have one channel, found {disparity.shape[2]}")
    finite = np.isfinite(disparity)
    if not finite.any():
        raise InputError(f"{path}: disparity has no valid (finite) pixel")
    if (disparity[finite] < 0).any():
        raise InputError(f"{path}: disparity has negative values (expected positive px)")
    return disparity


def _check_triplet_sizes(triplet: Triplet) -> None:
    sizes = {
        name: getattr(triplet, name).shape[:2]
        for name in IMAGE_NAMES
        if getattr(triplet, name) is not None
    }
    if triplet.disparity is not None:
        sizes["disparity"] = triplet.disparity.shape
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{n} {w}×{h}" for n, (h, w) in sizes.items())
        raise InputError(f"{triplet.path}: images differ in size ({listing})")


def find_triplets(paths: Iterable[str | os.PathLike[str]], split: str | None = None) -> list[Path]:
    """Expand triplet folders, dataset folders and parents of triplets into triplet folders.

    Args:
        paths: triplet folders, dataset folders (``train/`` and ``test/`` inside) or folders
            whose sub-folders are triplets; glob patterns among them (quoted, so the shell
            left them alone) are expanded here (:func:`expand_globs`).
        split: with a dataset folder, only this split (``"train"`` or ``"test"``).

    Returns:
        Sorted, de-duplicated triplet folders.

    Raises:
        InputError: a path does not exist, a pattern matches nothing, or a path holds no
            triplet.
    """
    found: set[Path] = set()
    for path in expand_globs(paths):
        if not path.exists():
            raise InputError(f"{path}: no such file or folder")
        triplets = _triplets_under(path, split)
        if not triplets:
            where = f" (split {split!r})" if split else ""
            raise InputError(
                f"{path}: no triplet found{where} (expected left.png/defocus.png "
                "in the folder, in its sub-folders, or in train/ and test/)"
            )
        found.update(triplets)
    if not found:
        raise InputError("no input triplets given")
    return sorted(found)


GLOB_CHARACTERS = "*?["


def expand_globs(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Replace each glob pattern (``data/j*``, ``runs/*/test``) by its matches, sorted.

    A path that exists as written is never treated as a pattern (a folder named ``[1]``).

    Raises:
        InputError: a pattern matches nothing.
    """
    expanded: list[Path] = []
    for raw_path in paths:
        text = os.fspath(raw_path)
        if not any(c in text for c in GLOB_CHARACTERS) or Path(text).exists():
            expanded.append(Path(text))
            continue
        matches = sorted(glob.glob(text))
        if not matches:
            raise InputError(f"{text}: no file or folder matches this pattern")
        expanded += [Path(m) for m in matches]
    return expanded


def _triplets_under(path: Path, split: str | None) -> list[Path]:
    if is_triplet_dir(path):
        return [path]
    if not path.is_dir():
        return []
    splits = [s for s in ("train", "test") if (path / s).is_dir()]
    if splits:
        chosen = [split] if split else splits
        listed = manifest_samples(path)
        found = [t for s in chosen if (path / s).is_dir() for t in _child_triplets(path / s)]
        if listed is None:
            return found
        kept = [t for t in found if t.name in listed.get(t.parent.name, ())]
        if len(kept) < len(found):
            logger.warning(
                "%s: %d triplet folder(s) not in manifest.json ignored",
                path,
                len(found) - len(kept),
            )
        return kept
    return _child_triplets(path)


def manifest_samples(dataset: Path) -> dict[str, set[str]] | None:
    """Sample names per split listed in ``dataset/manifest.json`` (None without a manifest).

    A dataset is what its manifest says: folders it does not list (left by an earlier run
    that asked for more samples) are not part of it.

    Raises:
        FormatError: the manifest is not valid JSON or has no ``samples`` listing.
    """
    path = dataset / "manifest.json"
    if not path.is_file():
        return None
    manifest = read_json(path)
    samples = manifest.get("samples") if isinstance(manifest, dict) else None
    if not isinstance(samples, dict) or not all(
        isinstance(entries, list)
        and all(isinstance(e, dict) and isinstance(e.get("name"), str) for e in entries)
        for entries in samples.values()
    ):
        raise FormatError(f"{path}: not an hdfd manifest (no samples listing of names per split)")
    return {str(split): {e["name"] for e in entries} for split, entries in samples.items()}


def _child_triplets(folder: Path) -> list[Path]:
    return [child for child in sorted(folder.iterdir()) if is_triplet_dir(child)]
