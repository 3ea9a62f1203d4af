"""Real rigs: OpenCV stereo calibrations, rectified triplets, depth and point clouds.

A DSLR user shoots the left and right views (and, from the left position, the defocused
view) with a calibrated pair of positions. :func:`rectify_triplet` turns the three photos
into a triplet hdfd reads: rows of the left and right views match, the defocused view is
warped by the left camera's map, and ``meta.json`` records the rectified camera
(:class:`RectifiedCamera`). From a disparity map and that camera, :func:`depth_from_disparity`
gives depth in metres and :func:`point_cloud` the 3D points.

Conventions: OpenCV's. A calibration holds ``K1, D1, K2, D2`` (intrinsics, distortion) and
``R, T`` with ``X2 = R·X1 + T`` (a point in camera 1's frame to camera 2's); ``T`` is in the
calibration's unit (``translation_unit``). Camera frame: x right, y down, z forward (metres).
Depth ``Z = f·B / d`` with ``f`` the rectified focal length (px), ``B`` the baseline (m) and
``d`` the disparity (px, ``x_right = x_left − d``).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import __version__, io
from hdfd_cli.choices import CALIBRATION_UNITS
from hdfd_cli.color import linear_to_srgb
from hdfd_cli.errors import FormatError, InputError

logger = logging.getLogger(__name__)

CALIBRATION_KEYS = {
    "K1": ("K1", "M1", "cameraMatrix1"),
    "D1": ("D1", "distCoeffs1"),
    "K2": ("K2", "M2", "cameraMatrix2"),
    "D2": ("D2", "distCoeffs2"),
    "R": ("R",),
    "T": ("T",),
}
"""The matrices a calibration must hold, with the names OpenCV's samples also use."""
UNIT_TO_M = CALIBRATION_UNITS
SUSPICIOUS_BASELINE_M = 5.0
"""A baseline above this (m) most likely means the calibration is in mm or cm."""


# ----------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class StereoCalibration:
    """An OpenCV stereo calibration (see the module docstring for the conventions).

    Attributes:
        K1, K2: (3, 3) float64 camera matrices, px.
        D1, D2: (N,) float64 distortion coefficients (OpenCV order k1 k2 p1 p2 [k3 ...]).
        R: (3, 3) float64 rotation from camera 1 to camera 2.
        T: (3,) float64 translation from camera 1 to camera 2, in the calibration's unit.
        source: the file it was read from.
    """

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    source: str = ""


@dataclass(frozen=True)
class RectifiedCamera:
    """The left camera after rectification, as ``meta.json`` records it (``"camera"``).

    Attributes:
        focal_length_px: rectified focal length, px.
        baseline_m: distance between the two camera centres, m.
        principal_point_px: (cx, cy) px; None = the image centre.
    """

    focal_length_px: float
    baseline_m: float
    principal_point_px: tuple[float, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the ``camera`` entry of ``meta.json``)."""
        pp = None if self.principal_point_px is None else list(self.principal_point_px)
        return {
            "focal_length_px": self.focal_length_px,
            "baseline_m": self.baseline_m,
            "principal_point_px": pp,
        }


def read_calibration(path: str | os.PathLike[str]) -> StereoCalibration:
    """Read K1, D1, K2, D2, R, T from an OpenCV YAML/XML file or a JSON file.

    JSON values may be nested lists or OpenCV's ``{"rows", "cols", "data"}`` matrices; YAML
    and XML are read by ``cv2.FileStorage`` (``!!opencv-matrix`` or plain sequences).

    Raises:
        InputError: missing file or matrix, or a matrix of the wrong shape.
        FormatError: the file cannot be parsed.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such calibration file")
    raw = _read_json_matrices(p) if p.suffix.lower() == ".json" else _read_opencv_matrices(p)
    found = {}
    for key, names in CALIBRATION_KEYS.items():
        value = next((raw[n] for n in names if raw.get(n) is not None), None)
        if value is None:
            raise InputError(f"{p}: calibration has no {key} (expected K1, D1, K2, D2, R, T)")
        found[key] = np.asarray(value, dtype=np.float64)
    return _checked_calibration(found, str(p))


