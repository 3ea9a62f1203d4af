"""Real-camera training effects: what each does, determinism, and the train CLI option."""

from __future__ import annotations

import numpy as np
import pytest

from hdfd_cli.steps.camera_effects import CameraEffects, apply_camera_effects


def _sample(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = rng.random((3, 32, 48), dtype=np.float32)
    return {
        "left": left,
        "defocus": 0.5 * left + 0.25,
        "right": left[:, :, ::-1].copy(),
        "optics": np.float32([10.0, 0.2]),
        "disparity": np.ones((1, 32, 48), np.float32),
    }


def test_rate_zero_changes_nothing():
    sample = _sample()
    out = apply_camera_effects(sample, CameraEffects(0.0), np.random.default_rng(0))
    assert out is sample


def test_every_effect_stays_in_its_bounds_and_leaves_the_rest():
    effects = CameraEffects(1.0)
    kinds = {"blur absent": 0, "changed": 0}
    for seed in range(40):
        sample = _sample(seed)
        out = apply_camera_effects(sample, effects, np.random.default_rng(seed))
        for key in ("left", "right", "disparity"):
            assert out[key] is sample[key]
        assert out["defocus"].dtype == np.float32 and out["defocus"].shape == (3, 32, 48)
        assert out["defocus"].min() >= 0.0 and out["defocus"].max() <= 1.0
        if np.array_equal(out["defocus"], sample["left"]):
            kinds["blur absent"] += 1
        elif not np.array_equal(out["defocus"], sample["defocus"]):
            kinds["changed"] += 1
        focus_px, k = out["optics"]
        assert abs(focus_px - 10.0) <= 3.0 + 1e-5 and 0.7 * 0.2 - 1e-6 <= k <= 1.3 * 0.2 + 1e-6
    assert 3 <= kinds["blur absent"] <= 20 and kinds["changed"] >= 15


def test_unknown_optics_stay_unknown():
    sample = {**_sample(), "optics": np.float32([np.nan, np.nan])}
    out = apply_camera_effects(sample, CameraEffects(1.0), np.random.default_rng(3))
    assert np.isnan(out["optics"]).all()


def test_misregistration_moves_the_image_by_a_subpixel():
    ramp = np.tile(np.linspace(0, 1, 48, dtype=np.float32), (3, 32, 1))
    effects = CameraEffects(1.0, gain_error=0.0, gamma_error=0.0)
    for seed in range(30):
        rng = np.random.default_rng(seed)
        out = apply_camera_effects({"defocus": ramp, "left": ramp * 0}, effects, rng)["defocus"]
        if np.array_equal(out, ramp) or not out.any():
            continue
        step = 1.0 / 47
        shift_px = float(np.median((out[:, 8:-8, 8:-8] - ramp[:, 8:-8, 8:-8]) / step))
        assert abs(shift_px) <= 1.0 + 1e-3
        return
    pytest.fail("no misregistered sample drawn")


def test_patches_are_deterministic_whatever_the_order(tmp_path):
    import torch

    from hdfd_cli.io import Triplet, write_triplet
    from hdfd_cli.steps.patches import PatchDataset, TripletStore, flip_policy

    rng = np.random.default_rng(0)
    image = rng.random((64, 64, 3), dtype=np.float32)
    write_triplet(
        tmp_path / "t",
        Triplet(
            left=image,
            right=image,
            defocus=image,
            disparity=np.ones((64, 64), np.float32),
            meta={"focus_disparity_px": 4.0, "K": 0.1},
        ),
    )
    names = ("defocus", "left", "right")
    store = TripletStore([tmp_path / "t"], names, 2**30, True)
    dataset = PatchDataset(
        store, (32, 32), 32, flip_policy(names, None, False), seed=5, camera=CameraEffects(0.8)
    )
    first = [dataset[(1, i)] for i in range(4)]
    again = [dataset[(1, i)] for i in reversed(range(4))][::-1]
    for a, b in zip(first, again):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(
        not torch.equal(s["defocus"], s["left"])
        or not torch.allclose(s["optics"], torch.tensor([4.0, 0.1]))
        for s in first
    )


def test_train_cli_refuses_a_rate_outside_zero_one(tmp_path):
    from click.testing import CliRunner

    from hdfd_cli.cli import app as cli

    result = CliRunner().invoke(cli.cli, ["train", str(tmp_path), "--camera-effects", "1.5"])
    assert result.exit_code == 2 and "camera-effects" in result.output
