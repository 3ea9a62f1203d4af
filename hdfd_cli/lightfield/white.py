"""White images: load one given explicitly, or choose the right one from a calibration set.

Accepted white-image sources (``--white-left/--white-right``):

* a ``MOD_xxxx.RAW`` + ``MOD_xxxx.TXT`` pair (either file may be named),
* a white-image LFP (a picture whose frame is a modulation frame),
* a Desktop-exported Illum ``.lfp`` that carries the white image (``modulationDataRef``),
* anything ``--calibration`` accepts (then the matching white image is chosen).

Calibration sets (``--calibration``, repeatable: one per camera): a camera's calibration folder
(``MOD_*`` pairs, possibly in sub-folders), a ``data.C.0`` archive (following ``nextFile``
volumes), ``caldata-<serial>.tar``, or a folder holding any of these (several cameras' tars).
Archive members are keyed by their whole path (``<unit>/MOD_0000.RAW``), so one archive
may hold several units; a ``.RAW`` pairs with the ``.TXT`` of its own folder, a manifest
serves its own folder, and members are read only when chosen (each declared size checked
first against the input limit). A white image is never used for a capture from another unit
(`check_white`: serials), and its lattice is checked against the capture itself
(`check_white_on_capture`), whatever the serials say. The choice follows the reference
tools: the capture's geometry-correction hash when a
``cal_file_manifest.json`` maps it to a file, else same camera serial → same sensor size →
nearest zoomStep → nearest focusStep → brightest exposure.
"""

from __future__ import annotations

import functools
import logging
import tarfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lightfield import calibrate
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield.calibrate import CaptureCheck
from hdfd_cli.lightfield.container import Capture, FrameInfo
from hdfd_cli.lightfield.lattice import LensletGrid

logger = logging.getLogger(__name__)


@dataclass
class WhiteCandidate:
    """A white image of a calibration set, decoded lazily."""

    name: str
    info: FrameInfo
    load: Callable[[], np.ndarray]
    hash_refs: tuple[str, ...] = ()


@dataclass
class WhiteImage:
    """A chosen white image: uint16 digital numbers, its metadata and where it came from."""

    dn: np.ndarray
    info: FrameInfo
    source: str


@dataclass(frozen=True)
class _Member:
    """One file of a calibration set: its size and how to read it (on demand)."""

    size: int
    read: Callable[[], bytes]


def _clean(name: str) -> str:
    """A member name with ``/`` separators, no drive, no leading ``./`` or ``/``."""
    name = name.replace("\\", "/").split(":", 1)[-1]
    while name.startswith(("./", "/")):
        name = name[2:] if name.startswith("./") else name[1:]
    return name


def _pair_candidates(
    members: dict[str, _Member], where: str, manifests: dict[str, dict] | None = None
) -> list[WhiteCandidate]:
    """Candidates from MOD_xxxx.RAW/.TXT members, paired within their own folder.

    Members are keyed by their whole path (``<unit>/MOD_0000.RAW``), never by the base name
    alone, so two units' files of one name stay apart; a ``cal_file_manifest.json`` maps the
    files of its own folder to their hashes (`manifests`: folder → manifest).
    """
    by_upper = {n.upper(): n for n in members}
    out = []
    for upper, name in sorted(by_upper.items()):
        folder, _, base = upper.rpartition("/")
        if not (base.startswith("MOD_") and base.endswith(".TXT")):
            continue
        raw_name = by_upper.get(upper[:-4] + ".RAW")
        if raw_name is None:
            logger.warning("%s: %s has no .RAW beside it; skipped", where, name)
            continue
        info = lytro.parse_white_txt(members[name].read(), f"{where}:{name}")
        raw_member = members[raw_name]

        def load(info=info, raw_member=raw_member, raw_name=raw_name) -> np.ndarray:
            r = info.raw
            return lytro.unpack_raw(
                raw_member.read(), r.width, r.height, r.bits, r.endianness, f"{where}:{raw_name}"
            )

        hashes = _manifest_hashes((manifests or {}).get(folder), base[:-4])
        out.append(WhiteCandidate(f"{where}:{raw_name}", info, load, hashes))
    return out


