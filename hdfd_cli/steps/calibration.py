"""OpenCV stereo calibrations: read one file or OpenCV's two-file layout, and check it.

Conventions: OpenCV's. A calibration holds ``K1, D1, K2, D2`` (intrinsics, distortion) and
``R, T`` with ``X2 = R·X1 + T`` (a point in camera 1's frame to camera 2's); ``T`` is in the
calibration's unit. OpenCV's stereo calibration sample writes two files, ``intrinsics.yml``
(``M1, D1, M2, D2``) and ``extrinsics.yml`` (``R, T, R1, R2, P1, P2, Q``); both layouts
are read, as YAML/XML (``cv2.FileStorage``) or JSON.

Every matrix is checked before OpenCV sees it, so a bad file gives one line naming it and
the problem rather than a ``cv2.error`` or a garbage triplet: shapes, finite values, camera
matrices that are invertible and of the pinhole form, a rotation that is orthonormal with
determinant +1, a non-zero baseline.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.io import read_json

CALIBRATION_KEYS = {
    "K1": ("K1", "M1", "cameraMatrix1"),
    "D1": ("D1", "distCoeffs1"),
    "K2": ("K2", "M2", "cameraMatrix2"),
    "D2": ("D2", "distCoeffs2"),
    "R": ("R",),
    "T": ("T",),
}
"""The matrices a calibration must hold, with the names OpenCV's samples also use."""
SIZE_KEYS = (("image_width", "image_height"), ("imageSize",), ("image_size",))
"""Where a calibration file may state the image size it was made at (W, H)."""
TWO_FILE_LAYOUT = ("intrinsics", "extrinsics")
"""The stems of OpenCV's stereo sample layout (``.yml``, ``.yaml``, ``.xml`` or ``.json``)."""
ROTATION_TOLERANCE = 1e-3
"""Largest |RᵀR − I| entry (and |det R − 1|) accepted as a rotation."""
DISTORTION_SIZES = (4, 5, 8, 12, 14)


