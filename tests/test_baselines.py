"""SGBM baseline: recovers a known disparity, fills holes by the documented rule."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hdfd_cli.errors import InputError
from hdfd_cli.methods import baselines
from hdfd_cli.steps import metrics


def _two_plane_pair(h=64, w=160, seed=0):
    """Left/right views of two fronto-parallel planes: top rows d = 6 px, bottom rows d = 21 px."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.random((h, w + 64, 3)).astype(np.float32), (0, 0), 1.0)
    disparity = np.where(np.arange(h)[:, None] < h // 2, 6.0, 21.0) * np.ones((1, w))
    cols = np.arange(w)[None, :]
    right = texture[:, 64 : 64 + w]
    left = texture[np.arange(h)[:, None], (64 + cols - disparity).astype(int)]
    return left.astype(np.float32), right.astype(np.float32), disparity.astype(np.float32)


def test_sgbm_recovers_planes_and_is_dense():
    left, right, gt = _two_plane_pair()
    method = baselines.build_baseline("sgbm", max_disparity_px=float(gt.max()))
    assert method.num_disparities == 32 and method.inputs == ("left", "right")
    est = method.predict({"left": left, "right": right})
    assert est.shape == gt.shape and est.dtype == np.float32
    assert np.isfinite(est).all()
    errors = metrics.image_errors(est, gt)
    assert errors.bad_percent[0] < 5.0  # > 1 px
    assert errors.mae_px < 0.5
    assert 0.5 < method.last_valid_fraction <= 1.0
    # the left border is matched thanks to the padding, not only filled
    assert np.abs(est[5:25, :8] - 6.0).max() < 1.0


def test_num_disparities_rounds_up_to_16():
    assert baselines.SGBMBaseline(max_disparity_px=16.0).num_disparities == 32
    assert baselines.SGBMBaseline(max_disparity_px=95.5).num_disparities == 96
    assert baselines.SGBMBaseline(max_disparity_px=3.0).num_disparities == 16


def test_fill_holes_background_rule():
    d = np.array([[5, 0, 0, 9, 0], [0, 0, 0, 0, 0], [0, 7, 0, 3, 0]], dtype=np.float32)
    valid = np.array([[1, 0, 0, 1, 0], [0, 0, 0, 0, 0], [0, 1, 0, 1, 0]], dtype=bool)
    filled = baselines.fill_holes_background(d, valid)
    np.testing.assert_array_equal(filled[0], [5, 5, 5, 9, 9])
    np.testing.assert_array_equal(filled[1], [3, 3, 3, 3, 3])  # no valid pixel: image min
    np.testing.assert_array_equal(filled[2], [7, 7, 3, 3, 3])
    empty = baselines.fill_holes_background(d, np.zeros_like(valid))
    assert (empty == 0).all()


def test_bad_inputs_are_clear():
    left, right, _ = _two_plane_pair(h=16, w=48)
    with pytest.raises(InputError, match="missing right"):
        baselines.SGBMBaseline().predict({"left": left})
    with pytest.raises(InputError, match="differ in size"):
        baselines.SGBMBaseline().predict({"left": left, "right": right[:, :40]})
    with pytest.raises(InputError, match="unknown baseline"):
        baselines.build_baseline("mc-cnn")
    assert baselines.SGBMBaseline().describe()["P2"] == 32 * 3 * 25