def _read_json_matrices(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as err:
        raise FormatError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a JSON object with K1, D1, K2, D2, R, T")
    return {k: _json_matrix(v) for k, v in data.items()}


def _json_matrix(value: Any) -> Any:
    if isinstance(value, dict) and {"rows", "cols", "data"} <= value.keys():
        return np.asarray(value["data"], np.float64).reshape(value["rows"], value["cols"])
    return value if isinstance(value, list) else None


def _read_opencv_matrices(path: Path) -> dict[str, Any]:
    import cv2

    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as err:
        raise FormatError(f"{path}: not an OpenCV YAML/XML file ({err.msg.strip()})") from None
    if not storage.isOpened():
        raise FormatError(f"{path}: not an OpenCV YAML/XML file")
    try:
        root = storage.root()
        names = root.keys()  # a FileNode is not iterable
        return {name: _node_value(root.getNode(name)) for name in names}
    finally:
        storage.release()


def _node_value(node) -> Any:
    if node.isMap() and not node.getNode("data").empty():
        return node.mat()
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isReal() or node.isInt():
        return node.real()
    return None


def _checked_calibration(m: dict[str, np.ndarray], source: str) -> StereoCalibration:
    shapes = {"K1": (3, 3), "K2": (3, 3), "R": (3, 3)}
    for key, shape in shapes.items():
        if m[key].shape != shape:
            raise InputError(f"{source}: {key} must be 3x3, got shape {m[key].shape}")
    for key in ("D1", "D2"):
        m[key] = m[key].reshape(-1)
        if m[key].size not in (4, 5, 8, 12, 14):
            raise InputError(
                f"{source}: {key} must have 4, 5, 8, 12 or 14 coefficients, got {m[key].size}"
            )
    m["T"] = m["T"].reshape(-1)
    if m["T"].size != 3:
        raise InputError(f"{source}: T must have 3 values, got {m['T'].size}")
    if not all(np.isfinite(v).all() for v in m.values()):
        raise InputError(f"{source}: calibration has NaN or infinite values")
    return StereoCalibration(source=source, **m)


# ----------------------------------------------------------------------------- rectification


@dataclass(frozen=True)
class RectifyConfig:
    """Options of :func:`rectify_triplet`.

    Attributes:
        translation_unit: unit of the calibration's T: ``m``, ``cm`` or ``mm``.
        alpha: OpenCV's free scaling: 0 keeps only valid pixels (no black border), 1 keeps
            every source pixel (black corners).
        bits: bits per channel of the PNGs written (8 or 16).
        overwrite: redo a folder that has ``meta.json``.
    """

    translation_unit: str = "m"
    alpha: float = 0.0
    bits: int = 16
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.translation_unit not in UNIT_TO_M:
            raise InputError(f"unit must be m, cm or mm, got {self.translation_unit!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise InputError(f"alpha must be in [0, 1], got {self.alpha}")


@dataclass(frozen=True)
class RectifyMaps:
    """Rectification of one calibrated pair at one image size.

    Attributes:
        left, right: (map_x, map_y) float32 (H, W) for ``cv2.remap``.
        camera: the rectified left camera.
    """

    left: tuple[np.ndarray, np.ndarray]
    right: tuple[np.ndarray, np.ndarray]
    camera: RectifiedCamera


def rectify_maps(
    calibration: StereoCalibration,
    size_wh: tuple[int, int],
    config: RectifyConfig = RectifyConfig(),
) -> RectifyMaps:
    """``cv2.stereoRectify`` (zero disparity at infinity) and the remap tables for both views.

    Raises:
        InputError: the rig is vertical, or the right camera is left of the left one.
    """
    import cv2

    c = calibration
    try:
        r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(
            c.K1,
            c.D1,
            c.K2,
            c.D2,
            size_wh,
            c.R,
            c.T.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=config.alpha,
        )
    except cv2.error as err:
        raise InputError(
            f"{c.source}: OpenCV cannot rectify with this calibration ({err.msg.strip()})"
        ) from None
    if abs(p2[1, 3]) > abs(p2[0, 3]):
        raise InputError(
            f"{c.source}: a vertical rig (T mostly along y); hdfd needs the "
            "right camera beside the left one"
        )
    if p2[0, 3] > 0:
        raise InputError(
            f"{c.source}: camera 2 is left of camera 1 (T_x > 0): give the "
            "images of camera 2 as LEFT and those of camera 1 as RIGHT"
        )
    focal_px = float(p1[0, 0])
    baseline_m = float(-p2[0, 3] / p2[0, 0]) * UNIT_TO_M[config.translation_unit]
    if baseline_m > SUSPICIOUS_BASELINE_M:
        logger.warning("baseline %.1f m: is the calibration in mm or cm? (--unit)", baseline_m)
    camera = RectifiedCamera(focal_px, baseline_m, (float(p1[0, 2]), float(p1[1, 2])))
    left = cv2.initUndistortRectifyMap(c.K1, c.D1, r1, p1, size_wh, cv2.CV_32FC1)
    right = cv2.initUndistortRectifyMap(c.K2, c.D2, r2, p2, size_wh, cv2.CV_32FC1)
    return RectifyMaps(tuple(left), tuple(right), camera)


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Resample a float32 (H, W, 3) image through ``maps`` (bilinear, borders replicated)."""
    import cv2

    return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def rectify_triplet(
    calibration_path: str | os.PathLike[str],
    left: str | os.PathLike[str],
    right: str | os.PathLike[str],
    defocus: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: RectifyConfig = RectifyConfig(),
) -> tuple[Path, RectifiedCamera]:
    """Write a rectified triplet folder from a calibration and three photos.

    ``left`` and ``defocus`` are shot from camera 1's position (the defocused view differs
    only in aperture or focus) and are both warped by camera 1's map; ``right`` by camera
    2's. RAW photos are developed linear with one white balance (the left one's) and stored
    sRGB-encoded, like every triplet PNG. ``meta.json`` (written last) records the rectified
    camera under ``"camera"``.

    Returns:
        The folder and the rectified camera.

    Raises:
        InputError: bad calibration or images (sizes differ, missing files), or ``out`` is a
            finished triplet and ``overwrite`` is off.
        FormatError: undecodable image or calibration.
    """
    folder = Path(out)
    if (folder / "meta.json").is_file() and not config.overwrite:
        raise InputError(f"{folder}: already a rectified triplet (use --overwrite to redo)")
    calibration = read_calibration(calibration_path)
    images = _read_photos({"left": left, "right": right, "defocus": defocus})
    h, w = images["left"].shape[:2]
    maps = rectify_maps(calibration, (w, h), config)
    rectified = {
        "left": remap(images["left"], maps.left),
        "right": remap(images["right"], maps.right),
        "defocus": remap(images["defocus"], maps.left),
    }
    meta = {
        "source": "rectify",
        "hdfd_version": __version__,
        "calibration": str(calibration_path),
        "photos": {
            name: str(p) for name, p in (("left", left), ("right", right), ("defocus", defocus))
        },
        "camera": maps.camera.as_dict(),
        "rectification": {
            "alpha": config.alpha,
            "translation_unit": config.translation_unit,
            "size_hw": [h, w],
            "zero_disparity_at_infinity": True,
        },
    }
    triplet = io.Triplet(meta=meta, **rectified)
    io.write_triplet(folder, triplet, bits=config.bits)
    return folder, maps.camera


def _read_photos(paths: dict[str, str | os.PathLike[str]]) -> dict[str, np.ndarray]:
    """float32 (H, W, 3) sRGB-encoded RGB per name; RAW ones share the left's white balance."""
    raws = [Path(p) for p in paths.values() if Path(p).suffix.lower() in io.RAW_SUFFIXES]
    balance = io.raw_camera_white_balance(raws[0]) if raws else None
    images, files = {}, {}
    for name, p in paths.items():
        files[name] = Path(p).name
        image = io.read_image(p, raw_white_balance=balance)
        if Path(p).suffix.lower() in io.RAW_SUFFIXES:
            image = np.clip(linear_to_srgb(image), 0.0, 1.0).astype(np.float32)
        images[name] = image
    sizes = {name: image.shape[:2] for name, image in images.items()}
    if len(set(sizes.values())) > 1:
        listing = ", ".join(f"{n} {files[n]} {w}x{h}" for n, (h, w) in sizes.items())
        raise InputError(
            f"photos differ in size ({listing}); rectify needs all three at the "
            "calibration's resolution"
        )
    return images


