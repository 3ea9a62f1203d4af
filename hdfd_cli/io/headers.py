"""Image headers read without decoding: the size an image declares (checked against the pixel
limit of `hdfd_cli.limits` before any pixel is allocated) and its EXIF orientation.

A 1 MB PNG may declare 30000×30000 pixels; decoding it allocates 2.5 GiB (10 GiB once
converted to float), so :func:`check_header` refuses any image above
`hdfd_cli.limits.max_pixels` (environment variable ``HDFD_MAX_PIXELS``) from its header
alone. The formats are recognised by their content, not their suffix (OpenCV decodes by
content too): PNG, JPEG, TIFF (and BigTIFF), WebP, BMP and the PNM family. Content that is
none of these is refused, so no other decoder ever sees it.

Orientation (EXIF tag 274, 1 = upright … 8) is read from JPEG's APP1, PNG's ``eXIf`` and
WebP's ``EXIF`` chunks and the TIFF header itself; :func:`apply_orientation` turns decoded
pixels upright the way image viewers and Pillow's ``exif_transpose`` do.

Layer 0: standard library and numpy only.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from hdfd_cli.errors import FormatError
from hdfd_cli.limits import check_pixel_count

ORIENTATION_NAMES = {
    1: "upright",
    2: "mirrored left-right",
    3: "rotated 180°",
    4: "mirrored top-bottom",
    5: "transposed",
    6: "rotated 90° clockwise",
    7: "transversed",
    8: "rotated 90° counter-clockwise",
}
"""What each EXIF orientation value asks a viewer to do to the stored pixels."""

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_MAX_PNG_CHUNKS = 200_000
_MAX_JPEG_SEGMENTS = 10_000
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class ImageHeader:
    """What an image file declares before its pixels."""

    kind: str
    width: int
    height: int
    orientation: int = 1

    @property
    def pixels(self) -> int:
        """width × height."""
        return self.width * self.height


def check_header(path: str | os.PathLike[str]) -> ImageHeader:
    """Read ``path``'s header and check its size against the pixel limit.

    Raises:
        FormatError: not a PNG/JPEG/TIFF/WebP/BMP/PNM file, a damaged header, or a size of 0.
        InputError: more pixels than `hdfd_cli.limits.max_pixels`.
    """
    p = Path(path)
    header = read_header(p)
    if header.width <= 0 or header.height <= 0:
        raise FormatError(f"{p}: the header declares {header.width}×{header.height} px")
    check_pixel_count(p, header.width, header.height)
    return header


def read_header(path: str | os.PathLike[str]) -> ImageHeader:
    """The kind, size and orientation an image file declares (its pixels are not read).

    Raises:
        FormatError: the content is not a recognised format, or its header is damaged.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(16)
            fh.seek(0)
            reader = _reader_for(head)
            if reader is None:
                raise FormatError(
                    f"{p}: not a PNG, JPEG, TIFF, WebP, BMP or PNM image (unrecognised header)"
                )
            return reader(fh)
    except (struct.error, ValueError, IndexError, EOFError) as err:
        raise FormatError(f"{p}: damaged image header ({err or type(err).__name__})") from None
    except _HeaderError as err:
        raise FormatError(f"{p}: damaged image header ({err})") from None


class _HeaderError(Exception):
    """A header that does not parse (becomes FormatError with the path)."""


def _reader_for(head: bytes):
    if head.startswith(_PNG_MAGIC):
        return _png
    if head.startswith(b"\xff\xd8"):
        return _jpeg
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _tiff
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return _webp
    if head[:2] == b"BM":
        return _bmp
    if len(head) >= 2 and head[0:1] == b"P" and head[1:2] in b"1234567":
        return _pnm
    return None


def _read_exact(fh: BinaryIO, size: int) -> bytes:
    data = fh.read(size)
    if len(data) != size:
        raise _HeaderError("truncated")
    return data


