"""HybridNet: its pieces (disk blur evidence, optics fit, evidence volume), its interface
(any size, batches, optics on the command line), and the shipped model's behaviour on scenes
it never saw (beyond the paper nets' disparity range; the blur on a stripes staircase)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.methods.baselines import build_baseline
from hdfd_cli.methods.model import OPTICS_KEY, default_search_range_px, resolve_model
from hdfd_cli.models import build_model, predict
from hdfd_cli.models.hybrid import (
    BLUR_LEVELS_PX,
    blur_evidence,
    disk_kernel,
    evidence_volume,
    fit_optics,
    level_positions,
)
from hdfd_cli.optics import OpticsOverride, aperture_k_from_lens, triplet_optics
from hdfd_cli.steps import metrics

pytestmark = pytest.mark.usefixtures("one_torch_thread")
IMAGES = ("defocus", "left", "right")


def _synth(out: Path, preset: str, seed: int, size: str = "480x270", max_disp: int = 100):
    result = CliRunner().invoke(
        cli.cli,
        [
            "-q",
            "synth",
            "--procedural",
            "--size",
            size,
            "--max-disparity",
            str(max_disp),
            "--scene-preset",
            preset,
            "--train",
            "0",
            "--test",
            "1",
            "--seed",
            str(seed),
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    return out / "test" / "000000"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Held-out scenes (seeds no training set used): flying beyond 32 px, a stripe staircase."""
    root = tmp_path_factory.mktemp("hybrid")
    return {
        "flying": _synth(root / "flying", "flying", 41),
        "stripes": _synth(root / "stripes", "staircase-stripes", 42),
    }


def _arrays(folder: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    triplet = io.read_triplet(folder, images=IMAGES, need_disparity=True)
    return {n: triplet.image(n) for n in IMAGES}, triplet.disparity


# ----------------------------------------------------------------------------- pieces


def test_disk_kernel_is_a_normalised_disk():
    kernel = disk_kernel(3.0)
    assert kernel.shape == (7, 7)
    assert math.isclose(float(kernel.sum()), 1.0, rel_tol=1e-6)
    assert float(kernel[3, 3]) > 0 and float(kernel[0, 0]) == 0.0  # corner outside the disk
    assert torch.equal(disk_kernel(0.0), torch.ones(1, 1))


def test_blur_evidence_finds_the_radius_of_a_uniform_blur():
    generator = torch.Generator().manual_seed(0)
    left = torch.rand(1, 3, 96, 96, generator=generator)
    radius_px = 6.0  # input px; the evidence works at half resolution
    kernel = disk_kernel(radius_px)[None, None].repeat(3, 1, 1, 1)
    lin = torch.where(left <= 0.04045, left / 12.92, ((left + 0.055) / 1.055) ** 2.4)
    blurred = F.conv2d(F.pad(lin, (6, 6, 6, 6), mode="replicate"), kernel, groups=3)
    srgb = torch.where(
        blurred <= 0.0031308, 12.92 * blurred, 1.055 * blurred.clamp(min=1e-8) ** (1 / 2.4) - 0.055
    )
    evidence = blur_evidence(left, srgb)
    best = evidence.log_error[0, :, 16:-16, 16:-16].mean(dim=(1, 2)).argmin()
    assert BLUR_LEVELS_PX[int(best)] == radius_px


def test_level_positions_interpolate_and_clamp():
    radii = torch.tensor([0.0, 2.5, 11.0, 100.0])
    got = level_positions(radii)
    assert got[0] == 0 and math.isclose(float(got[1]), 2.5)
    assert math.isclose(float(got[2]), 10.5)  # between 10 and 12 px
    assert float(got[3]) == len(BLUR_LEVELS_PX) - 1


def test_evidence_volume_is_empty_without_optics():
    evidence = blur_evidence(torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32))
    optics = torch.tensor([[10.0, 0.2], [float("nan"), float("nan")]])
    volume = evidence_volume(evidence, torch.arange(5.0) * 4, optics, (8, 8))
    assert volume.shape == (2, 4, 5, 8, 8)
    assert torch.all(volume[1, :3] == 0) and torch.all(volume[0, 2] == 1)


def test_optics_fit_recovers_focus_and_k_from_the_true_disparity(scenes):
    images, truth = _arrays(scenes["stripes"])
    focus_px, k = triplet_optics(scenes["stripes"])
    tensors = {n: torch.from_numpy(images[n].transpose(2, 0, 1).copy())[None] for n in IMAGES}
    evidence = blur_evidence(tensors["left"], tensors["defocus"])
    got_focus, got_k = fit_optics(evidence, torch.from_numpy(truth)[None, None])[0].tolist()
    # what matters is the blur radius the fit predicts for each pixel's disparity
    radius_error_px = np.abs(got_k * np.abs(truth - got_focus) - k * np.abs(truth - focus_px))
    assert np.median(radius_error_px) < 0.5, (got_focus, got_k, focus_px, k)
    assert abs(got_k - k) < 0.25 * k


# ------------------------------------------------------------------------- interface


def test_any_size_and_batches_agree():
    torch.manual_seed(0)
    model = build_model("hybrid", "tiny").eval()
    generator = torch.Generator().manual_seed(1)
    images = {n: torch.rand(2, 3, 45, 77, generator=generator) for n in IMAGES}
    optics = torch.tensor([[10.0, 0.2], [20.0, 0.1]])
    both = predict(model, images, optics=optics)
    assert both.shape == (2, 1, 45, 77) and torch.isfinite(both).all()
    first = predict(model, {k: v[:1] for k, v in images.items()}, optics=optics[:1])
    torch.testing.assert_close(first, both[:1], rtol=1e-4, atol=1e-3)


