"""``--guard-mode sgm``: the network as a soft prior of one semi-global matching of the
stereo and blur costs (`hdfd_cli.methods.prior_sgm`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from fakes import disk_blurred, smooth_texture

from hdfd_cli.errors import InputError
from hdfd_cli.methods import prior_sgm

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _box_scene(seed: int = 3):
    """A textured background at 6 px and a textured box at 14 px in front of it, rendered
    by shifting each layer's texture (left(x) = right(x − d)); the defocused image is the
    left one blurred by 0.5·|d − 2| px per layer. Returns (images, truth px)."""
    h, w = 96, 192
    back, front = smooth_texture(h, w + 32, seed), smooth_texture(h, w + 32, seed + 1)
    truth = np.full((h, w), 6.0, np.float32)
    truth[24:72, 80:136] = 14.0
    xs = np.arange(w)
    left = back[:, xs + 16].copy()
    right = back[:, xs + 16 + 6].copy()
    left[24:72, 80:136] = front[24:72, 80 + 16 : 136 + 16]
    right[24:72, 80 - 14 : 136 - 14] = front[24:72, 80 + 16 : 136 + 16]
    defocus = np.where(
        truth[..., None] > 10, disk_blurred(left, 0.5 * 12.0), disk_blurred(left, 0.5 * 4.0)
    ).astype(np.float32)
    return {"left": left, "right": right, "defocus": defocus}, truth


def test_the_prior_is_the_truncated_distance_to_the_network_added_in_place():
    rng = np.random.default_rng(0)
    cost = rng.random((150, 7, 20), dtype=np.float32)  # more rows than one chunk
    network_px = rng.uniform(0, 19, (150, 7)).astype(np.float32)
    expected = (
        cost
        + 0.1 * np.minimum(np.abs(np.arange(20)[None, None] - network_px[..., None]), 8.0) / 8.0
    )
    prior_sgm.add_prior(cost, network_px, weight=0.1, tau_px=8.0)
    np.testing.assert_allclose(cost, expected, rtol=1e-6, atol=1e-6)


def test_textured_evidence_overrules_a_wrong_network():
    images, truth = _box_scene()
    wrong = truth.copy()
    wrong[24:72, 80:136] = 6.0  # the network missed the box entirely
    result = prior_sgm.prior_sgm_disparity(images, np.float32([2.0, 0.5]), wrong, 32.0)
    inner = (slice(28, 68), slice(90, 130))
    assert np.abs(result.disparity_px - truth)[inner].mean() < 0.5
    assert np.abs(wrong - truth)[inner].mean() == 8.0
    assert result.blur_used and result.reliable_share > 0.7


def test_where_stereo_cannot_decide_the_network_prior_does():
    """Stripes parallel to the baseline, no optics: every hypothesis matches equally well,
    so neither the costs nor the conflict rule can decide; the prior keeps the network's
    value (plain SGM on this pair is arbitrary)."""
    rows = (np.arange(96)[:, None] // 3 % 2).astype(np.float32)
    left = np.repeat(np.repeat(rows, 160, axis=1)[..., None], 3, axis=2) * 0.8 + 0.1
    truth = np.full((96, 160), 10.0, np.float32)
    images = {"left": left, "right": left.copy(), "defocus": disk_blurred(left, 2.0)}
    result = prior_sgm.prior_sgm_disparity(images, None, truth, 32.0)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(result.disparity_px - truth)[inner].mean() < 1.0


def test_blur_that_contradicts_the_optics_is_left_out():
    images, truth = _box_scene()
    sharp = {**images, "defocus": images["left"].copy()}
    result = prior_sgm.prior_sgm_disparity(sharp, np.float32([2.0, 0.5]), truth, 32.0)
    assert not result.blur_used and result.blur_agreement < 0.6
    summary = result.as_dict()
    assert summary["mode"] == "sgm" and summary["blur_used"] is False


def test_a_model_runs_in_either_mode_and_says_which():
    from hdfd_cli.methods.model import resolve_model

    images, truth = _box_scene()
    optics = np.float32([2.0, 0.5])
    for mode in ("pick", "sgm"):
        model = resolve_model("hybrid", device="cpu", precision="fp32", guard_mode=mode)
        out = model.predict({**images, "optics": optics})
        assert out.shape == truth.shape and np.isfinite(out).all()
        assert model.describe()["guard_mode"] == mode
        assert model.last_guards[0]["mode"] == mode
    with pytest.raises(InputError, match="guard mode"):
        resolve_model("hybrid", device="cpu", guard_mode="vote")


def test_infer_guard_mode_sgm_from_the_cli(tmp_path):
    from click.testing import CliRunner

    from hdfd_cli import io
    from hdfd_cli.cli import cli

    images, _ = _box_scene()
    folder = tmp_path / "scene"
    folder.mkdir()
    for name, image in images.items():
        io.write_png(folder / f"{name}.png", np.rint(image * 255).astype(np.uint8))
    io.write_json(folder / "meta.json", {"focus_disparity_px": 2.0, "K": 0.5})
    result = CliRunner().invoke(
        cli,
        [
            "infer",
            str(folder),
            "--out",
            str(tmp_path / "out"),
            "--guard-mode",
            "sgm",
            "--max-disparity",
            "32",
        ],
    )
    assert result.exit_code == 0, result.output
    sidecar = io.read_json(tmp_path / "out" / "scene" / "disparity.json")
    assert sidecar["guard"]["mode"] == "sgm" and sidecar["model"]["guard_mode"] == "sgm"
    bad = CliRunner().invoke(cli, ["infer", str(folder), "--guard-mode", "vote"])
    assert bad.exit_code == 2


def test_an_image_beyond_the_memory_budget_runs_the_pick_guard_with_a_warning(monkeypatch, caplog):
    from hdfd_cli.methods.model import resolve_model

    images, truth = _box_scene()
    needed = prior_sgm.volume_gib(truth.shape, truth, 32.0)
    assert needed == pytest.approx(
        96 * 192 * (int(prior_sgm.sgbm_range_px(truth, 32.0)) + 2) * 9 / 2**30
    )
    model = resolve_model("hybrid", device="cpu", precision="fp32")
    monkeypatch.setenv("HDFD_SGM_MAX_GIB", f"{needed / 2:.6f}")
    with caplog.at_level("WARNING"):
        model.predict({**images, "optics": np.float32([2.0, 0.5])})
    assert model.last_guards[0]["mode"] == "pick"
    assert "HDFD_SGM_MAX_GIB" in caplog.text and "--guard-mode pick" in caplog.text
    monkeypatch.setenv("HDFD_SGM_MAX_GIB", f"{needed * 2:.6f}")
    model.predict({**images, "optics": np.float32([2.0, 0.5])})
    assert model.last_guards[0]["mode"] == "sgm"
    monkeypatch.setenv("HDFD_SGM_MAX_GIB", "lots")
    with pytest.raises(InputError, match="HDFD_SGM_MAX_GIB"):
        model.predict({**images, "optics": np.float32([2.0, 0.5])})


def test_the_prior_weighs_more_where_the_census_cannot_tell_hypotheses_apart():
    from hdfd_cli.methods.classical import census_cost, grey

    rng = np.random.default_rng(3)
    rows = cv2.GaussianBlur(rng.random((64, 1)).astype(np.float32), (0, 0), 1.0)
    stripes = np.repeat(np.repeat(rows, 96, axis=1)[..., None], 3, axis=2)  # along the baseline
    texture = cv2.GaussianBlur(rng.random((64, 96, 3)).astype(np.float32), (0, 0), 1.0)
    for image, expected in ((stripes, 0.1 * 11), (texture, 0.1)):
        census = census_cost(grey(image), grey(np.roll(image, -4, axis=1)), 16, 7)
        weight = prior_sgm.prior_weight(census)[8:-8, 24:-8]  # away from the borders
        np.testing.assert_allclose(np.median(weight), expected, rtol=1e-5)
