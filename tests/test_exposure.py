"""Exposure matching recovers a known gain and vignetting-like field from a blurred capture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hdfd_cli.errors import InputError
from hdfd_cli.exposure import ExposureConfig, match_exposure


def _scene(h=180, w=320, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.resize(
        rng.random((h // 8, w // 8, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST
    )
    return (0.1 + 0.7 * base).astype(np.float32)


def _field(h, w, strength):
    y, x = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
    return (1.0 - strength * (x**2 + y**2) / 2).astype(np.float32)


def test_recovers_gain_and_border_falloff():
    reference = _scene()
    blurred = cv2.GaussianBlur(reference, (0, 0), 4.0)
    gain = np.array([0.6, 0.65, 0.55], np.float32)
    field = _field(*reference.shape[:2], strength=0.35)
    defocus = blurred * gain * field[:, :, None]
    corrected, fit = match_exposure(defocus, reference)
    before = np.abs(defocus - blurred).mean()
    after = np.abs(corrected - blurred)
    assert after.mean() < 0.01 * blurred.mean() and after.mean() < before / 20
    # the corners (worst mismatch) are fixed too
    assert after[:20, :20].mean() < 0.02 * blurred[:20, :20].mean()
    ratio = np.array(fit.gain) / gain
    assert np.allclose(ratio / ratio.mean(), 1.0, atol=0.01)  # colour balance recovered
    assert fit.field_max / fit.field_min > 1.2


def test_robust_to_a_changed_region_and_gain_only_mode():
    reference = _scene(seed=3)
    defocus = cv2.GaussianBlur(reference, (0, 0), 3.0) * 0.5
    defocus[40:70, 100:140] = 0.9  # something moved between the shots
    corrected, fit = match_exposure(defocus, reference, ExposureConfig(degree=0))
    assert fit.coefficients == pytest.approx((0.0,), abs=1e-9)
    assert np.allclose(fit.gain, 0.5, rtol=0.02)
    untouched = np.ones(reference.shape[:2], bool)
    untouched[30:80, 90:150] = False
    want = cv2.GaussianBlur(reference, (0, 0), 3.0)
    assert np.abs(corrected - want)[untouched].mean() < 0.01


def test_errors_are_clear():
    reference = _scene(h=40, w=60)
    with pytest.raises(InputError, match="differ in size"):
        match_exposure(reference[:30], reference)
    black = np.zeros_like(reference)
    with pytest.raises(InputError, match="usable cells"):
        match_exposure(reference, black)