@dataclass(frozen=True)
class StereoCalibration:
    """An OpenCV stereo calibration (see the module docstring for the conventions).

    Attributes:
        K1, K2: (3, 3) float64 camera matrices, px.
        D1, D2: (N,) float64 distortion coefficients (OpenCV order k1 k2 p1 p2 [k3 ...]).
        R: (3, 3) float64 rotation from camera 1 to camera 2.
        T: (3,) float64 translation from camera 1 to camera 2, in the calibration's unit.
        source: the file (or files, joined by ``+``) it was read from.
        size_wh: the image size (W, H) px the calibration was made at, when a file states it.
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    source: str = ""
    size_wh: tuple[int, int] | None = None

    def scaled_to(self, size_wh: tuple[int, int], from_wh: tuple[int, int]) -> StereoCalibration:
        """The same rig for images resized from ``from_wh`` to ``size_wh``: the camera
        matrices' x row scales by the width ratio, the y row by the height ratio (OpenCV's
        pixel-centre convention: ``c' = (c + 0.5)·s − 0.5``); distortion, R and T stay."""
        sx, sy = size_wh[0] / from_wh[0], size_wh[1] / from_wh[1]

        def scale(k: np.ndarray) -> np.ndarray:
            out = k.copy()
            out[0, 0], out[0, 1] = k[0, 0] * sx, k[0, 1] * sx
            out[1, 1] = k[1, 1] * sy
            out[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
            out[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
            return out

        return replace(self, K1=scale(self.K1), K2=scale(self.K2), size_wh=tuple(size_wh))


def calibration_files(
    path: str | os.PathLike[str], extrinsics: str | os.PathLike[str] | None = None
) -> list[Path]:
    """The file(s) a calibration argument names: a file (plus ``extrinsics`` when given), or
    a folder in OpenCV's two-file layout (``intrinsics.*`` + ``extrinsics.*``).

    Raises:
        InputError: a file is missing, or the folder has no such pair.
    """
    p = Path(path)
    if p.is_dir():
        found = [_layout_file(p, stem) for stem in TWO_FILE_LAYOUT]
        if extrinsics is not None:
            found[1] = Path(extrinsics)
        files = found
    else:
        files = [p] + ([Path(extrinsics)] if extrinsics is not None else [])
    for f in files:
        if not f.is_file():
            raise InputError(f"{f}: no such calibration file")
    return files


def _layout_file(folder: Path, stem: str) -> Path:
    candidates = [folder / f"{stem}{s}" for s in (".yml", ".yaml", ".xml", ".json")]
    existing = [c for c in candidates if c.is_file()]
    if not existing:
        raise InputError(
            f"{folder}: a calibration folder needs intrinsics.yml and extrinsics.yml "
            "(OpenCV's stereo sample layout); found no "
            f"{stem}.yml/.yaml/.xml/.json"
        )
    if len(existing) > 1:
        names = ", ".join(c.name for c in existing)
        raise InputError(f"{folder}: several {stem} files ({names}); keep one")
    return existing[0]


def read_calibration(
    path: str | os.PathLike[str], extrinsics: str | os.PathLike[str] | None = None
) -> StereoCalibration:
    """Read K1, D1, K2, D2, R, T from an OpenCV YAML/XML or JSON file, from two files
    (``extrinsics`` holds R and T), or from a folder in OpenCV's two-file layout.

    JSON values may be nested lists or OpenCV's ``{"rows", "cols", "data"}`` matrices; YAML
    and XML are read by ``cv2.FileStorage`` (``!!opencv-matrix`` or plain sequences). A
    name found in both files must agree.

    Raises:
        InputError: missing file or matrix, or a matrix that is not usable (see the module
            docstring).
        FormatError: a file cannot be parsed.
    """
    files = calibration_files(path, extrinsics)
    raw: dict[str, Any] = {}
    for f in files:
        for name, value in _read_matrices(f).items():
            if value is not None:
                raw.setdefault(name, value)
    source = "+".join(str(f) for f in files)
    found = {}
    for key, names in CALIBRATION_KEYS.items():
        value = next((raw[n] for n in names if raw.get(n) is not None), None)
        if value is None:
            hint = ""
            if key in ("R", "T") and len(files) == 1:
                hint = (
                    "; an OpenCV two-file calibration? give the folder holding "
                    "intrinsics.yml and extrinsics.yml, or --extrinsics FILE"
                )
            raise InputError(
                f"{source}: calibration has no {key} (expected K1, D1, K2, D2, R, T){hint}"
            )
        found[key] = _as_matrix(value, key, source)
    return _checked_calibration(found, source, _size_wh(raw, source))


def _read_matrices(path: Path) -> dict[str, Any]:
    return _read_json_matrices(path) if path.suffix.lower() == ".json" else _read_opencv(path)


def _read_json_matrices(path: Path) -> dict[str, Any]:
    data = read_json(path)
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a JSON object with K1, D1, K2, D2, R, T")
    return {k: _json_matrix(v, k, path) for k, v in data.items()}


def _json_matrix(value: Any, name: str, path: Path) -> Any:
    """A JSON entry as a float64 array (OpenCV matrix dict or nested lists), a number, or
    None for entries of other kinds (ignored unless required)."""
    if isinstance(value, dict) and {"rows", "cols", "data"} <= value.keys():
        rows, cols, data = value["rows"], value["cols"], value["data"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (rows, cols)):
            raise InputError(f"{path}: {name}: rows and cols must be integers")
        flat = _numbers(data, name, path)
        if flat.size != rows * cols:
            raise InputError(f"{path}: {name}: {flat.size} values for a {rows}x{cols} matrix")
        return flat.reshape(rows, cols)
    if isinstance(value, list):
        return _numbers(value, name, path)
    if isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    return None


def _numbers(value: Any, name: str, path: Path) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise InputError(
            f"{path}: {name} is not a matrix of numbers (ragged rows or non-numbers)"
        ) from None
    return array


def _read_opencv(path: Path) -> dict[str, Any]:
    import cv2

    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV raises SystemError on an empty file
        raise FormatError(f"{path}: empty, or not an OpenCV YAML/XML file") from None
    if not storage.isOpened():
        raise FormatError(f"{path}: not an OpenCV YAML/XML file")
    try:
        root = storage.root()
        if root.empty() or not root.isMap():
            raise FormatError(f"{path}: empty, or not an OpenCV YAML/XML map of matrices")
        return {name: _node_value(root.getNode(name), name, path) for name in root.keys()}  # noqa: SIM118 (a FileNode is not iterable)
    except (cv2.error, SystemError):
        raise FormatError(
            f"{path}: a matrix OpenCV cannot read (check its rows, cols, dt and data)"
        ) from None
    finally:
        storage.release()


def _node_value(node, name: str, path: Path, depth: int = 0) -> Any:
    if depth > 8:
        raise FormatError(f"{path}: {name} is nested too deeply")
    if node.isMap() and not node.getNode("data").empty():
        matrix = node.mat()
        if matrix is None:
            raise InputError(f"{path}: {name}: not a readable opencv-matrix (rows/cols/dt)")
        return np.asarray(matrix, np.float64)
    if node.isSeq():
        values = [_node_value(node.at(i), name, path, depth + 1) for i in range(node.size())]
        if any(v is None for v in values):
            raise InputError(f"{path}: {name} is not a matrix of numbers")
        return _numbers(values, name, path)
    if node.isReal() or node.isInt():
        return float(node.real())
    return None


def _as_matrix(value: Any, key: str, source: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if not np.isfinite(array).all():
        raise InputError(f"{source}: {key} has NaN or infinite values")
    return array


def _size_wh(raw: dict[str, Any], source: str) -> tuple[int, int] | None:
    """The calibration's image size (W, H) when a file states it, else None."""
    for keys in SIZE_KEYS:
        values = [raw.get(k) for k in keys]
        if any(v is None for v in values):
            continue
        flat = np.concatenate([np.ravel(np.asarray(v, np.float64)) for v in values])
        if flat.size != 2 or not np.isfinite(flat).all() or (flat < 1).any():
            raise InputError(f"{source}: {'/'.join(keys)} must be a width and a height")
        return int(flat[0]), int(flat[1])
    return None


def _checked_calibration(
    m: dict[str, np.ndarray], source: str, size_wh: tuple[int, int] | None
) -> StereoCalibration:
    for key in ("K1", "K2", "R"):
        if m[key].shape != (3, 3):
            raise InputError(f"{source}: {key} must be 3x3, got shape {m[key].shape}")
    for key in ("K1", "K2"):
        _check_camera_matrix(m[key], key, source)
    for key in ("D1", "D2"):
        m[key] = m[key].reshape(-1)
        if m[key].size not in DISTORTION_SIZES:
            raise InputError(
                f"{source}: {key} must have 4, 5, 8, 12 or 14 coefficients, got {m[key].size}"
            )
    m["T"] = m["T"].reshape(-1)
    if m["T"].size != 3:
        raise InputError(f"{source}: T must have 3 values, got {m['T'].size}")
    if not np.linalg.norm(m["T"]) > 0:
        raise InputError(f"{source}: T is zero: the two cameras are in one place")
    _check_rotation(m["R"], source)
    return StereoCalibration(source=source, size_wh=size_wh, **m)


def _check_camera_matrix(k: np.ndarray, key: str, source: str) -> None:
    """A pinhole camera matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0."""
    pinhole = abs(k[1, 0]) < 1e-9 and abs(k[2, 0]) < 1e-9 and abs(k[2, 1]) < 1e-9
    if not (pinhole and abs(k[2, 2] - 1.0) < 1e-6):
        raise InputError(f"{source}: {key} is not a camera matrix (last row must be 0 0 1)")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise InputError(
            f"{source}: {key} has focal lengths fx={k[0, 0]:g}, fy={k[1, 1]:g}; "
            "both must be positive (an invertible camera matrix)"
        )


def _check_rotation(r: np.ndarray, source: str) -> None:
    error = float(np.abs(r.T @ r - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if error > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        raise InputError(
            f"{source}: R is not a rotation (|RᵀR − I| up to {error:.3g}, det {det:.3g}); "
            "it must be orthonormal with determinant +1"
        )


def check_image_size(calibration: StereoCalibration, size_wh: tuple[int, int]) -> None:
    """Refuse photos that cannot be at the calibration's resolution.

    With the calibration's size known, it must equal ``size_wh``. Without it, both
    principal points must lie in the central 60 % of the photos (a calibration made at
    twice the photos' size puts them near or beyond the far border).

    Raises:
        InputError: naming both sizes (or the principal point) and the options that help.
    """
    w, h = size_wh
    if calibration.size_wh is not None:
        if tuple(calibration.size_wh) != (w, h):
            cw, ch = calibration.size_wh
            raise InputError(
                f"{calibration.source}: calibrated at {cw}x{ch} but the photos are {w}x{h}; "
                "give photos at the calibration's resolution, or --scale-intrinsics to scale "
                "the camera matrices to these photos"
            )
        return
    for key in ("K1", "K2"):
        cx, cy = getattr(calibration, key)[0, 2], getattr(calibration, key)[1, 2]
        if not (0.2 * w <= cx <= 0.8 * w and 0.2 * h <= cy <= 0.8 * h):
            raise InputError(
                f"{calibration.source}: {key}'s principal point ({cx:.1f}, {cy:.1f}) px is "
                f"far from the centre of the {w}x{h} photos: were they calibrated at another "
                "resolution? Give --calibration-size WxH (with --scale-intrinsics to use "
                "these photos)"
            )
