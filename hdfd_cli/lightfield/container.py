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

This module holds the captures (a picture read from a container), the writers of both
generations' files and the calibration archives; the container itself is
`hdfd_cli.lightfield.sections`, the metadata `hdfd_cli.lightfield.metadata` and the raw bit
packing `hdfd_cli.lightfield.rawbits`, whose public names are re-exported here (numpy, but
neither torch nor cv2).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lightfield import defects
from hdfd_cli.lightfield.metadata import CAMERA_MODELS as CAMERA_MODELS
from hdfd_cli.lightfield.metadata import DEFAULT_VIEWS as DEFAULT_VIEWS
from hdfd_cli.lightfield.metadata import MAX_SENSOR_PX as MAX_SENSOR_PX
from hdfd_cli.lightfield.metadata import ColorInfo as ColorInfo
from hdfd_cli.lightfield.metadata import FrameInfo as FrameInfo
from hdfd_cli.lightfield.metadata import MlaModel as MlaModel
from hdfd_cli.lightfield.metadata import RawFormat as RawFormat
from hdfd_cli.lightfield.metadata import _object
from hdfd_cli.lightfield.metadata import bayer_pattern as bayer_pattern
from hdfd_cli.lightfield.metadata import build_frame_metadata as build_frame_metadata
from hdfd_cli.lightfield.metadata import parse_frame_info as parse_frame_info
from hdfd_cli.lightfield.rawbits import pack_raw as pack_raw
from hdfd_cli.lightfield.rawbits import raw_nbytes as raw_nbytes
from hdfd_cli.lightfield.rawbits import unpack_raw as unpack_raw
from hdfd_cli.lightfield.sections import ALIGN_BYTES as ALIGN_BYTES
from hdfd_cli.lightfield.sections import FILE_HEADER_BYTES as FILE_HEADER_BYTES
from hdfd_cli.lightfield.sections import FILE_MAGIC as FILE_MAGIC
from hdfd_cli.lightfield.sections import LFC_MAGIC as LFC_MAGIC
from hdfd_cli.lightfield.sections import LFM_MAGIC as LFM_MAGIC
from hdfd_cli.lightfield.sections import MAX_FILE_BYTES as MAX_FILE_BYTES
from hdfd_cli.lightfield.sections import NAME_FIELD_BYTES as NAME_FIELD_BYTES
from hdfd_cli.lightfield.sections import SECTION_HEADER_BYTES as SECTION_HEADER_BYTES
from hdfd_cli.lightfield.sections import Container as Container
from hdfd_cli.lightfield.sections import Section as Section
from hdfd_cli.lightfield.sections import check_size as check_size
from hdfd_cli.lightfield.sections import encode_container as encode_container
from hdfd_cli.lightfield.sections import json_bytes as json_bytes
from hdfd_cli.lightfield.sections import parse_container as parse_container
from hdfd_cli.lightfield.sections import parse_json as parse_json
from hdfd_cli.lightfield.sections import read_container as read_container
from hdfd_cli.lightfield.sections import scan_sections as scan_sections
from hdfd_cli.lightfield.sections import section_bytes as section_bytes
from hdfd_cli.lightfield.sections import sha1_ref as sha1_ref

