"""Lytro light-field files: the LFP/LFR container, frame metadata by camera generation, raw bits.

Container (both generations, calibration archives too; all integers big-endian)::

    file header  16 B : b"\\x89LFP\\r\\n\\x1a\\n", u32 version (1), u32 header length (0)
    section      96 B : magic b"\\x89LFM..." (table of contents) or b"\\x89LFC..." (chunk),
                        u32 0, u32 data length N, name "sha1-<40 hex>" NUL-padded to 80 B
                 N B  : data; its SHA-1 is the name
                 0-15 : NUL padding to the next 16-byte boundary

Sections are found by magic, never by position or count; the table of contents (TOC, a JSON
document) names every chunk by its ``sha1-...`` reference. F01 camera files put the TOC first;
Illum ``.lfr`` files put it after their 11 chunks; Desktop-exported Illum ``.lfp`` files also
carry the white image (``modulationDataRef``); calibration archives (``data.C.0`` ...) list files.

Frame metadata paths differ by generation: F01 (and the Illum's ``B01`` white images) keep the
raw description under ``image.rawDetails``; the Illum puts it directly under ``image``.
Raw packing: F01 12-bit "big" (2 pixels in 3 bytes), Illum 10-bit "little" (4 pixels in 5 bytes).

This module reads and writes all of the above; it imports numpy but neither torch nor cv2.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError, InputError

logger = logging.getLogger(__name__)

FILE_MAGIC = b"\x89LFP\r\n\x1a\n"
LFM_MAGIC = b"\x89LFM\r\n\x1a\n"
LFC_MAGIC = b"\x89LFC\r\n\x1a\n"
FILE_HEADER_BYTES = 16
SECTION_HEADER_BYTES = 96
NAME_FIELD_BYTES = 80
ALIGN_BYTES = 16

#: camera model -> (generation, metadata path style)
CAMERA_MODELS = {
    "F01": ("F01", "rawDetails"),
    "ILLUM": ("ILLUM", "flat"),
    "B01": ("ILLUM", "rawDetails"),
}
#: views per axis the decoder samples by default (LFToolbox: 11 on the F01, 15 on the Illum)
DEFAULT_VIEWS = {"F01": 11, "ILLUM": 15}
_BAYER_CODES = ("r", "gr", "gb", "b")


# ---------------------------------------------------------------------------------------------
# container


@dataclass(frozen=True)
class Section:
    """One section of a container: kind "LFM" or "LFC", its reference name, data offset, length."""

    kind: str
    ref: str
    offset: int
    length: int


@dataclass
class Container:
    """A parsed container: the file bytes, its sections and its table of contents (JSON)."""

    path: Path
    data: bytes
    sections: list[Section]
    toc: dict

    @property
    def refs(self) -> dict[str, Section]:
        """Chunk reference name -> section."""
        return {s.ref: s for s in self.sections if s.kind == "LFC"}

    def chunk(self, ref: str, what: str) -> memoryview:
        """The data bytes of the chunk named `ref` (`what` names it in errors)."""
        if not isinstance(ref, str):
            raise FormatError(f"{self.path}: table of contents gives no reference for {what}")
        section = self.refs.get(ref)
        if section is None:
            raise FormatError(
                f"{self.path}: table of contents points {what} at {ref}, which is not in the file"
            )
        return memoryview(self.data)[section.offset : section.offset + section.length]

    def json_chunk(self, ref: str, what: str) -> dict:
        """The chunk named `ref` decoded as JSON."""
        return _parse_json(bytes(self.chunk(ref, what)), f"{self.path}: {what}")


def sha1_ref(data: bytes | memoryview) -> str:
    """The reference name of a chunk: ``"sha1-"`` + the SHA-1 of its bytes in lowercase hex."""
    return "sha1-" + hashlib.sha1(data).hexdigest()


def _parse_json(raw: bytes, where: str) -> dict:
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(f"{where} is not valid JSON ({err})") from None
    if not isinstance(obj, dict):
        raise FormatError(f"{where} is JSON but not an object")
    return obj


def scan_sections(data: bytes, path: Path, verify: bool = True) -> list[Section]:
    """Find every section of a container by its magic.

    Args:
        data: the whole file.
        path: file name for error messages.
        verify: check each section's SHA-1 against its name.

    Raises:
        FormatError: not a Lytro container, truncated section, SHA-1 mismatch, stray bytes.
    """
    if len(data) < FILE_HEADER_BYTES or data[:8] != FILE_MAGIC:
        raise FormatError(f"{path}: not a Lytro LFP/LFR file (bad file magic)")
    header_len = struct.unpack(">I", data[12:16])[0]
    pos = FILE_HEADER_BYTES + header_len
    sections = []
    while True:
        pos = _skip_padding(data, pos)
        if pos >= len(data):
            return sections
        sections.append(_read_section(data, pos, path, verify))
        last = sections[-1]
        pos = last.offset + last.length


def _skip_padding(data: bytes, pos: int) -> int:
    """Skip NUL bytes (alignment padding) from `pos`; tolerant of any padding length."""
    n = len(data)
    while pos < n and data[pos] == 0:
        end = min(n, pos + 4096)
        rest = data[pos:end].lstrip(b"\x00")
        pos = end - len(rest)
    return pos


def _read_section(data: bytes, pos: int, path: Path, verify: bool) -> Section:
    magic = data[pos : pos + 8]
    kinds = {LFM_MAGIC: "LFM", LFC_MAGIC: "LFC"}
    if magic not in kinds:
        raise FormatError(f"{path}: unexpected bytes at offset {pos} (no section magic)")
    if pos + SECTION_HEADER_BYTES > len(data):
        raise FormatError(f"{path}: truncated section header at offset {pos}")
    length = struct.unpack(">Q", data[pos + 8 : pos + 16])[0]
    name = data[pos + 16 : pos + SECTION_HEADER_BYTES].rstrip(b"\x00").decode("ascii", "replace")
    start = pos + SECTION_HEADER_BYTES
    if start + length > len(data):
        raise FormatError(
            f"{path}: truncated section {name or '?'} at offset {pos} "
            f"(declares {length} bytes, {len(data) - start} present)"
        )
    if verify and name.startswith("sha1-"):
        actual = sha1_ref(memoryview(data)[start : start + length])
        if actual != name:
            raise FormatError(
                f"{path}: sha1 mismatch in section at offset {pos} (name {name}, data {actual})"
            )
    return Section(kinds[magic], name, start, length)


def read_container(path: str | Path, verify: bool = True) -> Container:
    """Read a Lytro container (.lfp, .lfr, data.C.*) and its table of contents.

    Raises:
        FormatError: see `scan_sections`; also a missing or non-JSON table of contents.
        InputError: the file does not exist.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a Lytro file") from None
    return parse_container(data, path, verify)


