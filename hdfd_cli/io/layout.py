"""The triplet and dataset layout on disk (drawn in :mod:`hdfd_cli.io`): a triplet's files
read and written (:class:`Triplet`, :func:`read_triplet`, :func:`write_triplet`), and the
triplets found under dataset folders, triplet folders and globs (:func:`find_triplets`).
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.io.files import read_json, write_json
from hdfd_cli.io.images import (
    RASTER_SUFFIXES,
    RAW_SUFFIXES,
    raw_camera_white_balance,
    read_png,
    read_raw,
    to_float_rgb,
    write_image,
)
from hdfd_cli.io.pfm import read_pfm, write_pfm

logger = logging.getLogger("hdfd_cli.io")
"""Messages keep the logger name they had before ``io`` became a package."""


IMAGE_NAMES = ("left", "right", "defocus")
"""The three images of a triplet, by file stem."""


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


def check_disparity_within_width(path: object, disparity_px: np.ndarray) -> None:
    """Refuse finite disparities above the map's width: no point seen in both views of a
    W px wide pair is shifted by more than W px, so such values (1e10, 1e30) are a broken
    file, and would give a blur, a loss or a search range of that size.

    Raises:
        InputError: naming the largest value and the width.
    """
    width = disparity_px.shape[1]
    finite = disparity_px[np.isfinite(disparity_px)]
    top = float(finite.max(initial=0.0))
    if top > width:
        raise InputError(
            f"{path}: disparity up to {top:.4g} px is larger than the image width ({width} px); "
            "no point seen in both views has such a disparity"
        )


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
