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

import dataclasses
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import __version__, io
from hdfd_cli.choices import CALIBRATION_UNITS
from hdfd_cli.color import linear_to_srgb
from hdfd_cli.errors import InputError
from hdfd_cli.steps.calibration import (
    CALIBRATION_KEYS as CALIBRATION_KEYS,
)
from hdfd_cli.steps.calibration import (
    StereoCalibration,
    check_image_size,
    read_calibration,
)

logger = logging.getLogger(__name__)

UNIT_TO_M = CALIBRATION_UNITS
SUSPICIOUS_BASELINE_M = 5.0
"""A baseline above this (m) most likely means the calibration is in mm or cm."""
VALID_NAME = "valid.png"
"""The validity mask a rectified triplet carries: 255 where every view has image content,
0 in the black border that rectification leaves (``infer`` gives those pixels no disparity)."""
RECTIFICATION_MATRICES = ("R1", "R2", "P1", "P2", "Q")
"""What ``cv2.stereoRectify`` returns, recorded under OpenCV's names in ``meta.json``."""


@dataclass(frozen=True)
class RectifiedCamera:
    """The left camera after rectification, as ``meta.json`` records it (``"camera"``).

    Attributes:
        focal_length_px: rectified focal length, px.
        baseline_m: distance between the two camera centres, m.
        principal_point_px: (cx, cy) px; None = the image centre.
        rectified_from_camera: (3, 3) OpenCV's R1: a point in the left camera's own frame
            ``X`` is ``R1·X`` in the rectified frame (None: not recorded, identity).
    """

    focal_length_px: float
    baseline_m: float
    principal_point_px: tuple[float, float] | None = None
    rectified_from_camera: np.ndarray | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the ``camera`` entry of ``meta.json``)."""
        pp = None if self.principal_point_px is None else list(self.principal_point_px)
        return {
            "focal_length_px": self.focal_length_px,
            "baseline_m": self.baseline_m,
            "principal_point_px": pp,
        }


# ----------------------------------------------------------------------------- rectification


@dataclass(frozen=True)
class LensSettings:
    """The defocused shot's lens in a photographer's units (all optional together).

    Attributes:
        focus_distance_m: distance focused on, m (from the left camera's centre).
        f_number: the f-number N of the defocused shot.
        focal_length_mm: the lens's focal length f, mm.
    """

    focus_distance_m: float
    f_number: float
    focal_length_mm: float


@dataclass(frozen=True)
class RectifyConfig:
    """Options of :func:`rectify_triplet`.

    Attributes:
        translation_unit: unit of the calibration's T: ``m``, ``cm`` or ``mm``.
        alpha: OpenCV's free scaling: 0 keeps only valid pixels (no black border), 1 keeps
            every source pixel (black corners, marked invalid in ``valid.png``).
        bits: bits per channel of the PNGs written (8 or 16).
        overwrite: redo a folder that has ``meta.json`` (otherwise it is skipped).
        extrinsics: a second calibration file holding R and T (OpenCV's two-file layout).
        calibration_size_wh: the image size the calibration was made at, when its files do
            not say.
        scale_intrinsics: photos of another size than the calibration's scale its camera
            matrices to them (otherwise they are refused).
        lens: the defocused shot's lens; with it ``meta.json`` gets ``focus_disparity_px``
            and ``K`` (`optics_from_lens`).
    """

    translation_unit: str = "m"
    alpha: float = 0.0
    bits: int = 16
    overwrite: bool = False
    extrinsics: str | os.PathLike[str] | None = None
    calibration_size_wh: tuple[int, int] | None = None
    scale_intrinsics: bool = False
    lens: LensSettings | None = None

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
        matrices: OpenCV's R1, R2 (3, 3), P1, P2 (3, 4) and Q (4, 4), float64.
    """

    left: tuple[np.ndarray, np.ndarray]
    right: tuple[np.ndarray, np.ndarray]
    camera: RectifiedCamera
    matrices: dict[str, np.ndarray]


@dataclass(frozen=True)
class RectifyResult:
    """What :func:`rectify_triplet` did.

    Attributes:
        folder: the triplet folder.
        camera: the rectified left camera.
        skipped: the folder was already a finished triplet and was left alone.
    """

    folder: Path
    camera: RectifiedCamera
    skipped: bool = False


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
        r1, r2, p1, p2, q, _roi1, _roi2 = cv2.stereoRectify(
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
    camera = RectifiedCamera(
        focal_px, baseline_m, (float(p1[0, 2]), float(p1[1, 2])), np.asarray(r1, np.float64)
    )
    left = cv2.initUndistortRectifyMap(c.K1, c.D1, r1, p1, size_wh, cv2.CV_32FC1)
    right = cv2.initUndistortRectifyMap(c.K2, c.D2, r2, p2, size_wh, cv2.CV_32FC1)
    matrices = dict(zip(RECTIFICATION_MATRICES, (r1, r2, p1, p2, q)))
    return RectifyMaps(tuple(left), tuple(right), camera, matrices)


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Resample a float32 (H, W[, C]) image through ``maps`` (bilinear); pixels that map
    outside the photo are black (0), not replicated streaks a matcher would take for
    texture (see `valid_mask`)."""
    import cv2

    return cv2.remap(
        image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def valid_mask(maps: tuple[np.ndarray, np.ndarray], size_hw: tuple[int, int]) -> np.ndarray:
    """bool (H, W): pixels whose bilinear sample lies wholly inside the source photo."""
    ones = np.ones(size_hw, np.float32)
    return remap(ones, maps) >= 0.999


def optics_from_lens(lens: LensSettings, camera: RectifiedCamera) -> tuple[float, float]:
    """(d_f px, K) of the defocused shot from its lens and the rectified rig (thin lens).

    With the sensor at the image distance ``v`` of the focus plane ``S`` (which is what a
    calibration at that focus measures as the focal length in px, ``f_px = v / pitch``), a
    point at depth ``Z`` has disparity ``d = f_px·B/Z`` and a blur circle of diameter
    ``A·|v − v_Z|/v_Z = A·f·|S − Z|/(Z·(S − f))`` on the sensor (aperture ``A = f/N``).
    In px that is ``(A/B)·|d − d_f|`` exactly, with ``d_f = f_px·B/S``: the radius slope
    is ``K = f/(2·N·B)``, whatever the pixel pitch, and rectification's rescaling changes
    d and the blur alike.

    Raises:
        InputError: a focus distance not beyond the focal length.
    """
    from hdfd_cli.optics import aperture_k_from_lens

    focal_m = lens.focal_length_mm / 1000.0
    if not lens.focus_distance_m > focal_m:
        raise InputError(
            f"focus distance {lens.focus_distance_m:g} m must exceed the focal length "
            f"({lens.focal_length_mm:g} mm)"
        )
    k = aperture_k_from_lens(lens.focal_length_mm, lens.f_number, camera.baseline_m * 1000.0)
    focus_px = camera.focal_length_px * camera.baseline_m / lens.focus_distance_m
    return float(focus_px), float(k)


def rectify_triplet(
    calibration_path: str | os.PathLike[str],
    left: str | os.PathLike[str],
    right: str | os.PathLike[str],
    defocus: str | os.PathLike[str],
    out: str | os.PathLike[str],
    config: RectifyConfig = RectifyConfig(),
) -> RectifyResult:
    """Write a rectified triplet folder from a calibration and three photos.

    ``left`` and ``defocus`` are shot from camera 1's position (the defocused view differs
    only in aperture or focus) and are both warped by camera 1's map; ``right`` by camera
    2's. RAW photos are developed linear with one white balance (the left one's) and stored
    sRGB-encoded, like every triplet PNG. ``valid.png`` marks the pixels every view covers;
    ``meta.json`` (written last) records the rectified camera under ``"camera"`` and
    OpenCV's R1, R2, P1, P2, Q under ``"rectification"``. A folder that already has
    ``meta.json`` is skipped unless ``overwrite``.

    Raises:
        InputError: bad calibration or images (sizes differ from each other or from the
            calibration's, missing files).
        FormatError: undecodable image or calibration.
    """
    folder = Path(out)
    if (folder / "meta.json").is_file() and not config.overwrite:
        camera = camera_from_meta(io.read_json(folder / "meta.json"), str(folder / "meta.json"))
        if camera is not None:
            return RectifyResult(folder, camera, skipped=True)
        raise InputError(f"{folder}: has a meta.json without a rectified camera (--overwrite)")
    calibration = read_calibration(calibration_path, config.extrinsics)
    images = _read_photos({"left": left, "right": right, "defocus": defocus})
    h, w = images["left"].shape[:2]
    calibration, scaled = _at_photo_size(calibration, (w, h), config)
    maps = rectify_maps(calibration, (w, h), config)
    rectified = {
        "left": remap(images["left"], maps.left),
        "right": remap(images["right"], maps.right),
        "defocus": remap(images["defocus"], maps.left),
    }
    valid = valid_mask(maps.left, (h, w)) & valid_mask(maps.right, (h, w))
    meta = _meta(calibration, config, (left, right, defocus), maps, (h, w), scaled)
    meta["valid_pixels"] = round(float(valid.mean()), 6)
    if config.lens is not None:
        focus_px, k = optics_from_lens(config.lens, maps.camera)
        meta.update(focus_disparity_px=focus_px, K=k, lens=dataclasses.asdict(config.lens))
    folder.mkdir(parents=True, exist_ok=True)
    io.write_png(folder / VALID_NAME, np.where(valid, 255, 0).astype(np.uint8))
    io.write_triplet(folder, io.Triplet(meta=meta, **rectified), bits=config.bits)
    return RectifyResult(folder, maps.camera)


def _at_photo_size(
    calibration: StereoCalibration, size_wh: tuple[int, int], config: RectifyConfig
) -> tuple[StereoCalibration, list[float] | None]:
    """The calibration for photos of ``size_wh``: checked (`check_image_size`), or scaled
    to them under ``scale_intrinsics`` (then also the scale factors (sx, sy))."""
    if config.calibration_size_wh is not None:
        calibration = dataclasses.replace(calibration, size_wh=config.calibration_size_wh)
    made_at = calibration.size_wh
    if config.scale_intrinsics and made_at is not None and tuple(made_at) != tuple(size_wh):
        logger.info("scaling the camera matrices from %dx%d to %dx%d", *made_at, *size_wh)
        factors = [size_wh[0] / made_at[0], size_wh[1] / made_at[1]]
        return calibration.scaled_to(size_wh, made_at), factors
    if config.scale_intrinsics and made_at is None:
        raise InputError(
            f"{calibration.source}: --scale-intrinsics needs the calibration's image size "
            "(--calibration-size WxH; the file does not state it)"
        )
    check_image_size(calibration, size_wh)
    return calibration, None


def _meta(calibration, config, photos, maps: RectifyMaps, size_hw, scaled) -> dict[str, Any]:
    names = ("left", "right", "defocus")
    h, w = size_hw
    return {
        "source": "rectify",
        "hdfd_version": __version__,
        "calibration": calibration.source,
        "photos": {name: str(p) for name, p in zip(names, photos)},
        "camera": maps.camera.as_dict(),
        "rectification": {
            "alpha": config.alpha,
            "translation_unit": config.translation_unit,
            "size_hw": [h, w],
            "zero_disparity_at_infinity": True,
            "intrinsics_scaled": scaled,
            "valid_mask": VALID_NAME,
            **{name: np.asarray(m).tolist() for name, m in maps.matrices.items()},
        },
    }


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


def camera_from_meta(meta: dict[str, Any], source: str = "meta.json") -> RectifiedCamera | None:
    """The ``"camera"`` entry of a triplet's ``meta.json`` (None when absent or without a
    focal length and a baseline), with ``rectification.R1`` when recorded.

    Raises:
        InputError: a value that is there but unusable (not a positive finite number; a
            principal point that is not two finite numbers), naming ``source``.
    """
    entry = meta.get("camera") if isinstance(meta, dict) else None
    if not isinstance(entry, dict):
        return None
    focal, baseline = entry.get("focal_length_px"), entry.get("baseline_m")
    if focal is None or baseline is None:
        return None
    for name, value in (("focal_length_px", focal), ("baseline_m", baseline)):
        if not (_is_number(value) and math.isfinite(value) and value > 0):
            raise InputError(
                f"{source}: camera.{name} must be a positive finite number, got {value!r}"
            )
    pp = entry.get("principal_point_px")
    principal = None
    if pp is not None:
        if not (
            isinstance(pp, list)
            and len(pp) == 2
            and all(_is_number(v) and math.isfinite(v) for v in pp)
        ):
            raise InputError(
                f"{source}: camera.principal_point_px must be two finite numbers, got {pp!r}"
            )
        principal = (float(pp[0]), float(pp[1]))
    return RectifiedCamera(float(focal), float(baseline), principal, _recorded_r1(meta))


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _recorded_r1(meta: dict[str, Any]) -> np.ndarray | None:
    entry = meta.get("rectification")
    value = entry.get("R1") if isinstance(entry, dict) else None
    try:
        r1 = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        return None
    if r1.shape != (3, 3) or not np.isfinite(r1).all():
        return None
    return r1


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


POINT_FRAME_TEXT = {
    "rectified": "rectified left camera: x right (along the baseline), y down, z forward",
    "camera": "left camera as calibrated (rectified frame rotated by R1ᵀ): x right, y down, "
    "z forward",
}
"""What a sidecar says of ``points.ply``'s frame."""
POINT_FRAMES = tuple(POINT_FRAME_TEXT)
"""Frames of ``points.ply``: the rectified left camera's (the disparity's own, x along the
baseline) or the left camera's own, as calibrated (``X = R1ᵀ·X_rectified``)."""


def point_cloud(
    depth_m: np.ndarray, rgb_u8: np.ndarray, camera: RectifiedCamera, frame: str = "rectified"
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every finite depth pixel: float32 (N, 3) metres and uint8 (N, 3) colours.

    Pixel (x, y) with depth Z is ``((x − cx)·Z/f, (y − cy)·Z/f, Z)`` in the rectified left
    camera's frame (x right, y down, z forward); ``(cx, cy)`` defaults to the image centre.
    ``frame="camera"`` rotates the points into the left camera's own frame by the recorded
    R1 (a triplet without one is already in it: R1 = I).
    """
    if frame not in POINT_FRAMES:
        raise InputError(f"point frame must be one of {', '.join(POINT_FRAMES)}, got {frame!r}")
    h, w = depth_m.shape
    cx, cy = camera.principal_point_px or ((w - 1) / 2.0, (h - 1) / 2.0)
    ys, xs = np.nonzero(np.isfinite(depth_m))
    z = depth_m[ys, xs].astype(np.float64)
    f = camera.focal_length_px
    xyz = np.stack([(xs - cx) * z / f, (ys - cy) * z / f, z], axis=1)
    if frame == "camera" and camera.rectified_from_camera is not None:
        xyz = xyz @ camera.rectified_from_camera  # rows: (R1ᵀ·X)ᵀ = Xᵀ·R1
    return xyz.astype(np.float32), np.ascontiguousarray(rgb_u8[ys, xs], dtype=np.uint8)


def camera_for_depth(
    folder: Path,
    focal_length_px: float | None,
    baseline_m: float | None,
    meta: dict[str, Any] | None = None,
) -> RectifiedCamera:
    """The rectified camera ``infer --depth`` uses: the flags first, then ``meta.json``'s
    ``"camera"`` (with its principal point and R1 when recorded).

    Args:
        folder: the triplet folder (for messages, and to read ``meta.json`` when ``meta``
            is None).
        focal_length_px, baseline_m: from the flags (None: from ``meta.json``).
        meta: the triplet's parsed ``meta.json``, when already read.

    Raises:
        InputError: the focal length or the baseline is known from neither, or
            ``meta.json``'s camera is unusable.
    """
    if meta is None:
        meta_path = folder / "meta.json"
        meta = io.read_json(meta_path) if meta_path.is_file() else None
    recorded = camera_from_meta(meta, str(folder / "meta.json")) if meta else None
    focal = focal_length_px or (recorded.focal_length_px if recorded else None)
    baseline = baseline_m or (recorded.baseline_m if recorded else None)
    if focal is None or baseline is None:
        raise InputError(
            f"{folder}: depth needs the focal length (px) and the baseline (m): "
            "give --focal-length and --baseline, or rectify the photos with "
            "hdfd rectify (it records them in meta.json)"
        )
    principal = recorded.principal_point_px if recorded else None
    rotation = recorded.rectified_from_camera if recorded else None
    return RectifiedCamera(float(focal), float(baseline), principal, rotation)


def write_depth(
    folder: Path,
    names: tuple[str, str],
    disparity_px: np.ndarray,
    left_srgb: np.ndarray,
    camera: RectifiedCamera,
    point_frame: str = "rectified",
    keep: np.ndarray | None = None,
) -> list[Path]:
    """Write the depth map (float32 m, PFM) and the point cloud (one point per valid pixel,
    coloured by the left image, float32 (H, W, 3) sRGB in [0, 1]; in ``point_frame``) as
    ``folder/names[0]`` and ``folder/names[1]``.

    ``keep``: bool (H, W), the pixels the point cloud may hold (None: all); the depth map
    stays dense."""
    depth_m = depth_from_disparity(disparity_px, camera.focal_length_px, camera.baseline_m)
    colours = np.rint(np.clip(left_srgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    points_m = depth_m if keep is None else np.where(keep, depth_m, np.float32(np.nan))
    xyz, rgb = point_cloud(points_m, colours, camera, point_frame)
    return [io.write_pfm(folder / names[0], depth_m), io.write_ply(folder / names[1], xyz, rgb)]