def _manifest_hashes(manifest: dict | None, stem_upper: str) -> tuple[str, ...]:
    entries = (manifest or {}).get("calibrationFiles", [])
    return tuple(e["hash"] for e in entries if e["name"].rsplit(".", 1)[0].upper() == stem_upper)


def _folder_members(folder: Path, max_bytes: int) -> dict[str, _Member]:
    members = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name.upper().startswith("MOD_") and p.suffix.upper() != ".GCT":
            size = p.stat().st_size
            lytro.check_size(p, size, max_bytes)
            members[p.relative_to(folder).as_posix()] = _Member(size, p.read_bytes)
    return members


def _tar_members(path: Path, max_bytes: int) -> tuple[dict[str, _Member], dict[str, dict]]:
    """The MOD files of a tar (read on demand) and its manifests (folder → manifest).

    Every regular member's declared size is checked before anything is read (a sparse tar can
    declare gigabytes in a few kilobytes).
    """
    entries = []
    try:
        with tarfile.open(path) as tar:
            while (m := tar.next()) is not None:  # each size checked before the next header
                if m.isfile():
                    lytro.check_size(f"{path}: member {m.name}", m.size, max_bytes)
                    entries.append(m)
    except (tarfile.TarError, EOFError, ValueError) as err:
        raise FormatError(f"{path}: not a readable calibration tar ({err})") from None
    members: dict[str, _Member] = {}
    manifests: dict[str, dict] = {}
    for m in entries:
        name = _clean(m.name)
        folder, _, base = name.rpartition("/")
        if base.lower() == "cal_file_manifest.json":
            manifests[folder.upper()] = _manifest(_read_member(path, m.name, max_bytes), path)
        elif base.upper().startswith("MOD_") and not base.upper().endswith(".GCT"):
            read = functools.partial(_read_member, path, m.name, max_bytes)
            members[name] = _Member(m.size, read)
    return members, manifests


def _read_member(path: Path, name: str, max_bytes: int) -> bytes:
    try:
        with tarfile.open(path) as tar:
            fh = tar.extractfile(name)
            data = fh.read(max_bytes + 1) if fh is not None else b""
    except (tarfile.TarError, EOFError, KeyError, ValueError) as err:
        raise FormatError(f"{path}: cannot read member {name} ({err})") from None
    lytro.check_size(f"{path}: member {name}", len(data), max_bytes)
    return data


def _manifest(raw: bytes, path: Path) -> dict:
    """``cal_file_manifest.json``: ``{"calibrationFiles": [{"name", "hash"}, …]}``.

    Raises:
        FormatError: not JSON, or not that structure (naming the tar and the field).
    """
    where = f"{path}: cal_file_manifest.json"
    obj = lytro.parse_json(raw, where)
    entries = obj.get("calibrationFiles", [])
    if not isinstance(entries, list) or not all(
        isinstance(e, dict) and isinstance(e.get("name"), str) and isinstance(e.get("hash"), str)
        for e in entries
    ):
        raise FormatError(f"{where}: calibrationFiles is not a list of {{name, hash}} strings")
    return {"calibrationFiles": entries}


def _same(data: bytes) -> bytes:
    return data