def parse_container(data: bytes, path: Path, verify: bool = True) -> Container:
    """A container from its bytes (`path` names it in errors); see `read_container`."""
    sections = scan_sections(data, path, verify)
    tocs = [s for s in sections if s.kind == "LFM"]
    if not tocs:
        raise FormatError(f"{path}: no table of contents (LFM section) in the file")
    if len(tocs) > 1:
        logger.warning("%s: %d tables of contents; using the first", path, len(tocs))
    toc_raw = data[tocs[0].offset : tocs[0].offset + tocs[0].length]
    toc = _parse_json(toc_raw, f"{path}: table of contents")
    return Container(path, data, sections, toc)


def section_bytes(kind: str, data: bytes) -> bytes:
    """Encode one section (header, name, data, NUL padding to 16 bytes)."""
    magic = {"LFM": LFM_MAGIC, "LFC": LFC_MAGIC}[kind]
    name = sha1_ref(data).encode("ascii").ljust(NAME_FIELD_BYTES, b"\x00")
    pad = (-len(data)) % ALIGN_BYTES
    return magic + struct.pack(">II", 0, len(data)) + name + bytes(data) + b"\x00" * pad


def encode_container(toc: dict | bytes, chunks: Sequence[bytes], toc_first: bool) -> bytes:
    """Encode a whole container: file header, then the TOC before or after the chunks."""
    toc_raw = toc if isinstance(toc, bytes) else json_bytes(toc)
    body = [section_bytes("LFC", c) for c in chunks]
    toc_sec = section_bytes("LFM", toc_raw)
    parts = [toc_sec, *body] if toc_first else [*body, toc_sec]
    return FILE_MAGIC + struct.pack(">II", 1, 0) + b"".join(parts)


def json_bytes(obj: Any) -> bytes:
    """Pretty-printed ASCII JSON, one key per line, as Lytro writes it."""
    return json.dumps(obj, indent=3, ensure_ascii=True).encode("ascii") + b"\n"


# ---------------------------------------------------------------------------------------------
# raw bit packing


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
        raise FormatError(f"{where}: unsupported raw packing {bits}-bit {endianness}")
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
        raise InputError(f"unsupported raw packing {bits}-bit {endianness}")
    return out.tobytes()


# ---------------------------------------------------------------------------------------------
# frame metadata


