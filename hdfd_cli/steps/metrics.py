"""Disparity error metrics of the paper's Table 1: >1 px, >3 px, >5 px (%) and MAE (px).

Pure numpy functions, no I/O. The rules, stated once (they are also written into every
evaluation report by :func:`policy`):

* **Mask.** A ground-truth pixel is scored when it is finite (NaN and ±inf mean "no ground
  truth") and, when a cap is given, strictly below ``max_disparity_px`` (the PSMNet/GwcNet
  convention ``gt < maxdisp``). Negative ground truth never occurs (``io.read_triplet``
  refuses it).
* **Missing estimates.** A non-finite estimate (NaN/inf) at a scored pixel is scored as an
  estimate of 0 px — the error is the true disparity — so a method cannot improve its numbers
  by leaving holes. The SGBM baseline fills its holes before scoring anyway.
* **bad-N.** Percentage of scored pixels with ``|d̂ − d| > N`` px (strict ``>``), N = 1, 3, 5.
* **MAE.** Mean of ``|d̂ − d|`` over scored pixels, in px.
* **Averaging over a test set.** ``"image"`` (the default, and the paper-style choice: the
  paper reports the error "of disparity map", and PSMNet/GwcNet average per-image numbers):
  each image's metrics are computed over its own scored pixels, then averaged over images
  with equal weight; images without any scored pixel are left out and counted.
  ``"pixel"`` pools every scored pixel of the set (RAFT-Stereo's bad-N). Both are always
  computed; reports say which one the table shows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hdfd_cli.choices import AVERAGING_MODES as AVERAGING_MODES

BAD_THRESHOLDS_PX = (1.0, 3.0, 5.0)
"""The error thresholds of the paper's Table 1, px."""


@dataclass(frozen=True)
class ImageErrors:
    """Error sums of one disparity map over its scored pixels.

    Attributes:
        valid_pixels: number of scored pixels.
        bad_pixels: per threshold of ``BAD_THRESHOLDS_PX``, scored pixels with error > N px.
        abs_error_sum_px: sum of |d̂ − d| over scored pixels, px (float64).
    """

    valid_pixels: int
    bad_pixels: tuple[int, ...]
    abs_error_sum_px: float

    @property
    def bad_percent(self) -> tuple[float, ...]:
        """bad-N as percentages of the scored pixels (NaN when there is none)."""
        if self.valid_pixels == 0:
            return tuple(float("nan") for _ in self.bad_pixels)
        return tuple(100.0 * b / self.valid_pixels for b in self.bad_pixels)

    @property
    def mae_px(self) -> float:
        """Mean absolute error over the scored pixels, px (NaN when there is none)."""
        if self.valid_pixels == 0:
            return float("nan")
        return self.abs_error_sum_px / self.valid_pixels


@dataclass(frozen=True)
class Summary:
    """Metrics of one method over a test set.

    Attributes:
        bad_percent: bad-N (%) per threshold of ``BAD_THRESHOLDS_PX``.
        mae_px: mean absolute error, px.
        images: images that contributed (had at least one scored pixel).
        images_without_ground_truth: images left out because nothing was scored.
        valid_pixels: scored pixels over the set.
        averaging: ``"image"`` or ``"pixel"``.
    """

    bad_percent: tuple[float, ...]
    mae_px: float
    images: int
    images_without_ground_truth: int
    valid_pixels: int
    averaging: str


def evaluation_mask(
    ground_truth_px: np.ndarray, max_disparity_px: float | None = None
) -> np.ndarray:
    """Pixels to score: finite ground truth, strictly below the cap when one is given.

    Args:
        ground_truth_px: (H, W) disparity, px; NaN/inf = unknown.
        max_disparity_px: optional cap; pixels with ``gt >= cap`` are not scored.

    Returns:
        (H, W) bool.
    """
    gt = np.asarray(ground_truth_px)
    mask = np.isfinite(gt)
    if max_disparity_px is not None:
        with np.errstate(invalid="ignore"):
            mask &= gt < max_disparity_px
    return mask