def calibration_candidates(
    path: str | Path, max_bytes: int = lytro.MAX_FILE_BYTES
) -> list[WhiteCandidate]:
    """Every white image in a calibration folder, ``data.C.*`` archive or ``caldata-*.tar``.

    Raises:
        InputError: no such path, no white image in a folder, or a file over `max_bytes`.
        FormatError: an unreadable archive or white-image metadata.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such calibration file or folder")
    if path.is_dir():
        cands = _pair_candidates(_folder_members(path, max_bytes), str(path))
        for sub in sorted(path.rglob("data.C.0")) + sorted(path.rglob("*.tar")):
            cands += calibration_candidates(sub, max_bytes)
        mods = [p for p in path.rglob("*") if p.suffix.upper() == ".RAW"]
        if not cands and not mods:
            raise InputError(f"{path}: no white images (MOD_*.RAW/.TXT, data.C.*, caldata-*.tar)")
        return cands
    if tarfile.is_tarfile(path):
        members, manifests = _tar_members(path, max_bytes)
        return _pair_candidates(members, str(path), manifests)
    files = lytro.read_calibration_archive(path, full_names=True, max_bytes=max_bytes)
    members = {n: _Member(len(b), functools.partial(_same, b)) for n, b in files.items()}
    return _pair_candidates(members, str(path))


def select_white(cands: list[WhiteCandidate], capture: Capture, where: str) -> WhiteImage:
    """Choose the white image matching a capture (see module docstring for the order)."""
    info = capture.info
    size = (info.raw.width, info.raw.height)
    geom = capture_geometry_ref(capture)
    by_hash = [c for c in cands if geom and geom in c.hash_refs]
    if by_hash:
        return _load(by_hash[0])
    pool = [c for c in cands if (c.info.raw.width, c.info.raw.height) == size]
    if not pool:
        raise InputError(
            f"{where}: no white image of the capture's size {size[0]}x{size[1]} "
            f"among {len(cands)} in the calibration"
        )
    if info.serial:
        same = [c for c in pool if c.info.serial == info.serial]
        if not same and any(c.info.serial for c in pool):
            serials = sorted({c.info.serial for c in pool if c.info.serial})
            raise InputError(
                f"{where}: no white image for camera {info.serial} "
                f"(calibration is for {', '.join(serials)})"
            )
        pool = same or pool
    pool = _nearest(pool, "zoom_step", info.zoom_step)
    pool = _nearest(pool, "focus_step", info.focus_step)
    if len(pool) == 1:
        return _load(pool[0])
    loaded = [(float(c.load().mean()), i) for i, c in enumerate(pool)]
    return _load(pool[max(loaded)[1]])


def _nearest(pool: list[WhiteCandidate], attr: str, target: float | None) -> list[WhiteCandidate]:
    if target is None:
        return pool
    with_val = [c for c in pool if getattr(c.info, attr) is not None]
    if not with_val:
        return pool
    best = min(abs(getattr(c.info, attr) - target) for c in with_val)
    return [c for c in with_val if abs(getattr(c.info, attr) - target) == best]


def _load(c: WhiteCandidate) -> WhiteImage:
    logger.info("white image %s (zoom %s, focus %s)", c.name, c.info.zoom_step, c.info.focus_step)
    return WhiteImage(c.load(), c.info, c.name)


def capture_geometry_ref(capture: Capture) -> str | None:
    """The Illum frame's ``geometryCorrectionRef`` (hash of its calibration file), if any."""
    ref = capture.frame_refs.get("geometryCorrectionRef") if capture.frame_refs else None
    return ref if isinstance(ref, str) else None