@dataclass(frozen=True)
class RawFormat:
    """How the raw chunk is laid out: size, packing, levels per Bayer site, mosaic.

    `bayer` is the 2×2 pattern starting at pixel (0, 0), e.g. "BGGR" (F01) or "GRBG" (Illum).
    Levels are digital numbers per site "r", "gr", "gb", "b".
    """

    width: int
    height: int
    bits: int
    endianness: str
    black: dict
    white: dict
    bayer: str
    origin_on_sensor: tuple[int, int] = (0, 0)


@dataclass(frozen=True)
class MlaModel:
    """Microlens array as the metadata describes it (metres, radians)."""

    tiling: str
    lens_pitch_m: float
    pixel_pitch_m: float
    rotation_rad: float = 0.0
    scale_xy: tuple[float, float] = (1.0, 1.0)
    sensor_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exit_pupil_z_m: float | None = None

    @property
    def hexagonal(self) -> bool:
        return self.tiling.lower().startswith("hex")


@dataclass(frozen=True)
class ColorInfo:
    """White-balance gains (r, g, b), 3×3 camera-RGB→sRGB-primaries matrix (row-major), gamma."""

    wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ccm: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    gamma: float | None = None

    def matrix(self) -> np.ndarray:
        return np.asarray(self.ccm, dtype=np.float64).reshape(3, 3)


@dataclass(frozen=True)
class FrameInfo:
    """Everything hdfd needs from a frame's metadata and private metadata."""

    model: str
    generation: str
    raw: RawFormat
    mla: MlaModel
    color: ColorInfo = field(default_factory=ColorInfo)
    serial: str | None = None
    sensor_serial: str | None = None
    zoom_step: float | None = None
    focus_step: float | None = None
    modulation: bool = False


def _get(d: dict, dotted: str, where: str, default: Any = ...) -> Any:
    """The value at a dotted path; `default` when absent (FormatError when none is given).

    Raises:
        FormatError: a required field is missing, or a step of the path is not an object.
    """
    cur: Any = d
    walked = []
    for key in dotted.split("."):
        if not isinstance(cur, dict):
            raise FormatError(
                f"{where}: metadata field {'.'.join(walked)} is {_show(cur)}, expected an object"
            )
        walked.append(key)
        if key not in cur or cur[key] is None:
            if default is ...:
                raise FormatError(f"{where}: metadata lacks required field {dotted}")
            return default
        cur = cur[key]
    return cur


def _show(value: Any) -> str:
    """A short description of a JSON value for error messages."""
    text = json.dumps(value)[:40] if not isinstance(value, float) else repr(value)
    return f"{type(value).__name__} {text}"


def _number(
    value: Any, where: str, name: str, lo: float = -math.inf, hi: float = math.inf
) -> float:
    """A finite JSON number within [lo, hi] (booleans are not numbers).

    Raises:
        FormatError: naming the file and the field.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected a number")
    out = float(value)
    if not math.isfinite(out) or not lo <= out <= hi:
        raise FormatError(f"{where}: metadata field {name} is {value!r}, expected {lo:g}…{hi:g}")
    return out


def _integer(value: Any, where: str, name: str, lo: int, hi: int) -> int:
    """A whole JSON number within [lo, hi] (3280 and 3280.0 both accepted)."""
    out = _number(value, where, name, lo, hi)
    if out != int(out):
        raise FormatError(f"{where}: metadata field {name} is {value!r}, expected a whole number")
    return int(out)


def _text(value: Any, where: str, name: str) -> str:
    if not isinstance(value, str):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected a string")
    return value


def _object(value: Any, where: str, name: str) -> dict:
    if not isinstance(value, dict):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected an object")
    return value


_ABSENT = object()


def _get_number(
    d: dict, dotted: str, where: str, default: Any = ..., lo=-math.inf, hi=math.inf
) -> Any:
    """`_get` then `_number` (the default, if given, is returned unchecked when absent)."""
    value = _get(d, dotted, where, ... if default is ... else _ABSENT)
    if value is _ABSENT:
        return default
    return _number(value, where, dotted, lo, hi)


def _serial(value: Any, where: str, name: str) -> str | None:
    """A serial number: a string, or a number (firmware-1 Illums), or absent."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected a string")
    return str(value)


