"""Per-pixel confidence of a disparity map, whatever method produced it (``infer --confidence``,
``--min-confidence``).

The confidence is computed from the triplet's stereo pair and the output disparity alone, so it
means the same for SGBM, the classical hybrid, a network or a guarded network. For a left-view
disparity ``d`` (float32 (H, W) px, NaN = invalid) and the sRGB-encoded views (luma ``L``, ``R``
in [0, 1]), per pixel ``(x, y)``::

    confidence = V · T · max(Z, S)            float32 (H, W) in [0, 1]

* **V, visibility** (0 or 1), the single-map form of a left-right check: 0 where ``d`` is not
  finite (rectify's black border, ``valid.png``), where ``x − d`` falls outside the right image
  ``[0, W − 1]``, and where the pixel is *occluded in the right view*: another left pixel of
  the same row with a clearly larger disparity (``> d +`` :data:`OCCLUSION_MARGIN_PX`) lands
  on the same right-image location (its ``x' − d'`` rounded down or up equals ``x − d``
  rounded, i.e. within 1 px). That is a z-buffer over the right view's columns: the nearer
  surface wins, the farther one is hidden, whichever disparity says so. (A surface whose
  disparity grows by more than 0.5 px per px along the baseline, seen at a grazing angle and
  squeezed to under half its width in the right view, can be called occluded too.)
* **T, texture** in [0, 1): ``σ² / (σ² + σₙ²)`` with ``σ²`` the windowed
  (:data:`WINDOW_PX` × :data:`WINDOW_PX`) variance of ``L`` and ``σₙ`` =
  :data:`TEXTURE_NOISE` (encoded units, 2.5 grey levels of 255): a flat region, where every
  disparity matches as well as any other, is not called confident (T = 0.5 at a local standard
  deviation of 2.5 grey levels, 0.9 at 7.5).
* **Z, photometric support** in [0, 1]: the windowed ZNCC of ``L`` and ``R`` sampled at
  ``x − d`` (bilinear; ``methods.guard.stereo_costs``, the stereo guard's evidence), clipped to
  [0, 1].
* **S, SGBM support** (0 or 1): 1 where OpenCV SGBM, run on the pair with the baseline's
  parameters (``methods.guard.sgbm_candidates``: its left-right check, uniqueness ratio and
  speckle filter mark a match valid), is valid and agrees with ``d`` within
  :data:`SGBM_AGREEMENT_PX`. An independent matcher that survived its own left-right check and
  lands on the same disparity is strong support even where the window correlation is weak (a
  window straddling a depth edge, noise, exposure differences): ``max`` lets it stand in for
  ``Z``. It never raises a pixel above its texture weight or its visibility. SGBM searches
  ``guard.sgbm_range_px`` of the output (its 99th percentile + 20 % + 8 px, at most the width).

``min_confidence`` C filters ``points.ply`` only: a pixel becomes a point when its depth is
finite and its confidence is ``>= C`` (``depth.pfm`` stays dense). C = 0 keeps every point.

The combination ``max(Z, S)`` was chosen on the synthetic occlusion scene of
``tests/test_confidence.py`` against ``Z·(½ + ½·S)`` and ``Z`` alone (numbers in the CHANGELOG).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io

CONFIDENCE_FILE = "confidence.pfm"
"""The confidence map's file in a triplet's output folder (float32 [0, 1], left view)."""
WINDOW_PX = 7
TEXTURE_NOISE = 0.01
OCCLUSION_MARGIN_PX = 1.0
SGBM_AGREEMENT_PX = 1.0


def visibility(disparity_px: np.ndarray) -> np.ndarray:
    """V of the module doc: bool (H, W), True where ``d`` is finite, ``x − d`` lies in the right
    image and no clearly nearer left pixel of the row lands within 1 px of it there.

    Args:
        disparity_px: float (H, W) px, left view, NaN = invalid.
    """
    d = np.asarray(disparity_px, np.float64)
    h, w = d.shape
    finite = np.isfinite(d)
    target = np.arange(w)[None, :] - np.where(finite, d, 0.0)  # right-image column, px
    inside = finite & (target >= 0.0) & (target <= w - 1)
    # z-buffer: every inside pixel claims the two right columns around its target
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))[inside]
    depth_buffer = np.full((h, w), -np.inf)
    for column in (np.floor(target[inside]), np.ceil(target[inside])):
        np.maximum.at(depth_buffer, (rows, column.astype(np.int64)), d[inside])
    nearest = np.rint(np.clip(target, 0, w - 1)).astype(np.int64)
    front = depth_buffer[np.arange(h)[:, None], nearest]
    return inside & ~(front > d + OCCLUSION_MARGIN_PX)


def texture_weight(left: np.ndarray) -> np.ndarray:
    """T of the module doc: float32 (H, W) in [0, 1) from the left view (H, W, 3) in [0, 1]."""
    import cv2

    from hdfd_cli.methods.guard import luma

    grey = luma(left)
    size = (WINDOW_PX, WINDOW_PX)
    mean = cv2.boxFilter(grey, -1, size, borderType=cv2.BORDER_REPLICATE)
    square = cv2.boxFilter(grey * grey, -1, size, borderType=cv2.BORDER_REPLICATE)
    variance = np.maximum(square - mean * mean, 0.0)
    return (variance / (variance + TEXTURE_NOISE**2)).astype(np.float32)


def photometric_support(
    left: np.ndarray, right: np.ndarray, disparity_px: np.ndarray
) -> np.ndarray:
    """Z of the module doc: float32 (H, W) in [0, 1], windowed ZNCC of the left view and the
    right view warped by ``disparity_px`` (NaN read as 0; such pixels have V = 0)."""
    from hdfd_cli.methods.guard import stereo_costs

    cost = stereo_costs(left, right, [np.nan_to_num(disparity_px).astype(np.float32)])[0]
    return np.clip(1.0 - cost, 0.0, 1.0).astype(np.float32)


def sgbm_support(left: np.ndarray, right: np.ndarray, disparity_px: np.ndarray) -> np.ndarray:
    """S of the module doc: bool (H, W), SGBM valid and within :data:`SGBM_AGREEMENT_PX` of
    ``disparity_px``."""
    from hdfd_cli.methods.guard import sgbm_candidates, sgbm_range_px

    finite = np.isfinite(disparity_px)
    if not finite.any():
        return np.zeros(disparity_px.shape, bool)
    range_px = sgbm_range_px(disparity_px[finite], float(disparity_px.shape[1]))
    sgbm_px, _, valid = sgbm_candidates(left, right, range_px)
    with np.errstate(invalid="ignore"):
        return valid & (np.abs(sgbm_px - disparity_px) <= SGBM_AGREEMENT_PX)


def confidence_map(left: np.ndarray, right: np.ndarray, disparity_px: np.ndarray) -> np.ndarray:
    """``V · T · max(Z, S)`` (module doc): float32 (H, W) in [0, 1], left view.

    Args:
        left, right: float32 (H, W, 3) sRGB-encoded views in [0, 1], rectified.
        disparity_px: float32 (H, W) left-view disparity, px, NaN = invalid.
    """
    visible = visibility(disparity_px)
    support = np.maximum(
        photometric_support(left, right, disparity_px),
        sgbm_support(left, right, disparity_px).astype(np.float32),
    )
    return np.where(visible, texture_weight(left) * support, 0.0).astype(np.float32)


def kept_points(confidence: np.ndarray | None, min_confidence: float | None) -> np.ndarray | None:
    """bool (H, W): the pixels ``points.ply`` keeps (``confidence >= min_confidence``); None
    (keep every finite-depth pixel) without a confidence map or with a threshold of 0."""
    if confidence is None or not min_confidence:
        return None
    return confidence >= np.float32(min_confidence)


def check_stereo_present(folder: Path) -> None:
    """Fail before any work when a triplet lacks the right (or left) image the confidence
    needs.

    Raises:
        InputError: naming the triplet and the missing image.
    """
    from hdfd_cli.errors import InputError

    for name in ("left", "right"):
        if io.find_image(folder, name) is None:
            raise InputError(f"{folder}: missing {name} image, which the confidence needs")


def stereo_pair(loaded: Any) -> tuple[np.ndarray, np.ndarray]:
    """A ``triplets.Triplet``'s left and right views, reading both (one white balance) when the
    method did not read the right one (``dfd``).

    Raises:
        InputError: the triplet has no right image.
    """
    images = loaded.images
    if images.get("left") is not None and images.get("right") is not None:
        return images["left"], images["right"]
    from hdfd_cli.triplets import load_triplet

    pair = load_triplet(loaded.path, ("left", "right")).images
    return pair["left"], pair["right"]


def write_depth_outputs(
    folder: Path,
    loaded: Any,
    disparity_px: np.ndarray,
    min_confidence: float | None,
    point_frame: str,
    names: tuple[str, str] = ("depth.pfm", "points.ply"),
) -> list[Path]:
    """``confidence.pfm`` (when ``min_confidence`` is not None), then with a camera
    ``depth.pfm`` and ``points.ply`` (its points filtered by the confidence), in that order.

    Args:
        folder: the triplet's output folder.
        loaded: the ``triplets.Triplet`` (its left view colours the points).
        disparity_px: float32 (H, W) px, NaN = invalid.
        min_confidence: None: no confidence (the points of every finite depth); else the
            threshold in [0, 1] of :func:`kept_points`.
        point_frame: ``steps.rectify.POINT_FRAMES``.
        names: the depth map's and the point cloud's file names.
    """
    from hdfd_cli.steps import rectify

    written, confidence = [], None
    if min_confidence is not None:
        confidence = confidence_map(*stereo_pair(loaded), disparity_px)
        written.append(io.write_pfm(folder / CONFIDENCE_FILE, confidence))
    if loaded.camera is not None:
        keep = kept_points(confidence, min_confidence)
        written += rectify.write_depth(
            folder, names, disparity_px, loaded.images["left"], loaded.camera, point_frame, keep
        )
    return written


def sidecar_entries(folder: Path, min_confidence: float | None, camera: Any) -> dict[str, Any]:
    """The sidecar's ``outputs.confidence_pfm`` entry, and with a ``camera`` (depth written)
    the threshold and the number of points ``points.ply`` holds (read back from its header)
    for ``points_ply``; {} without a confidence."""
    if min_confidence is None:
        return {}
    entries: dict[str, Any] = {
        "confidence_pfm": {
            "file": CONFIDENCE_FILE,
            "range": [0.0, 1.0],
            "view": "left",
            "definition": "visibility × texture × max(ZNCC, SGBM agreement), hdfd_cli.steps."
            "confidence",
        }
    }
    if camera is not None:
        entries["points_ply"] = {
            "min_confidence": float(min_confidence),
            "points": ply_vertex_count(folder / "points.ply"),
        }
    return entries


def ply_vertex_count(path: Path) -> int:
    """The ``element vertex N`` of a PLY header (hdfd's own files).

    Raises:
        FormatError: no vertex count in the first 4 KiB.
    """
    from hdfd_cli.errors import FormatError

    with open(path, "rb") as file:
        head = file.read(4096).split(b"end_header", 1)[0]
    for line in head.splitlines():
        if line.startswith(b"element vertex "):
            return int(line.split()[2])
    raise FormatError(f"{path}: no vertex count in the PLY header")


def threshold_of(sidecar: dict[str, Any] | None) -> float:
    """The ``min_confidence`` a parsed sidecar's ``points.ply`` was filtered with (0.0: not
    filtered, no point cloud, a sidecar from before the option, or none)."""
    try:
        return float(sidecar["outputs"]["points_ply"].get("min_confidence", 0.0))
    except (KeyError, TypeError, AttributeError, ValueError):
        return 0.0
