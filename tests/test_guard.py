"""The stereo guard: alignment of the defocused image, the blur check, the per-pixel choice,
and the default model behind it on perturbed triplets (brighter, shifted, not blurred)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fakes import disk_blurred, smooth_texture

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.methods import guard

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _fronto_triplet(shift_px: int = 8, radius_px: float = 3.0, seed: int = 0):
    """A textured plane at disparity ``shift_px``, blurred by a disk of ``radius_px``."""
    wide = smooth_texture(96, 160 + shift_px, seed)
    left, right = wide[:, :-shift_px], wide[:, shift_px:]  # left(x) = right(x − d)
    images = {
        "left": np.ascontiguousarray(left),
        "right": np.ascontiguousarray(right),
        "defocus": disk_blurred(np.ascontiguousarray(left), radius_px),
    }
    return images, np.full(left.shape[:2], float(shift_px), np.float32)


def test_alignment_undoes_a_shift_and_an_exposure_change():
    images, _ = _fronto_triplet()
    reference = images["defocus"]
    moved = np.roll(reference, 1, axis=1)
    brighter = linear_to_srgb(np.clip(1.1 * srgb_to_linear(moved) ** 1.1, 0, 1))
    aligned, found = guard.align_defocus(images["left"], brighter.astype(np.float32))
    assert found.shift_px[0] == pytest.approx(1.0, abs=0.15)
    assert abs(found.shift_px[1]) < 0.15
    assert found.gain != 1.0 and found.gamma != 1.0
    inner = (slice(8, -8), slice(8, -8))
    before = np.abs(brighter - reference)[inner].mean()
    after = np.abs(aligned - reference)[inner].mean()
    assert after < 0.5 * before


def test_an_aligned_image_is_left_alone():
    images, _ = _fronto_triplet()
    aligned, found = guard.align_defocus(images["left"], images["defocus"])
    assert found.shift_px == (0.0, 0.0)
    assert np.abs(aligned - images["defocus"]).max() < 0.03


def test_blur_check_accepts_the_true_optics_and_refuses_a_missing_blur():
    images, truth = _fronto_triplet(shift_px=8, radius_px=3.0)
    optics = np.float32([2.0, 0.5])  # radius 0.5 · |8 − 2| = 3 px
    blur = guard.blur_costs(images["left"], images["defocus"])
    checked = np.ones(truth.shape, bool)
    assert guard.blur_agreement(blur, truth, checked, optics) > 0.9
    sharp = guard.blur_costs(images["left"], images["left"])
    assert guard.blur_agreement(sharp, truth, checked, optics) < 0.2


def test_the_guard_keeps_a_correct_sgbm_against_a_wrong_network():
    images, truth = _fronto_triplet()
    wrong = truth + 6.0
    result = guard.guard_disparity(images, np.float32([2.0, 0.5]), wrong, 32.0)
    inner = (slice(8, -8), slice(40, -8))
    assert np.abs(result.disparity_px - truth)[inner].mean() < 0.5
    assert result.network_share < 0.1 and result.blur_used


def test_the_guard_takes_the_network_where_stereo_cannot_decide_and_blur_can():
    """Stripes parallel to the baseline: SGBM has nothing to match; the blur says the radius."""
    rows = (np.arange(96)[:, None] // 3 % 2).astype(np.float32)
    left = np.repeat(np.repeat(rows, 160, axis=1)[..., None], 3, axis=2) * 0.8 + 0.1
    truth = np.full((96, 160), 10.0, np.float32)
    images = {"left": left, "right": left.copy(), "defocus": disk_blurred(left, 2.0)}
    optics = np.float32([6.0, 0.5])  # radius 0.5 · |10 − 6| = 2 px
    result = guard.guard_disparity(images, optics, truth, 32.0)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(result.disparity_px - truth)[inner].mean() < 1.0
    assert result.network_share > 0.8


def _perturbed(kind: str, triplet: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = dict(triplet)
    if kind == "brighter":
        linear = srgb_to_linear(triplet["defocus"])
        out["defocus"] = linear_to_srgb(np.clip(1.1 * linear**1.1, 0, 1)).astype(np.float32)
    elif kind == "shifted":
        out["defocus"] = np.ascontiguousarray(np.roll(triplet["defocus"], 1, axis=1))
    elif kind == "not blurred":
        out["defocus"] = triplet["left"].copy()
    return out


@pytest.fixture(scope="module")
def procedural_triplet(tmp_path_factory):
    from hdfd_cli import io
    from hdfd_cli.synth.datasets import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("guard")
    synthesize(
        None,
        root,
        SynthConfig(train=0, test=1, seed=401, size=(320, 160), max_disparity_px=40.0),
        progress=True,
    )
    folder = root / "test" / "000000"
    images = {n: io.read_image(folder / f"{n}.png") for n in ("left", "right", "defocus")}
    meta = json.loads((folder / "meta.json").read_text())
    images["optics"] = np.float32([meta["focus_disparity_px"], meta["K"]])
    return images, io.read_pfm(folder / "disparity.pfm")


@pytest.mark.parametrize("kind", ["brighter", "shifted", "not blurred"])
def test_default_model_on_a_perturbed_triplet_stays_near_sgbm(procedural_triplet, kind):
    from hdfd_cli.methods.baselines import SGBMBaseline
    from hdfd_cli.methods.model import resolve_model

    images, truth = procedural_triplet
    finite = np.isfinite(truth)

    def mae(disparity_px):
        return float(np.abs(disparity_px[finite] - truth[finite]).mean())

    sgbm = mae(SGBMBaseline(max_disparity_px=float(np.nanmax(truth))).predict(images))
    model = resolve_model("hybrid", device="cpu", precision="fp32")
    assert mae(model.predict(_perturbed(kind, images))) <= 1.25 * sgbm


def test_the_optics_used_carry_the_blur_agreement_or_are_off(procedural_triplet):
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.optics import Optics

    images, _ = procedural_triplet
    model = resolve_model("hybrid", device="cpu", precision="fp32")
    stated = Optics.from_array(images["optics"], source="meta.json")
    ((_, used),) = model.predict_with_optics([images], [stated])
    assert used.source == "meta.json" and 0.6 <= used.confidence <= 1.0
    sharp = {**images, "defocus": images["left"]}
    ((_, used),) = model.predict_with_optics([sharp], [stated])
    assert used.source == "off" and used.focus_disparity_px is None


def test_disparity_json_records_what_the_guard_did(tmp_path):
    from hdfd_cli import io
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.steps import infer
    from hdfd_cli.synth.datasets import SynthConfig, synthesize

    synthesize(
        None,
        tmp_path / "data",
        SynthConfig(train=0, test=1, seed=402, size=(256, 128), max_disparity_px=32.0),
        progress=True,
    )
    model = resolve_model("hybrid", device="cpu", precision="fp32")
    infer.infer(
        [tmp_path / "data" / "test"], model, tmp_path / "out", infer.InferConfig(), progress=True
    )
    sidecar = io.read_json(tmp_path / "out" / "000000" / "disparity.json")
    guard = sidecar["guard"]
    assert 0.0 <= guard["network_share"] <= 1.0 and isinstance(guard["network_trusted"], bool)
    assert set(guard["defocus_alignment"]) == {"shift_px", "gain", "gamma"}
    assert sidecar["model"]["guard"] is True