def bayer_pattern(tile: Any, upper_left: Any, where: str) -> str:
    """The 2×2 pattern at pixel (0, 0), e.g. "BGGR", from a mosaic ``tile`` + ``upperLeftPixel``."""
    tile = _text(tile, where, "mosaic.tile")
    upper_left = _text(upper_left, where, "mosaic.upperLeftPixel")
    rows = [r.split(",") for r in tile.split(":")]
    if (
        len(rows) != 2
        or any(len(r) != 2 for r in rows)
        or sorted(sum(rows, [])) != sorted(_BAYER_CODES)
    ):
        raise FormatError(f"{where}: unsupported mosaic tile {tile!r}")
    flat = sum(rows, [])
    if upper_left not in flat:
        raise FormatError(f"{where}: mosaic upperLeftPixel {upper_left!r} not in tile {tile!r}")
    k = flat.index(upper_left)
    ri, ci = divmod(k, 2)
    grid = [[rows[(ri + y) % 2][(ci + x) % 2] for x in range(2)] for y in range(2)]
    return "".join(c[0].upper() for c in sum(grid, []))


def _levels(d: Any, where: str, name: str) -> dict:
    """Levels per Bayer site ("r", "gr", "gb", "b"), digital numbers (one number: all sites)."""
    if not isinstance(d, dict):
        return dict.fromkeys(_BAYER_CODES, _number(d, where, name, 0, 65535))
    if not all(k in d for k in _BAYER_CODES):
        raise FormatError(f"{where}: metadata field {name} lacks r/gr/gb/b levels")
    return {k: _number(d[k], where, f"{name}.{k}", 0, 65535) for k in _BAYER_CODES}


def parse_frame_info(
    meta: dict, private: dict | None, where: str, modulation: bool = False
) -> FrameInfo:
    """Read a frame's metadata (and private metadata) by camera generation.

    Every value is checked for its type and a plausible range, so that nothing downstream
    meets a string where a number belongs.

    Raises:
        FormatError: unknown camera model, a missing required field, or a field of the wrong
            type, structure or range (the file and the field are named).
    """
    meta = _object(meta, where, "(metadata)")
    model = _text(_get(meta, "camera.model", where), where, "camera.model")
    if model.upper() not in CAMERA_MODELS:
        known = ", ".join(CAMERA_MODELS)
        raise FormatError(f"{where}: unknown camera model {model!r} (known: {known})")
    generation, style = CAMERA_MODELS[model.upper()]
    raw = _parse_raw_format(meta, style, generation, where)
    mla = _parse_mla(meta, where)
    private = _object(private or {}, where, "(private metadata)")
    sensor_serial = _get(private, "devices.sensor.sensorSerial", where, None)
    if sensor_serial is None:
        sensor_serial = _get(private, "devices.sensor.serialNumber", where, None)
    serial = _get(private, "camera.serialNumber", where, None)
    steps = {
        k: _get_number(meta, f"devices.lens.{k}", where, None) for k in ("zoomStep", "focusStep")
    }
    return FrameInfo(
        model=model.upper(),
        generation=generation,
        raw=raw,
        mla=mla,
        color=_parse_color(meta, where),
        serial=_serial(serial, where, "camera.serialNumber"),
        sensor_serial=_serial(sensor_serial, where, "devices.sensor serial"),
        zoom_step=steps["zoomStep"],
        focus_step=steps["focusStep"],
        modulation=modulation,
    )


#: largest raw size accepted (px per side): the Illum is 7728 wide
MAX_SENSOR_PX = 1 << 15


def _parse_raw_format(meta: dict, style: str, generation: str, where: str) -> RawFormat:
    base = "image.rawDetails." if style == "rawDetails" else "image."
    width = _integer(_get(meta, "image.width", where), where, "image.width", 1, MAX_SENSOR_PX)
    height = _integer(_get(meta, "image.height", where), where, "image.height", 1, MAX_SENSOR_PX)
    name = base + "pixelPacking.bitsPerPixel"
    bits = _integer(_get(meta, name, where), where, name, 1, 16)
    name = base + "pixelPacking.endianness"
    endian = _text(_get(meta, name, where), where, name)
    black = _levels(
        _get(meta, base + "pixelFormat.black", where), where, base + "pixelFormat.black"
    )
    white = _levels(
        _get(meta, base + "pixelFormat.white", where), where, base + "pixelFormat.white"
    )
    if any(white[k] <= black[k] for k in _BAYER_CODES):
        raise FormatError(f"{where}: metadata white level {white} is not above black {black}")
    default_ul = "b" if generation == "F01" else "gr"
    tile = _get(meta, base + "mosaic.tile", where, "r,gr:gb,b")
    upper_left = _get(meta, base + "mosaic.upperLeftPixel", where, default_ul)
    origin = _object(
        _get(meta, "image.originOnSensor", where, {"x": 0, "y": 0}), where, "image.originOnSensor"
    )
    ox, oy = (
        _integer(origin.get(k, 0), where, f"image.originOnSensor.{k}", 0, MAX_SENSOR_PX)
        for k in ("x", "y")
    )
    return RawFormat(
        width, height, bits, endian, black, white, bayer_pattern(tile, upper_left, where), (ox, oy)
    )


