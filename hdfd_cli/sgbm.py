"""OpenCV's StereoSGBM set up in one place: the baseline's colour matcher, the hybrid's hint
(both `run_sgbm`), and the light-field view matcher (`create_matcher` with its own settings).

The parameters follow OpenCV's documented guidance: ``P1 = 8·channels·block²``,
``P2 = 32·channels·block²``; the rest are arguments (see ``hdfd_cli.methods.baselines`` for what
the baseline uses and why).
"""

from __future__ import annotations

import math

import numpy as np


def create_matcher(
    num_disparities: int,
    block_size: int = 5,
    *,
    channels: int = 3,
    min_disparity: int = 0,
    uniqueness_ratio: int = 10,
    disp12_max_diff: int = 1,
    pre_filter_cap: int = 63,
    speckle_window: int = 100,
    speckle_range: int = 2,
    three_way: bool = True,
):
    """A ``cv2.StereoSGBM`` with the smoothness penalties scaled to the block and channels.

    The defaults are the baseline's (``SGBM_3WAY``); OpenCV's own default of a parameter is
    0 (none) for ``disp12_max_diff``, ``pre_filter_cap``, ``speckle_window`` and
    ``speckle_range``.
    """
    import cv2

    return cv2.StereoSGBM_create(
        minDisparity=min_disparity,
        numDisparities=num_disparities,
        blockSize=block_size,
        P1=8 * channels * block_size**2,
        P2=32 * channels * block_size**2,
        disp12MaxDiff=disp12_max_diff,
        preFilterCap=pre_filter_cap,
        uniquenessRatio=uniqueness_ratio,
        speckleWindowSize=speckle_window,
        speckleRange=speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY if three_way else cv2.STEREO_SGBM_MODE_SGBM,
    )


def sgbm_num_disparities(max_disparity_px: float) -> int:
    """SGBM's search width for a range: the smallest multiple of 16 strictly above
    ``max_disparity_px`` (at least 16)."""
    return max(16, 16 * (math.floor(max_disparity_px / 16.0) + 1))


def to_uint8(rgb01: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] (clipped) -> uint8, rounded to nearest."""
    return np.rint(np.clip(rgb01, 0.0, 1.0) * 255.0).astype(np.uint8)


def run_sgbm(left: np.ndarray, right: np.ndarray, num_disp: int, block: int = 5) -> np.ndarray:
    """Raw SGBM output of uint8 (H, W, 3) views: int16 ×16 fixed point, negative where
    invalid, (H, W). ``num_disp`` is a multiple of 16; the parameters are `create_matcher`'s
    defaults (the baseline's)."""
    matcher = create_matcher(num_disp, block)
    pad = ((0, 0), (num_disp, 0), (0, 0))
    raw = matcher.compute(np.pad(left, pad, mode="edge"), np.pad(right, pad, mode="edge"))
    return raw[:, num_disp:]


def fill_holes_background(disparity_px: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels row by row with the smaller nearest valid neighbour (left/right).

    Args:
        disparity_px: float32 (H, W), px; values at invalid pixels are ignored.
        valid: bool (H, W).

    Returns:
        float32 (H, W) with every pixel finite (rules in the module doc).
    """
    h, w = disparity_px.shape
    if not valid.any():
        return np.zeros((h, w), np.float32)
    cols = np.arange(w)
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    inf = np.float32(np.inf)
    from_left = np.where(left_idx >= 0, disparity_px[rows, np.clip(left_idx, 0, w - 1)], inf)
    from_right = np.where(right_idx < w, disparity_px[rows, np.clip(right_idx, 0, w - 1)], inf)
    filled = np.where(valid, disparity_px, np.minimum(from_left, from_right))
    background = np.float32(disparity_px[valid].min())
    filled[~np.isfinite(filled)] = background
    return filled.astype(np.float32)


def scene_range_px(left: np.ndarray, right: np.ndarray, range_px: float) -> float | None:
    """The largest disparity of a scene as SGBM sees it at half resolution: the 99.5th
    percentile of its valid (left-right consistent, unique) matches within ``range_px``, px
    of the input; None with fewer than 1 % valid pixels.

    Args:
        left, right: float32 (H, W, 3) sRGB in [0, 1].
        range_px: the largest disparity searched, px.

    (False matches of periodic texture reach the top of the range and so keep it: this
    estimate only ever narrows a range for scenes SGBM sees clearly.)"""
    import cv2

    half = [
        cv2.resize(to_uint8(x), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        for x in (left, right)
    ]
    raw = run_sgbm(half[0], half[1], sgbm_num_disparities(range_px / 2.0))
    valid = raw[raw >= 0]
    if valid.size < 0.01 * raw.size:
        return None
    return float(np.quantile(valid, 0.995)) / 16.0 * 2.0