def load_white(
    path: str | Path, capture: Capture, max_bytes: int = lytro.MAX_FILE_BYTES
) -> WhiteImage:
    """Load a white image from any accepted source (module docstring) for `capture`.

    Raises:
        InputError, FormatError: a missing, unreadable or oversized (`max_bytes`) source.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such white image")
    suffix = path.suffix.upper()
    if path.is_dir() or suffix == ".TAR" or path.name.startswith("data.C."):
        return select_white(calibration_candidates(path, max_bytes), capture, str(path))
    if suffix in (".RAW", ".TXT"):
        return _load_pair(path, max_bytes)
    try:
        cont = lytro.read_container(path, max_bytes=max_bytes)
    except FormatError:
        if tarfile.is_tarfile(path):
            return select_white(calibration_candidates(path, max_bytes), capture, str(path))
        raise
    if "files" in cont.toc:
        return select_white(calibration_candidates(path, max_bytes), capture, str(path))
    white_cap = lytro.capture_from_container(cont)
    if white_cap.white is not None:  # a Desktop export: its white is its own camera's
        winfo = white_cap.white_info
        if winfo is not None and not winfo.serial:
            winfo = replace(winfo, serial=white_cap.info.serial)
        return WhiteImage(white_cap.white, winfo, f"{path} (modulationDataRef)")
    return WhiteImage(white_cap.raw, white_cap.info, str(path))


def _load_pair(path: Path, max_bytes: int) -> WhiteImage:
    stem = path.with_suffix("")
    raw = next((p for p in (stem.with_suffix(s) for s in (".RAW", ".raw")) if p.exists()), None)
    txt = next(
        (p for p in (stem.with_suffix(s) for s in (".TXT", ".txt", ".json")) if p.exists()), None
    )
    if raw is None or txt is None:
        raise InputError(f"{path}: a white image needs both {stem.name}.RAW and {stem.name}.TXT")
    for p in (raw, txt):
        lytro.check_size(p, p.stat().st_size, max_bytes)
    info, dn = lytro.read_white_pair(raw.read_bytes(), txt.read_bytes(), str(raw))
    return WhiteImage(dn, info, str(raw))


def check_white(white: WhiteImage, capture: Capture) -> None:
    """Raise InputError when the white image cannot serve this capture.

    Refused: another size, camera generation or mosaic, and a white image of another unit
    (both serials known and different: each unit's microlens array sits differently).
    """
    ws, cs = white.info.serial, capture.info.serial
    if ws and cs and ws != cs:
        raise InputError(
            f"{white.source}: white image is from camera {ws} but {capture.path} is from "
            f"camera {cs}: use that camera's own white image or calibration"
        )
    wr, cr = white.info.raw, capture.info.raw
    if (wr.width, wr.height) != (cr.width, cr.height):
        raise InputError(
            f"{white.source}: white image is {wr.width}x{wr.height} but "
            f"{capture.path} is {cr.width}x{cr.height}"
        )
    if white.info.generation != capture.info.generation:
        raise InputError(
            f"{white.source}: white image is from a {white.info.generation} camera "
            f"but {capture.path} is from a {capture.info.generation}"
        )
    if wr.bayer != cr.bayer:
        raise InputError(
            f"{white.source}: white image mosaic {wr.bayer} differs from "
            f"{capture.path}'s {cr.bayer}"
        )


#: a white image whose lattice is further than this from the capture's own (95th percentile
#: over the frame, `calibrate.CaptureCheck.mismatch_px`) is refused (or, forced, warned about)
WHITE_MISMATCH_LIMIT_PX = 0.5


def check_white_on_capture(
    white: WhiteImage, capture: Capture, grid: LensletGrid, force: bool = False
) -> CaptureCheck:
    """Compare the white image's lattice with the micro-images of the capture itself.

    Whatever the serials say, a white image of another unit (or of a far-off zoom) puts its
    lenslet centres where the capture has none: its lattice is compared with the lattice
    measured on the capture (`calibrate.check_on_capture`), and a mismatch over
    `WHITE_MISMATCH_LIMIT_PX` is refused, or with `force` only warned about.

    Raises:
        InputError: the lattices disagree (naming both files and the distance).
    """
    check = calibrate.check_on_capture(capture.raw, capture.info.raw, grid)
    if check.lenslets < 50:
        logger.warning(
            "%s: too few micro-images bright enough to check the white image %s against it",
            capture.path,
            white.source,
        )
        return check
    if check.mismatch_px > WHITE_MISMATCH_LIMIT_PX:
        msg = (
            f"{white.source}: the white image's lenslet lattice lies {check.mismatch_px:.2f} px "
            f"from the lattice measured on {capture.path} (limit {WHITE_MISMATCH_LIMIT_PX} px): "
            "it is not this camera's white image (or not at its zoom and focus)"
        )
        if not force:
            raise InputError(msg + "; give the right one, or --force to use it anyway")
        logger.warning("%s; used anyway (--force)", msg)
    return check