def _parse_mla(meta: dict, where: str) -> MlaModel:
    """The microlens array; ranges bound what real cameras write (µm pitches, mrad rotations)."""
    _object(_get(meta, "devices.mla", where), where, "devices.mla")
    lens = _get_number(meta, "devices.mla.lensPitch", where, lo=1e-7, hi=1e-3)
    pixel = _get_number(meta, "devices.sensor.pixelPitch", where, lo=1e-8, hi=1e-4)
    if not 2.0 <= lens / pixel <= 200.0:
        raise FormatError(
            f"{where}: metadata lensPitch / pixelPitch = {lens / pixel:.3g} px, expected 2…200"
        )

    def num(key: str, default: float, lo: float, hi: float) -> float:
        return _get_number(meta, "devices.mla." + key, where, default, lo, hi)

    pupil = _get_number(meta, "devices.lens.exitPupilOffset.z", where, None, 1e-4, 100.0)
    return MlaModel(
        tiling=_text(
            _get(meta, "devices.mla.tiling", where, "hexUniformRowMajor"), where, "tiling"
        ),
        lens_pitch_m=lens,
        pixel_pitch_m=pixel,
        rotation_rad=num("rotation", 0.0, -0.1, 0.1),
        scale_xy=(num("scaleFactor.x", 1.0, 0.5, 2.0), num("scaleFactor.y", 1.0, 0.5, 2.0)),
        sensor_offset_m=(
            num("sensorOffset.x", 0.0, -1e-2, 1e-2),
            num("sensorOffset.y", 0.0, -1e-2, 1e-2),
            num("sensorOffset.z", 0.0, 0.0, 1e-2),
        ),
        exit_pupil_z_m=pupil,
    )


def _parse_color(meta: dict, where: str) -> ColorInfo:
    color = _object(_get(meta, "image.color", where, {}), where, "image.color")
    gains = _object(color.get("whiteBalanceGain", {}), where, "image.color.whiteBalanceGain")

    def gain(key: str) -> float:
        value = gains.get(key, 1.0)
        return _number(value, where, f"image.color.whiteBalanceGain.{key}", 1e-3, 1e3)

    wb = (gain("r"), 0.5 * (gain("gr") + gain("gb")), gain("b"))
    name = "ccmRgbToSrgbArray" if "ccmRgbToSrgbArray" in color else "ccm"
    ccm = color.get(name)
    if ccm is None:
        ccm = ColorInfo().ccm
    if not isinstance(ccm, list) or len(ccm) != 9:
        raise FormatError(
            f"{where}: metadata field image.color.{name} is {_show(ccm)}, expected 9 numbers"
        )
    ccm = tuple(_number(c, where, f"image.color.{name}[{i}]", -100, 100) for i, c in enumerate(ccm))
    gamma = color.get("gamma")
    gamma = None if gamma is None else _number(gamma, where, "image.color.gamma", 0.01, 10.0)
    return ColorInfo(wb, ccm, gamma)


def build_frame_metadata(info: FrameInfo) -> tuple[dict, dict]:
    """Metadata and private-metadata JSON objects for `info`, in its generation's layout.

    The inverse of `parse_frame_info` (used by the synthetic-capture writer and tests).
    """
    generation, style = CAMERA_MODELS[info.model]
    r = info.raw
    raw_desc = {
        "pixelPacking": {"endianness": r.endianness, "bitsPerPixel": r.bits},
        "pixelFormat": {"rightShift": 0, "black": dict(r.black), "white": dict(r.white)},
        "mosaic": {"tile": "r,gr:gb,b", "upperLeftPixel": _upper_left_code(r.bayer)},
    }
    c = info.color
    gains = {"r": c.wb_gains[0], "gr": c.wb_gains[1], "gb": c.wb_gains[1], "b": c.wb_gains[2]}
    color: dict[str, Any] = {"whiteBalanceGain": gains}
    image: dict[str, Any] = {"width": r.width, "height": r.height, "orientation": 1}
    if style == "rawDetails":
        image["representation"] = "rawPacked"
        image["rawDetails"] = raw_desc
        color["ccmRgbToSrgbArray"] = list(c.ccm)
        if c.gamma is not None:
            color["gamma"] = c.gamma
    else:
        image.update(raw_desc)
        image["originOnSensor"] = {"x": r.origin_on_sensor[0], "y": r.origin_on_sensor[1]}
        color["ccm"] = list(c.ccm)
    image["color"] = color
    meta = {
        "type": "lightField",
        "image": image,
        "devices": _devices_json(info),
        "camera": {"make": "Lytro, Inc.", "model": info.model, "firmware": "hdfd-synthetic"},
    }
    if generation == "ILLUM" and style == "flat":
        meta["generator"] = "lightning"
    sensor_key = "sensorSerial" if info.generation == "F01" else "serialNumber"
    private = {
        "devices": {"sensor": {sensor_key: info.sensor_serial or "0"}},
        "camera": {"serialNumber": info.serial or ""},
    }
    return meta, private


