"""The range a network searches on a large image: the default narrowed to the scene's own
(`search_range.network_range_px`, `sgbm.scene_range_px`, `ModelMethod._network_range_px`)."""

from __future__ import annotations

import numpy as np
import pytest

from hdfd_cli.search_range import NETWORK_MIN_RANGE_PX, network_range_px

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_range_is_narrowed_only_on_large_images_and_never_below_the_floor():
    assert network_range_px(192.0, 20.0) == 192.0  # 960 px wide: the default stays
    assert network_range_px(56.0, 5.0) == 56.0
    assert network_range_px(384.0, 20.0) == NETWORK_MIN_RANGE_PX
    assert network_range_px(384.0, 200.0) == 8 * np.ceil((1.25 * 200 + 8) / 8) == 264.0
    assert network_range_px(384.0, 400.0) == 384.0  # never beyond the default
    assert network_range_px(384.0, None) == 384.0  # unknown scene: the default


def _wide_pair(disparity_px: int, width: int = 1400, height: int = 200):
    import cv2

    rng = np.random.default_rng(5)
    small = rng.random((height // 3 + 2, (width + disparity_px) // 3 + 2, 3), dtype=np.float32)
    wide = cv2.resize(small, (width + disparity_px, height), interpolation=cv2.INTER_CUBIC)
    wide = np.clip(wide, 0, 1)
    left, right = wide[:, :-disparity_px], wide[:, disparity_px:]
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def test_sgbm_sees_the_scene_range_at_half_resolution():
    from hdfd_cli.sgbm import scene_range_px

    left, right = _wide_pair(40)
    assert scene_range_px(left, right, 280.0) == pytest.approx(40.0, abs=2.0)
    left, right = _wide_pair(120)
    assert scene_range_px(left, right, 280.0) == pytest.approx(120.0, abs=2.0)


def test_a_model_narrows_its_default_range_on_a_wide_image_but_keeps_a_requested_one():
    from hdfd_cli.methods.model import resolve_model

    left, right = _wide_pair(40)
    batch = [{"left": left, "right": right, "defocus": left}]
    model = resolve_model("hybrid", device="cpu", precision="fp32")
    assert model._network_range_px(batch) == NETWORK_MIN_RANGE_PX  # default 280 px
    given = resolve_model("hybrid", device="cpu", precision="fp32", search_range_px=280.0)
    assert given._network_range_px(batch) == 280.0
