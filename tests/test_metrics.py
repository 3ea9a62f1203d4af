"""Metrics against an independent pixel-by-pixel computation (pure Python floats)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hdfd_cli.steps import metrics


def _generated_case(seed: int, h: int = 13, w: int = 17):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.0, 120.0, (h, w)).astype(np.float32)
    est = (gt + rng.normal(0.0, 4.0, (h, w))).astype(np.float32)
    gt[rng.random((h, w)) < 0.1] = np.nan
    gt[rng.random((h, w)) < 0.05] = np.inf
    est[rng.random((h, w)) < 0.05] = np.nan
    est[0, 0] = np.inf
    # values exactly on a threshold: error == 3 px must not count as > 3
    gt[1, 1], est[1, 1] = 10.0, 13.0
    return est, gt


def _reference(est, gt, cap):
    """Loop over pixels with Python floats: (valid, bad counts, abs error sum)."""
    valid, bad, total = 0, [0, 0, 0], 0.0
    for e, g in zip(est.ravel().tolist(), gt.ravel().tolist()):
        if not math.isfinite(g) or (cap is not None and not g < cap):
            continue
        e = e if math.isfinite(e) else 0.0
        err = abs(e - g)
        valid += 1
        total += err
        for i, t in enumerate((1.0, 3.0, 5.0)):
            bad[i] += err > t
    return valid, bad, total


@pytest.mark.parametrize("cap", [None, 96.0])
def test_image_errors_match_reference(cap):
    est, gt = _generated_case(1)
    got = metrics.image_errors(est, gt, max_disparity_px=cap)
    valid, bad, total = _reference(est, gt, cap)
    assert got.valid_pixels == valid
    assert list(got.bad_pixels) == bad
    assert got.mae_px == pytest.approx(total / valid, abs=1e-6)
    for pct, b in zip(got.bad_percent, bad):
        assert pct == pytest.approx(100.0 * b / valid, abs=1e-6)


def test_summary_per_image_and_pooled_match_reference():
    cases = [_generated_case(s, h=5 + s, w=9 + 2 * s) for s in range(4)]
    gt_empty = np.full((4, 4), np.nan, np.float32)
    cases.append((np.zeros((4, 4), np.float32), gt_empty))  # no ground truth at all
    per_image = [metrics.image_errors(e, g, max_disparity_px=100.0) for e, g in cases]
    refs = [_reference(e, g, 100.0) for e, g in cases[:-1]]

    image = metrics.summarize(per_image, "image")
    assert image.images == 4 and image.images_without_ground_truth == 1
    assert image.mae_px == pytest.approx(sum(t / v for v, _, t in refs) / 4, abs=1e-6)
    for i in range(3):
        want = sum(100.0 * b[i] / v for v, b, _ in refs) / 4
        assert image.bad_percent[i] == pytest.approx(want, abs=1e-6)

    pixel = metrics.summarize(per_image, "pixel")
    n = sum(v for v, _, _ in refs)
    assert pixel.valid_pixels == n
    assert pixel.mae_px == pytest.approx(sum(t for _, _, t in refs) / n, abs=1e-6)
    for i in range(3):
        assert pixel.bad_percent[i] == pytest.approx(
            100.0 * sum(b[i] for _, b, _ in refs) / n, abs=1e-6
        )
    # the two averaging modes really differ on images of different sizes
    assert abs(image.mae_px - pixel.mae_px) > 1e-4


def test_perfect_estimate_and_cap_and_missing_estimates():
    gt = np.array([[2.0, 4.0], [np.nan, 200.0]], np.float32)
    assert metrics.image_errors(gt, gt).mae_px == 0.0
    capped = metrics.image_errors(gt, gt, max_disparity_px=192.0)
    assert capped.valid_pixels == 2
    holes = np.full_like(gt, np.nan)
    scored_as_zero = metrics.image_errors(holes, gt, max_disparity_px=192.0)
    assert scored_as_zero.mae_px == pytest.approx(3.0)
    assert scored_as_zero.bad_pixels == (2, 1, 0)


def test_bad_inputs():
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.image_errors(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="averaging"):
        metrics.summarize([], "median")
    empty = metrics.summarize([], "image")
    assert math.isnan(empty.mae_px) and empty.images == 0


def test_policy_states_the_rules():
    p = metrics.policy(192.0, "image")
    assert "192" in p["mask"] and "per image" in p["averaging"]
    assert "pooled" in metrics.policy(None, "pixel")["averaging"]