def _devices_json(info: FrameInfo) -> dict:
    m = info.mla
    lens: dict[str, Any] = {}
    if info.zoom_step is not None:
        lens["zoomStep"] = info.zoom_step
    if info.focus_step is not None:
        lens["focusStep"] = info.focus_step
    if m.exit_pupil_z_m is not None:
        lens["exitPupilOffset"] = {"z": m.exit_pupil_z_m}
    sensor: dict[str, Any] = {"pixelPitch": m.pixel_pitch_m, "bitsPerPixel": info.raw.bits}
    if info.generation == "ILLUM":
        sensor.update(pixelWidth=info.raw.width, pixelHeight=info.raw.height)
    mla = {
        "tiling": m.tiling,
        "lensPitch": m.lens_pitch_m,
        "rotation": m.rotation_rad,
        "scaleFactor": {"x": m.scale_xy[0], "y": m.scale_xy[1]},
        "sensorOffset": dict(zip("xyz", m.sensor_offset_m, strict=True)),
        "config": "com.lytro.mla.synthetic",
    }
    return {"sensor": sensor, "lens": lens, "mla": mla}


def _upper_left_code(bayer: str) -> str:
    first = bayer[0].lower()
    if first != "g":
        return first
    return "gr" if bayer[1].upper() == "R" else "gb"


# ---------------------------------------------------------------------------------------------
# captures


@dataclass
class Capture:
    """One decoded-from-container frame: raw digital numbers plus what the metadata says.

    Attributes:
        path: source file.
        info: parsed metadata.
        raw: uint16 (H, W) digital numbers (black level included).
        white: uint16 (H, W) white image carried in the same file (Desktop exports), else None.
        white_info: metadata of that white image (or None).
        metadata, private: the raw JSON objects.
    """

    path: Path
    info: FrameInfo
    raw: np.ndarray
    white: np.ndarray | None = None
    white_info: FrameInfo | None = None
    metadata: dict = field(default_factory=dict)
    private: dict = field(default_factory=dict)
    frame_refs: dict = field(default_factory=dict)


def frame_refs(toc: dict, where: str) -> dict:
    """The frame reference dict of a TOC in either schema (F01 ``picture`` or Illum ``frames``)."""
    try:
        if "picture" in toc:
            frame = toc["picture"]["frameArray"][0]["frame"]
        elif "frames" in toc:
            frame = toc["frames"][0]["frame"]
        else:
            raise KeyError("picture/frames")
    except (KeyError, IndexError, TypeError):
        raise FormatError(
            f"{where}: table of contents has no frame (picture.frameArray or frames)"
        ) from None
    if not isinstance(frame, dict):
        raise FormatError(f"{where}: table of contents frame is not an object")
    return frame


def _is_modulation(toc: dict) -> bool:
    """The F01 TOC's ``modulationFrame`` tag (False when absent or malformed)."""
    try:
        tags = toc["picture"]["frameArray"][0]["parameters"]["vendorContent"]["com.lytro.tags"]
        return tags.get("modulationFrame", False) is True
    except (KeyError, IndexError, TypeError, AttributeError):
        return False


def read_capture(path: str | Path, verify: bool = True) -> Capture:
    """Read a Lytro picture (.lfp F01, .lfr Illum, Desktop-exported .lfp, white-image LFP).

    Raises:
        FormatError: container problems, missing chunk or field, unknown model, raw size mismatch.
    """
    return capture_from_container(read_container(path, verify))


