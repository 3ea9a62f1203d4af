"""The Lytro LFP/LFR container: sections, table of contents, chunk references.

Container (both generations, calibration archives too; all integers big-endian)::

    file header  16 B : b"\\x89LFP\\r\\n\\x1a\\n", u32 version (1), u32 header length (0)
    section      96 B : magic b"\\x89LFM..." (table of contents) or b"\\x89LFC..." (chunk),
                        u32 0, u32 data length N, name "sha1-<40 hex>" NUL-padded to 80 B
                 N B  : data; its SHA-1 is the name
                 0-15 : NUL padding to the next 16-byte boundary

Sections are found by magic, never by position or count; the table of contents (TOC, a JSON
document) names every chunk by its ``sha1-...`` reference. F01 camera files put the TOC first;
Illum ``.lfr`` files put it after their 11 chunks.

Numpy-free (stdlib only); `hdfd_cli.lightfield.container` re-exports every public name.
"""

from __future__ import annotations

import hashlib
import json
import logging
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hdfd_cli.errors import FormatError, InputError

logger = logging.getLogger(__name__)

FILE_MAGIC = b"\x89LFP\r\n\x1a\n"
LFM_MAGIC = b"\x89LFM\r\n\x1a\n"
LFC_MAGIC = b"\x89LFC\r\n\x1a\n"
FILE_HEADER_BYTES = 16
SECTION_HEADER_BYTES = 96
NAME_FIELD_BYTES = 80
ALIGN_BYTES = 16
#: largest file or archive member read (`check_size`); ``--max-input-gib`` overrides it
MAX_FILE_BYTES = 1 << 30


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
        return parse_json(bytes(self.chunk(ref, what)), f"{self.path}: {what}")


def sha1_ref(data: bytes | memoryview) -> str:
    """The reference name of a chunk: ``"sha1-"`` + the SHA-1 of its bytes in lowercase hex."""
    return "sha1-" + hashlib.sha1(data).hexdigest()


def parse_json(raw: bytes, where: str) -> dict:
    """A JSON object from bytes (`where` names it in errors).

    Raises:
        FormatError: not UTF-8, not JSON, nested too deeply for the parser, or not an object.
    """
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(f"{where} is not valid JSON ({err})") from None
    except RecursionError:
        raise FormatError(f"{where} is JSON nested too deeply to read") from None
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


def read_container(
    path: str | Path, verify: bool = True, max_bytes: int = MAX_FILE_BYTES
) -> Container:
    """Read a Lytro container (.lfp, .lfr, data.C.*) and its table of contents.

    Args:
        max_bytes: refuse larger files before reading them (`check_size`).

    Raises:
        FormatError: see `scan_sections`; also a missing or non-JSON table of contents.
        InputError: the file does not exist, or is larger than `max_bytes`.
    """
    path = Path(path)
    try:
        check_size(path, path.stat().st_size, max_bytes)
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a Lytro file") from None
    return parse_container(data, path, verify)


def check_size(what: str | Path, size: int, max_bytes: int) -> None:
    """Refuse an input (a file, an archive member) that declares more than `max_bytes`.

    Lytro files are ≤ ~110 MB (a Desktop export with its white image), calibration volumes
    ≤ 256 MB; the limit keeps a sparse or forged file from making the reader allocate what it
    declares. ``lf-extract --max-input-gib`` raises it.

    Raises:
        InputError: naming the input, its size and the limit.
    """
    if size > max_bytes:
        raise InputError(
            f"{what}: declares {size / 2**30:.3g} GiB, more than the {max_bytes / 2**30:.3g} GiB "
            "limit for one Lytro input (raise it with --max-input-gib)"
        )


def parse_container(data: bytes, path: Path, verify: bool = True) -> Container:
    """A container from its bytes (`path` names it in errors); see `read_container`."""
    sections = scan_sections(data, path, verify)
    tocs = [s for s in sections if s.kind == "LFM"]
    if not tocs:
        raise FormatError(f"{path}: no table of contents (LFM section) in the file")
    if len(tocs) > 1:
        logger.warning("%s: %d tables of contents; using the first", path, len(tocs))
    toc_raw = data[tocs[0].offset : tocs[0].offset + tocs[0].length]
    toc = parse_json(toc_raw, f"{path}: table of contents")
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