logger = logging.getLogger(__name__)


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
        frame_refs: the TOC's frame references.
        defects: (N, 2) sensor (x, y) of the hot/defective pixels the file lists.
    """

    path: Path
    info: FrameInfo
    raw: np.ndarray
    white: np.ndarray | None = None
    white_info: FrameInfo | None = None
    metadata: dict = field(default_factory=dict)
    private: dict = field(default_factory=dict)
    frame_refs: dict = field(default_factory=dict)
    defects: np.ndarray = field(default_factory=lambda: np.empty((0, 2), np.int64))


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


def read_capture(path: str | Path, verify: bool = True, max_bytes: int = MAX_FILE_BYTES) -> Capture:
    """Read a Lytro picture (.lfp F01, .lfr Illum, Desktop-exported .lfp, white-image LFP).

    Raises:
        FormatError: container problems, missing chunk or field, unknown model, raw size mismatch.
        InputError: no such file, or larger than `max_bytes`.
    """
    return capture_from_container(read_container(path, verify, max_bytes))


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
    cap.defects = _listed_defects(cont, frame, meta, where)
    return cap


def _listed_defects(cont: Container, frame: dict, meta: dict, where: str) -> np.ndarray:
    """Hot/defective pixels the file lists (`hdfd_cli.lightfield.defects`), (N, 2) (x, y)."""
    found = [defects.metadata_defects(meta, where)]
    ref = frame.get("hotPixelRef")
    if isinstance(ref, str):
        section = cont.refs.get(ref)
        if section is None:
            logger.warning("%s: hotPixelRef points at a chunk not in the file; ignored", where)
        else:
            chunk = bytes(cont.chunk(ref, "hotPixelRef"))
            found.append(defects.parse_hot_pixel_chunk(chunk, where))
    return np.unique(np.concatenate(found), axis=0)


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


def capture_chunks(
    info: FrameInfo, raw: np.ndarray, defect_array: list | None = None
) -> tuple[bytes, bytes, bytes]:
    """Packed raw, metadata JSON and private-metadata JSON bytes of a frame.

    `defect_array` (if given) becomes the metadata's ``devices.mla.defectArray``.
    """
    meta, private = build_frame_metadata(info)
    if defect_array is not None:
        meta["devices"]["mla"]["defectArray"] = list(defect_array)
    if raw.shape != (info.raw.height, info.raw.width):
        raise InputError(
            f"raw image {raw.shape} disagrees with metadata {info.raw.height}x{info.raw.width}"
        )
    return pack_raw(raw, info.raw.bits, info.raw.endianness), json_bytes(meta), json_bytes(private)


def encode_f01_lfp(
    info: FrameInfo,
    raw: np.ndarray,
    toc_pad_to: int | None = None,
    defect_array: list | None = None,
) -> bytes:
    """An F01 camera ``.lfp``: TOC first, then raw, metadata, private metadata.

    Args:
        toc_pad_to: if set, pad the TOC JSON with spaces until its length ≡ this value (mod 16)
            (imageio's LFP reader needs exactly 5 padding bytes after the TOC: use 11).
        defect_array: the metadata's ``devices.mla.defectArray`` (e.g. ``[[x, y], …]``).
    """
    raw_b, meta_b, priv_b = capture_chunks(info, raw, defect_array)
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
    hot_pixels: np.ndarray | None = None,
) -> bytes:
    """An Illum container: camera ``.lfr`` (11 chunks, TOC last) or, with `white`, a
    Desktop-exported ``.lfp`` that also carries the white image (13 chunks, TOC first).

    `hot_pixels` ((N, 2) sensor x, y) fill the ``hotPixelRef`` chunk
    (`defects.encode_hot_pixel_chunk`); the other auxiliary chunks are placeholders."""
    raw_b, meta_b, priv_b = capture_chunks(info, raw)
    aux = {name: json_bytes({"synthetic": name}) for name in ILLUM_AUX_REFS}
    if hot_pixels is not None:
        aux["hotPixelRef"] = defects.encode_hot_pixel_chunk(hot_pixels)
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


def read_calibration_archive(
    path: str | Path, full_names: bool = False, max_bytes: int = MAX_FILE_BYTES
) -> dict[str, bytes]:
    """All files of a calibration archive, following ``nextFile`` volumes in the same folder.

    Args:
        full_names: key files by their whole name (``C:\\CALIB\\MOD_0000.RAW`` →
            ``CALIB/MOD_0000.RAW``: drive stripped, ``/`` separators) instead of the base name.
        max_bytes: per volume (`read_container`).

    Returns:
        file name -> bytes; by base name ("MOD_0000.RAW") unless `full_names`.

    Raises:
        FormatError: not an archive, a bad entry, or two files of one base name (without
            `full_names`: they would shadow each other).
    """
    path = Path(path)
    files: dict[str, bytes] = {}
    origin: dict[str, str] = {}
    seen = set()
    while path is not None and path.name not in seen:
        seen.add(path.name)
        cont = read_container(path, max_bytes=max_bytes)
        entries = cont.toc.get("files")
        if not isinstance(entries, list):
            raise FormatError(
                f"{path}: table of contents has no 'files' list (not a calibration archive)"
            )
        for i, entry in enumerate(entries):
            if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
                raise FormatError(f"{path}: table of contents files[{i}] has no name")
            full = entry["name"].replace("\\", "/").split(":", 1)[-1].strip("/")
            name = full if full_names else full.rsplit("/", 1)[-1]
            if name in files and origin[name] != full:
                raise FormatError(f"{path}: files {origin[name]} and {full} share the name {name}")
            files[name] = bytes(cont.chunk(entry.get("dataRef"), f"file {name}"))
            origin[name] = full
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
    obj = parse_json(raw, where)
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