# ----------------------------------------------------------------------------- depth


def camera_from_meta(meta: dict[str, Any]) -> RectifiedCamera | None:
    """The ``"camera"`` entry of a triplet's ``meta.json`` (None when absent or incomplete)."""
    entry = meta.get("camera") if isinstance(meta, dict) else None
    if not isinstance(entry, dict):
        return None
    focal, baseline = entry.get("focal_length_px"), entry.get("baseline_m")
    if not isinstance(focal, int | float) or not isinstance(baseline, int | float):
        return None
    pp = entry.get("principal_point_px")
    principal = (float(pp[0]), float(pp[1])) if isinstance(pp, list) and len(pp) == 2 else None
    return RectifiedCamera(float(focal), float(baseline), principal)


def depth_from_disparity(
    disparity_px: np.ndarray, focal_length_px: float, baseline_m: float
) -> np.ndarray:
    """Depth ``Z = f·B / d``: float32 (H, W) metres from (H, W) px; NaN where ``d`` is not a
    positive finite number (invalid, or at infinity)."""
    d = np.asarray(disparity_px, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    depth = np.full(d.shape, np.nan)
    depth[valid] = focal_length_px * baseline_m / d[valid]
    return depth.astype(np.float32)


def point_cloud(
    depth_m: np.ndarray, rgb_u8: np.ndarray, camera: RectifiedCamera
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every finite depth pixel: float32 (N, 3) metres and uint8 (N, 3) colours.

    Pixel (x, y) with depth Z is ``((x − cx)·Z/f, (y − cy)·Z/f, Z)`` in the left camera's
    frame (x right, y down, z forward); ``(cx, cy)`` defaults to the image centre.
    """
    h, w = depth_m.shape
    cx, cy = camera.principal_point_px or ((w - 1) / 2.0, (h - 1) / 2.0)
    ys, xs = np.nonzero(np.isfinite(depth_m))
    z = depth_m[ys, xs].astype(np.float64)
    f = camera.focal_length_px
    xyz = np.stack([(xs - cx) * z / f, (ys - cy) * z / f, z], axis=1).astype(np.float32)
    return xyz, np.ascontiguousarray(rgb_u8[ys, xs], dtype=np.uint8)