def capture_from_container(cont: Container) -> Capture:
    """The picture of a parsed container (see `read_capture`)."""
    where = str(cont.path)
    if "files" in cont.toc and "picture" not in cont.toc and "frames" not in cont.toc:
        raise FormatError(f"{where}: is a calibration archive, not a picture")
    frame = frame_refs(cont.toc, where)
    meta = cont.json_chunk(frame.get("metadataRef"), "metadataRef")
    private = (
        cont.json_chunk(frame["privateMetadataRef"], "privateMetadataRef")
        if frame.get("privateMetadataRef") is not None
        else {}
    )
    info = parse_frame_info(meta, private, where, modulation=_is_modulation(cont.toc))
    r = info.raw
    raw = unpack_raw(
        cont.chunk(frame.get("imageRef"), "imageRef"),
        r.width,
        r.height,
        r.bits,
        r.endianness,
        f"{where}: imageRef",
    )
    cap = Capture(cont.path, info, raw, metadata=meta, private=private, frame_refs=dict(frame))
    if frame.get("modulationDataRef") is not None:
        cap.white, cap.white_info = _embedded_white(cont, frame, info, where)
    return cap


def _embedded_white(cont: Container, frame: dict, info: FrameInfo, where: str):
    wmeta_ref = frame.get("modulationDataMetadataRef")
    winfo = info
    if wmeta_ref is not None:
        wmeta = cont.json_chunk(wmeta_ref, "modulationDataMetadataRef")
        winfo = parse_frame_info(wmeta, None, f"{where}: modulation metadata", modulation=True)
    r = winfo.raw
    white = unpack_raw(
        cont.chunk(frame["modulationDataRef"], "modulationDataRef"),
        r.width,
        r.height,
        r.bits,
        r.endianness,
        f"{where}: modulationDataRef",
    )
    return white, winfo


def capture_chunks(info: FrameInfo, raw: np.ndarray) -> tuple[bytes, bytes, bytes]:
    """Packed raw, metadata JSON and private-metadata JSON bytes of a frame."""
    meta, private = build_frame_metadata(info)
    if raw.shape != (info.raw.height, info.raw.width):
        raise InputError(
            f"raw image {raw.shape} disagrees with metadata {info.raw.height}x{info.raw.width}"
        )
    return pack_raw(raw, info.raw.bits, info.raw.endianness), json_bytes(meta), json_bytes(private)


def encode_f01_lfp(info: FrameInfo, raw: np.ndarray, toc_pad_to: int | None = None) -> bytes:
    """An F01 camera ``.lfp``: TOC first, then raw, metadata, private metadata.

    Args:
        toc_pad_to: if set, pad the TOC JSON with spaces until its length ≡ this value (mod 16)
            (imageio's LFP reader needs exactly 5 padding bytes after the TOC: use 11).
    """
    raw_b, meta_b, priv_b = capture_chunks(info, raw)
    toc = {
        "version": {"major": 1, "minor": 0, "provisionalDate": "2011-08-03"},
        "picture": {
            "frameArray": [
                {
                    "frame": {
                        "metadataRef": sha1_ref(meta_b),
                        "privateMetadataRef": sha1_ref(priv_b),
                        "imageRef": sha1_ref(raw_b),
                    },
                    "parameters": {
                        "vendorContent": {
                            "com.lytro.tags": {
                                "darkFrame": False,
                                "modulationFrame": bool(info.modulation),
                            }
                        }
                    },
                }
            ],
            "viewArray": [],
            "accelerationArray": [],
            "derivationArray": [],
        },
        "thumbnailArray": [],
    }
    toc_b = json_bytes(toc)
    if toc_pad_to is not None:
        toc_b += b" " * ((toc_pad_to - len(toc_b)) % ALIGN_BYTES)
    return encode_container(toc_b, [raw_b, meta_b, priv_b], toc_first=True)


ILLUM_AUX_REFS = (
    "hotPixelRef",
    "exposureHistogramRef",
    "geometryCorrectionRef",
    "aberrationCorrectionRef",
    "aberrationCorrectionMetadataRef",
    "reconstructionFilterRef",
    "reconstructionFilterMetadataRef",
)