def absolute_error_px(estimate_px: np.ndarray, ground_truth_px: np.ndarray) -> np.ndarray:
    """|d̂ − d| in float64, px; a non-finite estimate is scored as 0 px.

    Args:
        estimate_px: (H, W) estimated disparity, px.
        ground_truth_px: (H, W) true disparity, px.

    Raises:
        ValueError: the shapes differ.
    """
    est = np.asarray(estimate_px, dtype=np.float64)
    gt = np.asarray(ground_truth_px, dtype=np.float64)
    if est.shape != gt.shape:
        raise ValueError(f"estimate {est.shape} and ground truth {gt.shape} differ in shape")
    est = np.where(np.isfinite(est), est, 0.0)
    with np.errstate(invalid="ignore"):
        return np.abs(est - gt)


def image_errors(
    estimate_px: np.ndarray,
    ground_truth_px: np.ndarray,
    max_disparity_px: float | None = None,
    thresholds_px: Sequence[float] = BAD_THRESHOLDS_PX,
) -> ImageErrors:
    """Score one (H, W) disparity map against its ground truth (rules in the module doc)."""
    mask = evaluation_mask(ground_truth_px, max_disparity_px)
    errors = absolute_error_px(estimate_px, ground_truth_px)[mask]
    return ImageErrors(
        valid_pixels=int(errors.size),
        bad_pixels=tuple(int(np.count_nonzero(errors > t)) for t in thresholds_px),
        abs_error_sum_px=float(errors.sum(dtype=np.float64)),
    )


def summarize(per_image: Sequence[ImageErrors], averaging: str = "image") -> Summary:
    """Aggregate per-image errors over a test set.

    Args:
        per_image: the result of :func:`image_errors` for each image.
        averaging: ``"image"`` (mean of per-image metrics) or ``"pixel"`` (pooled pixels).

    Returns:
        A :class:`Summary`; its numbers are NaN when no image had a scored pixel.
    """
    if averaging not in AVERAGING_MODES:
        raise ValueError(f"averaging must be one of {AVERAGING_MODES}, got {averaging!r}")
    scored = [e for e in per_image if e.valid_pixels > 0]
    n_thresholds = len(per_image[0].bad_pixels) if per_image else len(BAD_THRESHOLDS_PX)
    valid = sum(e.valid_pixels for e in scored)
    if not scored:
        bad = tuple(float("nan") for _ in range(n_thresholds))
        mae = float("nan")
    elif averaging == "image":
        bad = tuple(float(np.mean([e.bad_percent[i] for e in scored])) for i in range(n_thresholds))
        mae = float(np.mean([e.mae_px for e in scored]))
    else:
        bad = tuple(
            100.0 * sum(e.bad_pixels[i] for e in scored) / valid for i in range(n_thresholds)
        )
        mae = sum(e.abs_error_sum_px for e in scored) / valid
    return Summary(
        bad_percent=bad,
        mae_px=mae,
        images=len(scored),
        images_without_ground_truth=len(per_image) - len(scored),
        valid_pixels=valid,
        averaging=averaging,
    )


def policy(max_disparity_px: float | None, averaging: str) -> dict[str, str | float | None]:
    """The scoring rules as a JSON-ready dict, for reports."""
    cap = "" if max_disparity_px is None else f" and gt < {max_disparity_px:g} px"
    return {
        "mask": f"ground truth finite (NaN/inf = unknown){cap}",
        "max_disparity_px": max_disparity_px,
        "bad_pixel": "percent of scored pixels with |estimate - gt| > N px (strict)",
        "mae": "mean |estimate - gt| over scored pixels, px",
        "missing_estimate": "non-finite estimates are scored as 0 px",
        "averaging": (
            "per image, then mean over images (equal weight)"
            if averaging == "image"
            else "pooled over all scored pixels of the set"
        ),
    }
