"""What a real camera does that the renderer does not: training augmentation of a patch.

A rendered triplet is perfectly consistent: the defocused image is exactly the all-focus left
blurred by ``K·|d − d_f|``, at the same exposure, on the same pixel grid, and the optics are
exact. Real captures are not, and a network trained only on consistent triplets believes
whatever it is given (issue 20). Each effect below is drawn independently per patch with
probability ``rate`` (the blur-absent case with ``rate / 4``), always supervised with the true
disparity, so the network learns to weigh the blur evidence by how well it fits:

* **optics stated wrong**: ``K`` × U(1 − k_error, 1 + k_error), ``d_f`` + U(±focus_error_px);
* **exposure mismatch**: the defocused image ``gain · x^gamma`` in its sRGB encoding, gain
  U(1 ± gain_error), gamma U(1 ± gamma_error);
* **misregistration**: the defocused image shifted by a sub-pixel (dx, dy), |·| ≤ shift_px
  (bilinear, reflected borders);
* **blur absent**: the "defocused" image is the all-focus left itself, optics still stated.

Draws come from ``numpy.random.default_rng((seed, epoch, index, 2))``: the same seed gives
the same patches whatever the worker count, and a resumed run sees what an uninterrupted one
would.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class CameraEffects:
    """Probabilities and sizes of the effects (see the module docstring).

    Attributes:
        rate: probability of each effect per patch (blur absent: rate / 4); 0 disables all.
        k_error: relative error of the stated K (0.3: ×0.7 … ×1.3).
        focus_error_px: error of the stated focus disparity, px of the patch.
        gain_error, gamma_error: exposure mismatch of the defocused image.
        shift_px: largest misregistration of the defocused image per axis, px.
    """

    rate: float = 0.0
    k_error: float = 0.3
    focus_error_px: float = 3.0
    gain_error: float = 0.15
    gamma_error: float = 0.1
    shift_px: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"camera effects rate must be in [0, 1], got {self.rate}")


def apply_camera_effects(
    sample: dict[str, np.ndarray], effects: CameraEffects, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """A patch with the drawn effects applied; the input is not modified.

    Args:
        sample: ``defocus``, ``left`` (3, h, w) float32 sRGB [0, 1]; ``optics`` (2,) float32
            (d_f px, K), NaN when unknown; other entries are passed through.
        effects: what to draw.
        rng: the patch's generator.

    Returns:
        The same keys; only ``defocus`` and ``optics`` can change.
    """
    if effects.rate <= 0.0 or "defocus" not in sample:
        return sample
    draws = rng.random(4)
    out = dict(sample)
    defocus = sample["defocus"]
    if draws[0] < effects.rate / 4.0 and "left" in sample:
        defocus = sample["left"].copy()
    else:
        if draws[1] < effects.rate:
            defocus = _exposure_mismatch(defocus, effects, rng)
        if draws[2] < effects.rate:
            defocus = _misregistered(defocus, effects, rng)
    out["defocus"] = np.ascontiguousarray(defocus, dtype=np.float32)
    optics = sample.get("optics")
    if optics is not None and draws[3] < effects.rate and np.isfinite(optics).all():
        out["optics"] = _wrong_optics(optics, effects, rng)
    return out


def _exposure_mismatch(
    image: np.ndarray, effects: CameraEffects, rng: np.random.Generator
) -> np.ndarray:
    """``gain · x^gamma`` clipped to [0, 1]: (3, h, w) float32."""
    gain = rng.uniform(1.0 - effects.gain_error, 1.0 + effects.gain_error)
    gamma = rng.uniform(1.0 - effects.gamma_error, 1.0 + effects.gamma_error)
    return np.clip(gain * np.power(np.clip(image, 0.0, 1.0), gamma), 0.0, 1.0)


def _misregistered(
    image: np.ndarray, effects: CameraEffects, rng: np.random.Generator
) -> np.ndarray:
    """The image moved by a sub-pixel (dx, dy), bilinear, reflected borders: (3, h, w)."""
    dx, dy = rng.uniform(-effects.shift_px, effects.shift_px, 2)
    matrix = np.float32([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    hwc = np.ascontiguousarray(image.transpose(1, 2, 0))
    moved = cv2.warpAffine(
        hwc,
        matrix,
        (hwc.shape[1], hwc.shape[0]),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    return moved.reshape(hwc.shape).transpose(2, 0, 1)


def _wrong_optics(
    optics: np.ndarray, effects: CameraEffects, rng: np.random.Generator
) -> np.ndarray:
    """(d_f + e px, K · (1 + e')) as float32 (2,)."""
    focus_px = optics[0] + rng.uniform(-effects.focus_error_px, effects.focus_error_px)
    k = optics[1] * rng.uniform(1.0 - effects.k_error, 1.0 + effects.k_error)
    return np.float32([max(float(focus_px), 0.0), float(k)])