def _png(fh: BinaryIO) -> ImageHeader:
    fh.seek(8)
    length, tag = struct.unpack(">I4s", _read_exact(fh, 8))
    if tag != b"IHDR" or length != 13:
        raise _HeaderError("PNG without IHDR")
    width, height = struct.unpack(">II", _read_exact(fh, 8))
    fh.seek(5 + 4, os.SEEK_CUR)  # depth, colour, compression, filter, interlace; CRC
    orientation = 1
    for _ in range(_MAX_PNG_CHUNKS):
        chunk = fh.read(8)
        if len(chunk) < 8:
            break
        length, tag = struct.unpack(">I4s", chunk)
        if tag == b"IEND":
            break
        if tag == b"eXIf":
            orientation = _exif_orientation(fh.read(min(length, 1 << 20)))
            break
        fh.seek(length + 4, os.SEEK_CUR)
    return ImageHeader("png", width, height, orientation)


def _jpeg(fh: BinaryIO) -> ImageHeader:
    fh.seek(2)
    orientation = 1
    for _ in range(_MAX_JPEG_SEGMENTS):
        byte = _read_exact(fh, 1)
        if byte != b"\xff":
            raise _HeaderError("JPEG marker expected")
        marker = _read_exact(fh, 1)[0]
        while marker == 0xFF:  # fill bytes
            marker = _read_exact(fh, 1)[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no payload
            continue
        if marker in (0xD9, 0xDA):
            break
        (length,) = struct.unpack(">H", _read_exact(fh, 2))
        if length < 2:
            raise _HeaderError("JPEG segment length")
        if marker in _JPEG_SOF:
            _, height, width = struct.unpack(">BHH", _read_exact(fh, 5))
            return ImageHeader("jpeg", width, height, orientation)
        payload = _read_exact(fh, length - 2)
        if marker == 0xE1 and payload.startswith(b"Exif\x00\x00") and orientation == 1:
            orientation = _exif_orientation(payload[6:])
    raise _HeaderError("JPEG without a frame header")


def _tiff(fh: BinaryIO) -> ImageHeader:
    order = "<" if _read_exact(fh, 2) == b"II" else ">"
    (version,) = struct.unpack(order + "H", _read_exact(fh, 2))
    if version == 43:  # BigTIFF: 8-byte offsets and counts
        _, _, offset = struct.unpack(order + "HHQ", _read_exact(fh, 12))
        fh.seek(offset)
        (count,) = struct.unpack(order + "Q", _read_exact(fh, 8))
        entry, head = 20, order + "HHQ"
    else:
        (offset,) = struct.unpack(order + "I", _read_exact(fh, 4))
        fh.seek(offset)
        (count,) = struct.unpack(order + "H", _read_exact(fh, 2))
        entry, head = 12, order + "HHI"
    table = _read_exact(fh, entry * min(count, 4096))
    tags = _ifd_values(table, entry, head, order)
    if 256 not in tags or 257 not in tags:
        raise _HeaderError("TIFF without width and length")
    return ImageHeader("tiff", tags[256], tags[257], tags.get(274, 1))


def _ifd_values(table: bytes, entry: int, head: str, order: str) -> dict[int, int]:
    """Width (256), length (257) and orientation (274) of an IFD: SHORT or LONG, inline."""
    values = {}
    for start in range(0, len(table) - entry + 1, entry):
        tag, kind, _ = struct.unpack_from(head, table, start)
        if tag not in (256, 257, 274):
            continue
        at = start + struct.calcsize(head)
        if kind == 3:
            values[tag] = struct.unpack_from(order + "H", table, at)[0]
        elif kind in (4, 16):
            values[tag] = struct.unpack_from(order + ("I" if kind == 4 else "Q"), table, at)[0]
    return values


def _exif_orientation(exif: bytes) -> int:
    """The orientation tag of an EXIF block (a TIFF structure); 1 when absent or damaged."""
    if len(exif) < 8 or exif[:2] not in (b"II", b"MM"):
        return 1
    order = "<" if exif[:2] == b"II" else ">"
    try:
        (offset,) = struct.unpack_from(order + "I", exif, 4)
        (count,) = struct.unpack_from(order + "H", exif, offset)
        table = exif[offset + 2 : offset + 2 + 12 * min(count, 4096)]
        value = _ifd_values(table, 12, order + "HHI", order).get(274, 1)
    except struct.error:
        return 1
    return value if value in ORIENTATION_NAMES else 1


def _webp(fh: BinaryIO) -> ImageHeader:
    fh.seek(12)
    size: tuple[int, int] | None = None
    orientation = 1
    for _ in range(64):
        chunk = fh.read(8)
        if len(chunk) < 8:
            break
        tag, length = struct.unpack("<4sI", chunk)
        body = fh.read(min(length, 1 << 20) if tag == b"EXIF" else min(length, 32))
        if tag == b"VP8X" and len(body) >= 10:
            size = (
                int.from_bytes(body[4:7], "little") + 1,
                int.from_bytes(body[7:10], "little") + 1,
            )
        elif tag == b"VP8 " and size is None and len(body) >= 10:
            if body[3:6] != b"\x9d\x01\x2a":
                raise _HeaderError("VP8 start code")
            w, h = struct.unpack_from("<HH", body, 6)
            size = (w & 0x3FFF, h & 0x3FFF)
        elif tag == b"VP8L" and size is None and len(body) >= 5:
            if body[0] != 0x2F:
                raise _HeaderError("VP8L signature")
            bits = int.from_bytes(body[1:5], "little")
            size = ((bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1)
        elif tag == b"EXIF":
            orientation = _exif_orientation(body[6:] if body.startswith(b"Exif\x00\x00") else body)
        skip = length + (length & 1) - len(body)
        fh.seek(skip, os.SEEK_CUR)
    if size is None:
        raise _HeaderError("WebP without an image chunk")
    return ImageHeader("webp", size[0], size[1], orientation)


def _bmp(fh: BinaryIO) -> ImageHeader:
    fh.seek(14)
    (dib,) = struct.unpack("<I", _read_exact(fh, 4))
    if dib == 12:
        width, height = struct.unpack("<hh", _read_exact(fh, 4))
    else:
        width, height = struct.unpack("<ii", _read_exact(fh, 8))
    return ImageHeader("bmp", abs(width), abs(height))


def _pnm(fh: BinaryIO) -> ImageHeader:
    text = fh.read(4096)
    if text[:2] == b"P7":  # PAM: WIDTH / HEIGHT lines
        fields = dict(
            line.split(None, 1) for line in text.split(b"\n")[1:] if len(line.split(None, 1)) == 2
        )
        if b"WIDTH" not in fields or b"HEIGHT" not in fields:
            raise _HeaderError("PAM without WIDTH and HEIGHT")
        return ImageHeader("pnm", int(fields[b"WIDTH"]), int(fields[b"HEIGHT"]))
    tokens: list[bytes] = []
    for line in text[2:].split(b"\n"):
        tokens += line.split(b"#", 1)[0].split()
        if len(tokens) >= 2:
            break
    if len(tokens) < 2 or not all(t.isdigit() for t in tokens[:2]):
        raise _HeaderError("PNM without width and height")
    return ImageHeader("pnm", int(tokens[0]), int(tokens[1]))


def apply_orientation(pixels: np.ndarray, orientation: int) -> np.ndarray:
    """Turn stored pixels ``(H, W[, C])`` upright for an EXIF ``orientation`` (1–8).

    The same transforms as Pillow's ``ImageOps.exif_transpose`` and OpenCV's ``imread``
    without ``IMREAD_IGNORE_ORIENTATION``: 2 mirrors left-right, 3 turns 180°, 4 mirrors
    top-bottom, 5 transposes, 6 turns 90° clockwise, 7 transverses, 8 turns 90°
    counter-clockwise.
    """
    a = pixels
    if orientation == 2:
        a = a[:, ::-1]
    elif orientation == 3:
        a = a[::-1, ::-1]
    elif orientation == 4:
        a = a[::-1]
    elif orientation == 5:
        a = np.swapaxes(a, 0, 1)
    elif orientation == 6:
        a = np.swapaxes(a, 0, 1)[:, ::-1]
    elif orientation == 7:
        a = np.swapaxes(a, 0, 1)[::-1, ::-1]
    elif orientation == 8:
        a = np.swapaxes(a, 0, 1)[::-1]
    return np.ascontiguousarray(a)