def encode_illum(
    info: FrameInfo,
    raw: np.ndarray,
    thumbnail_jpeg: bytes,
    white: tuple[FrameInfo, np.ndarray] | None = None,
) -> bytes:
    """An Illum container: camera ``.lfr`` (11 chunks, TOC last) or, with `white`, a
    Desktop-exported ``.lfp`` that also carries the white image (13 chunks, TOC first)."""
    raw_b, meta_b, priv_b = capture_chunks(info, raw)
    aux = {name: json_bytes({"synthetic": name}) for name in ILLUM_AUX_REFS}
    chunks = [raw_b, meta_b, priv_b, *aux.values(), thumbnail_jpeg]
    frame = {
        "imageRef": sha1_ref(raw_b),
        "metadataRef": sha1_ref(meta_b),
        "privateMetadataRef": sha1_ref(priv_b),
    }
    frame.update({name: sha1_ref(data) for name, data in aux.items()})
    if white is not None:
        winfo, wraw = white
        wraw_b, wmeta_b, _ = capture_chunks(winfo, wraw)
        chunks += [wraw_b, wmeta_b]
        frame["modulationDataRef"] = sha1_ref(wraw_b)
        frame["modulationDataMetadataRef"] = sha1_ref(wmeta_b)
    toc = {
        "derivations": [],
        "views": [],
        "annotations": [],
        "schema": "http://schema.lytro.com/lfp/picture/2.1.4/picture_schema.json",
        "thumbnails": [
            {
                "width": 128,
                "height": 96,
                "imageRef": sha1_ref(thumbnail_jpeg),
                "colorSpace": "sRGB",
                "representation": "jpeg",
            }
        ],
        "frames": [{"assignedProperties": {}, "accelerations": [], "frame": frame}],
        "generators": ["lightning"],
    }
    return encode_container(toc, chunks, toc_first=white is not None)


# ---------------------------------------------------------------------------------------------
# calibration archives and white-image pairs


def encode_calibration_archive(files: dict[str, bytes], next_file: str | None = None) -> bytes:
    """A calibration archive volume (``data.C.N``): TOC lists ``{"name", "dataRef"}`` per file."""
    names = list(files)
    toc: dict[str, Any] = {"files": [{"name": n, "dataRef": sha1_ref(files[n])} for n in names]}
    if next_file:
        toc["nextFile"] = next_file
    return encode_container(toc, [files[n] for n in names], toc_first=True)


def read_calibration_archive(path: str | Path) -> dict[str, bytes]:
    """All files of a calibration archive, following ``nextFile`` volumes in the same folder.

    Returns:
        file base name (Windows path stripped, e.g. "MOD_0000.RAW") -> bytes.
    """
    path = Path(path)
    files: dict[str, bytes] = {}
    seen = set()
    while path is not None and path.name not in seen:
        seen.add(path.name)
        cont = read_container(path)
        entries = cont.toc.get("files")
        if not isinstance(entries, list):
            raise FormatError(
                f"{path}: table of contents has no 'files' list (not a calibration archive)"
            )
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
                raise FormatError(f"{path}: table of contents files[{i}] has no name")
            name = entry["name"].replace("\\", "/").rsplit("/", 1)[-1]
            files[name] = bytes(cont.chunk(entry.get("dataRef"), f"file {name}"))
        nxt = cont.toc.get("nextFile")
        if nxt is not None and (not isinstance(nxt, str) or "/" in nxt or "\\" in nxt):
            raise FormatError(f"{path}: table of contents nextFile is {nxt!r}, not a file name")
        path = path.with_name(nxt) if nxt and path.with_name(nxt).exists() else None
    return files


def white_txt_json(info: FrameInfo) -> bytes:
    """The ``MOD_xxxx.TXT`` metadata of a white image (``master.picture.frameArray[0].frame``)."""
    meta, private = build_frame_metadata(info)
    frame = {"frame": {"metadata": meta, "privateMetadata": private}}
    return json_bytes({"master": {"picture": {"frameArray": [frame]}}})


def parse_white_txt(raw: bytes, where: str) -> FrameInfo:
    """Frame info of a white image from its ``MOD_xxxx.TXT`` (or a bare metadata JSON)."""
    obj = _parse_json(raw, where)
    if "master" not in obj:
        frame = {"metadata": obj, "privateMetadata": {}}
    else:
        try:
            frame = obj["master"]["picture"]["frameArray"][0]["frame"]
        except (KeyError, IndexError, TypeError):
            raise FormatError(
                f"{where}: white-image metadata lacks master.picture.frameArray[0].frame"
            ) from None
    frame = _object(frame, where, "master.picture.frameArray[0].frame")
    meta = frame.get("metadata")
    if not isinstance(meta, dict):
        raise FormatError(f"{where}: white-image metadata lacks frame.metadata")
    private = frame.get("privateMetadata") or {}
    return parse_frame_info(meta, private, where, modulation=True)


def read_white_pair(raw_bytes: bytes, txt_bytes: bytes, where: str) -> tuple[FrameInfo, np.ndarray]:
    """Decode a ``MOD_xxxx.RAW`` + ``.TXT`` white image: (info, uint16 (H, W))."""
    info = parse_white_txt(txt_bytes, f"{where} (.TXT)")
    r = info.raw
    white = unpack_raw(raw_bytes, r.width, r.height, r.bits, r.endianness, f"{where} (.RAW)")
    return info, white