def test_range_is_set_by_the_caller_not_the_training_data():
    model = build_model("hybrid", "tiny").eval()
    assert model.working_scale(96) == 1.0 and model.working_scale(192) == 0.5
    assert model.working_scale(32) == 2.0 and model.working_scale(64) == 1.5  # max_upscale 2
    assert build_model("hybrid", "tiny", max_upscale=1.0).working_scale(32) == 1.0
    assert default_search_range_px(960) == 192 and default_search_range_px(256) == 56


def test_lens_k_and_command_line_override(tmp_path):
    assert math.isclose(aperture_k_from_lens(50.0, 2.0, 100.0), 0.125)
    folder = tmp_path / "t"
    folder.mkdir()
    (folder / "meta.json").write_text(json.dumps({"focus_disparity_px": 12.5, "K": 0.3}))
    assert triplet_optics(folder).tolist() == [12.5, pytest.approx(0.3)]
    got = triplet_optics(folder, OpticsOverride(aperture_k=0.125))
    assert got.tolist() == [12.5, 0.125]
    assert np.isnan(triplet_optics(folder, OpticsOverride(mode="estimate"))).all()


def test_cli_refuses_a_partial_lens(tmp_path):
    result = CliRunner().invoke(
        cli.cli, ["infer", str(tmp_path), "--out", str(tmp_path / "o"), "--focal-length-mm", "50"]
    )
    assert result.exit_code == 2 and "--f-number" in result.output


def test_cli_names_import_without_torch():
    code = "import sys, hdfd_cli.cli.app; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------- the shipped model


@pytest.fixture(scope="module")
def hybrid():
    return resolve_model("hybrid")


def _mae(estimate: np.ndarray, truth: np.ndarray) -> float:
    return metrics.image_errors(estimate, truth).mae_px


@pytest.fixture(scope="module")
def far_scenes(tmp_path_factory):
    """Three held-out flying scenes whose disparities reach 1.5-3x the paper nets' range."""
    root = tmp_path_factory.mktemp("far")
    return [_synth(root / str(seed), "flying", seed) for seed in (41, 43, 44)]


@pytest.mark.quality
def test_beyond_the_paper_range_the_hybrid_follows_and_fusion_does_not(far_scenes, hybrid):
    """On three held-out scenes whose disparities exceed the paper nets' training range
    (2-31 px), the hybrid's MAE is within 2x SGBM's and fusion's is not; the hybrid's 99th
    percentile reaches most of the truth's, fusion's stays near its training range."""
    fusion = resolve_model("fusion")
    truth_p99, ours_p99, fusion_p99, ours_mae, fusion_mae, sgbm_mae = ([] for _ in range(6))
    for folder in far_scenes:
        images, truth = _arrays(folder)
        truth_p99.append(np.nanpercentile(truth, 99))
        ours = hybrid.predict({**images, OPTICS_KEY: triplet_optics(folder)})
        theirs = fusion.predict(images)
        ours_p99.append(np.percentile(ours, 99))
        fusion_p99.append(np.percentile(theirs, 99))
        sgbm = build_baseline("sgbm", float(np.nanmax(truth)) + 1).predict(images)
        ours_mae.append(_mae(ours, truth))
        fusion_mae.append(_mae(theirs, truth))
        sgbm_mae.append(_mae(sgbm, truth))
    assert min(truth_p99) > 45
    assert sum(ours_p99) > 0.6 * sum(truth_p99), (ours_p99, truth_p99)
    assert sum(fusion_p99) < 0.35 * sum(truth_p99), (fusion_p99, truth_p99)
    assert sum(ours_mae) <= 2 * sum(sgbm_mae), (ours_mae, sgbm_mae)
    assert sum(fusion_mae) > 2 * sum(sgbm_mae), (fusion_mae, sgbm_mae)


@pytest.mark.quality
def test_the_blur_carries_information_on_stripes(scenes, hybrid, caplog):
    images, truth = _arrays(scenes["stripes"])
    optics = triplet_optics(scenes["stripes"])
    with_blur = _mae(hybrid.predict({**images, OPTICS_KEY: optics}), truth)
    no_blur = _mae(hybrid.predict({**images, "defocus": images["left"], OPTICS_KEY: optics}), truth)
    sgbm = _mae(build_baseline("sgbm", float(np.nanmax(truth)) + 1).predict(images), truth)
    assert no_blur > 1.3 * with_blur, (with_blur, no_blur)
    assert with_blur < 0.5 * sgbm, (with_blur, sgbm)


def test_missing_optics_are_estimated_and_said_once(scenes, caplog):
    images, _ = _arrays(scenes["stripes"])
    method = resolve_model("hybrid")
    with caplog.at_level("WARNING"):
        for _ in range(2):
            [(estimate, used)] = method.predict_with_optics([images])
    messages = [r.getMessage() for r in caplog.records]
    said = [m for m in messages if "estimated from the triplet" in m]
    assert len(said) == 1 and np.isfinite(estimate).all()
    focus_px, k = used.focus_disparity_px, used.k
    assert focus_px >= 0 and k > 0 and f"K {k:.3f}" in said[0] and used.source == "estimated"
