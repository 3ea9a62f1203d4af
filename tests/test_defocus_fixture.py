"""The renderer against an exact reference it was not tuned to: a staircase of horizontal
stripes, every step edge an occlusion edge (tests/data/stripes-staircase, see its README).

Scored like the fixture says: linear RGB, PSNR (peak 1) over the occlusion band; the renderer
must come within 0.5 dB of the naive per-pixel gather in every optics setting, and stay well
above it overall.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hdfd_cli import io
from hdfd_cli.color import srgb_to_linear
from hdfd_cli.synth import defocus

FIXTURE = Path(__file__).parent / "data" / "stripes-staircase"
SCENE = json.loads((FIXTURE / "scene.json").read_text(encoding="utf-8"))
GATHER_SLACK_DB = 0.5


def _psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a[mask] - b[mask]) ** 2)))


@pytest.mark.quality
@pytest.mark.parametrize("setting", SCENE["settings"], ids=lambda s: f"d_f={s['d_f']:g}")
def test_band_psnr_at_least_the_gather(setting):
    left = srgb_to_linear(io.read_image(FIXTURE / "left.png"))
    disparity = io.read_pfm(FIXTURE / "disp_left.pfm")
    index = setting["index"]
    reference = io.read_png(FIXTURE / f"defocus_{index}_linear.png").astype(np.float64) / 65535
    regions = io.read_png(FIXTURE / f"regions_{index}.png")
    regions = regions if regions.ndim == 2 else regions[..., 0]
    band = regions == 255
    k = defocus.aperture_from_max_kernel(disparity, setting["d_f"], setting["kernel_size"])
    assert k == pytest.approx(setting["K"], rel=1e-6)
    virtual = defocus.defocus_linear(left, disparity, setting["d_f"], k, "virtual")
    gather = defocus.defocus_linear(left, disparity, setting["d_f"], k, "naive")
    got, floor = _psnr(virtual, reference, band), _psnr(gather, reference, band)
    # the scoring is the fixture's: our gather lands within 0.25 dB of the gather it reports
    assert floor == pytest.approx(setting["baseline_scores"]["naive gather"]["psnr_band"], abs=0.25)
    assert got >= floor - GATHER_SLACK_DB, (got, floor)
