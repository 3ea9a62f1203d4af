"""White images: load one given explicitly, or choose the right one from a calibration set.

Accepted white-image sources (``--white-left/--white-right``):

* a ``MOD_xxxx.RAW`` + ``MOD_xxxx.TXT`` pair (either file may be named),
* a white-image LFP (a picture whose frame is a modulation frame),
* a Desktop-exported Illum ``.lfp`` that carries the white image (``modulationDataRef``),
* anything ``--calibration`` accepts (then the matching white image is chosen).

Calibration sets (``--calibration``, repeatable: one per camera): a camera's calibration folder
(``MOD_*`` pairs, possibly in sub-folders), a ``data.C.0`` archive (following ``nextFile``
volumes), ``caldata-<serial>.tar``, or a folder holding any of these (several cameras' tars).
A white image is never used for a capture from another unit (`check_white`). The choice
follows the reference tools: the capture's geometry-correction hash when a
``cal_file_manifest.json`` maps it to a file, else same camera serial → same sensor size →
nearest zoomStep → nearest focusStep → brightest exposure.
"""

from __future__ import annotations

import json
import logging
import tarfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield.container import Capture, FrameInfo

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


def _pair_candidates(
    files: dict[str, bytes], where: str, manifest: dict | None = None
) -> list[WhiteCandidate]:
    """Candidates from a name → bytes mapping holding MOD_xxxx.RAW/.TXT (and .GCT) files."""
    by_upper = {n.upper(): n for n in files}
    hashes: dict[str, list[str]] = {}
    for entry in (manifest or {}).get("calibrationFiles", []):
        stem = entry["name"].rsplit(".", 1)[0].upper()
        hashes.setdefault(stem, []).append(entry["hash"])
    out = []
    for upper, name in sorted(by_upper.items()):
        base = upper.replace("\\", "/").rsplit("/", 1)[-1]
        if not (base.startswith("MOD_") and base.endswith(".TXT")):
            continue
        raw_name = by_upper.get(upper[:-4] + ".RAW")
        if raw_name is None:
            logger.warning("%s: %s has no .RAW beside it; skipped", where, name)
            continue
        info = lytro.parse_white_txt(files[name], f"{where}:{name}")
        raw_bytes = files[raw_name]

        def load(info=info, raw_bytes=raw_bytes, raw_name=raw_name) -> np.ndarray:
            r = info.raw
            return lytro.unpack_raw(
                raw_bytes, r.width, r.height, r.bits, r.endianness, f"{where}:{raw_name}"
            )

        out.append(
            WhiteCandidate(f"{where}:{raw_name}", info, load, tuple(hashes.get(upper[:-4], ())))
        )
    return out


def _folder_files(folder: Path) -> dict[str, bytes]:
    files = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name.upper().startswith("MOD_"):
            files[str(p.relative_to(folder))] = p.read_bytes()
    return files


def _tar_files(path: Path) -> tuple[dict[str, bytes], dict | None]:
    try:
        with tarfile.open(path) as tar:
            files = {}
            for member in tar.getmembers():
                if member.isfile():
                    fh = tar.extractfile(member)
                    files[member.name.rsplit("/", 1)[-1]] = fh.read() if fh else b""
    except tarfile.TarError as err:
        raise FormatError(f"{path}: not a readable calibration tar ({err})") from None
    manifest = None
    if "cal_file_manifest.json" in files:
        manifest = _manifest(files.pop("cal_file_manifest.json"), path)
    return files, manifest


def _manifest(raw: bytes, path: Path) -> dict:
    """``cal_file_manifest.json``: ``{"calibrationFiles": [{"name", "hash"}, …]}``.

    Raises:
        FormatError: not JSON, or not that structure (naming the tar and the field).
    """
    where = f"{path}: cal_file_manifest.json"
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(f"{where} is not valid JSON ({err})") from None
    entries = obj.get("calibrationFiles", []) if isinstance(obj, dict) else None
    if not isinstance(entries, list) or not all(
        isinstance(e, dict) and isinstance(e.get("name"), str) and isinstance(e.get("hash"), str)
        for e in entries
    ):
        raise FormatError(f"{where}: calibrationFiles is not a list of {{name, hash}} strings")
    return {"calibrationFiles": entries}


def calibration_candidates(path: str | Path) -> list[WhiteCandidate]:
    """Every white image in a calibration folder, ``data.C.*`` archive or ``caldata-*.tar``."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such calibration file or folder")
    if path.is_dir():
        cands = _pair_candidates(_pair_files_in(path), str(path))
        for sub in sorted(path.rglob("data.C.0")) + sorted(path.rglob("*.tar")):
            cands += calibration_candidates(sub)
        mods = [p for p in path.rglob("*") if p.suffix.upper() == ".RAW"]
        if not cands and not mods:
            raise InputError(f"{path}: no white images (MOD_*.RAW/.TXT, data.C.*, caldata-*.tar)")
        return cands
    if tarfile.is_tarfile(path):
        files, manifest = _tar_files(path)
        return _pair_candidates(files, str(path), manifest)
    return _pair_candidates(lytro.read_calibration_archive(path), str(path))


def _pair_files_in(folder: Path) -> dict[str, bytes]:
    files = _folder_files(folder)
    return {k: v for k, v in files.items() if not k.upper().endswith((".GCT",))}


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


def load_white(path: str | Path, capture: Capture) -> WhiteImage:
    """Load a white image from any accepted source (module docstring) for `capture`."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such white image")
    suffix = path.suffix.upper()
    if path.is_dir() or suffix == ".TAR" or path.name.startswith("data.C."):
        return select_white(calibration_candidates(path), capture, str(path))
    if suffix in (".RAW", ".TXT"):
        return _load_pair(path)
    try:
        cont = lytro.read_container(path)
    except FormatError:
        if tarfile.is_tarfile(path):
            return select_white(calibration_candidates(path), capture, str(path))
        raise
    if "files" in cont.toc:
        return select_white(calibration_candidates(path), capture, str(path))
    white_cap = lytro.read_capture(path)
    if white_cap.white is not None:  # a Desktop export: its white is its own camera's
        winfo = white_cap.white_info
        if winfo is not None and not winfo.serial:
            winfo = replace(winfo, serial=white_cap.info.serial)
        return WhiteImage(white_cap.white, winfo, f"{path} (modulationDataRef)")
    return WhiteImage(white_cap.raw, white_cap.info, str(path))


def _load_pair(path: Path) -> WhiteImage:
    stem = path.with_suffix("")
    raw = next((p for p in (stem.with_suffix(s) for s in (".RAW", ".raw")) if p.exists()), None)
    txt = next(
        (p for p in (stem.with_suffix(s) for s in (".TXT", ".txt", ".json")) if p.exists()), None
    )
    if raw is None or txt is None:
        raise InputError(f"{path}: a white image needs both {stem.name}.RAW and {stem.name}.TXT")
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
