"""Calibration, decoding and refocus on synthetic captures of both camera generations.

Ground truth: a textured disk over a textured background (per-view disparities 0.5 and −0.3
px), band-limited to 0.15 cycles/px, rendered through `hdfd_cli.lightfield.sim`'s lenslet camera.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import decode as lf
from hdfd_cli.lightfield import sim as lfsim

LENSLETS = (60, 60)
BORDER = 3


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a.astype(np.float64) - b) ** 2)))


@functools.lru_cache(maxsize=4)
def _render_cached(generation: str, hexagonal: bool = True):
    return _render_uncached(generation, hexagonal=hexagonal)


def _render(generation: str, hexagonal: bool = True):
    """Spec, plan, truth light field, raw and white image (cached; do not modify)."""
    return _render_cached(generation, hexagonal)


def _render_uncached(generation: str, **spec_kw):
    spec = lfsim.camera_spec(generation, **spec_kw)
    plan = lfsim.plan_capture(spec, lenslets=LENSLETS)
    h, w = plan.lf_hw
    gt = lfsim.two_plane_lightfield(h, w, spec.n_views, -0.3, 0.5, seed=1)
    raw, white = lfsim.render_capture(gt, spec, plan, seed=2)
    return spec, plan, gt, raw, white


@pytest.fixture(scope="module", params=["ILLUM", "F01"])
def decoded(request):
    spec, plan, gt, raw, white = _render(request.param)
    info = lfsim.frame_info(spec, plan)
    winfo = lfsim.frame_info(spec, plan, modulation=True)
    grid = lf.calibrate_from_white(white, winfo, info.mla)
    prep = lf.prepare(raw, info, white, winfo, grid)
    return spec, plan, gt, grid, lf.decode_lightfield(prep, spec.n_views)


def _centre_errors(truth: lf.LensletGrid, grid: lf.LensletGrid):
    """Distances truth centre → estimated centre of the same lenslet, and the index offset."""
    k, r = np.meshgrid(np.arange(truth.n_cols), np.arange(truth.n_rows))
    tx, ty = truth.centres(k, r)
    kk, rr = lf.lattice_coords(grid, tx, ty)
    r_est = np.rint(rr)
    k_est = np.rint(kk - (0.5 * np.mod(r_est, 2) if grid.hexagonal else 0.0))
    ex, ey = grid.centres(k_est, r_est)
    return np.hypot(ex - tx, ey - ty), (int(k_est[0, 0]), int(r_est[0, 0]))


def _crop(a: np.ndarray, hw) -> np.ndarray:
    return a[..., BORDER : hw[0] - BORDER, BORDER : hw[1] - BORDER, :]


def test_white_calibration_centres_within_0_2_px(decoded):
    _spec, plan, _gt, grid, _lf = decoded
    err, origin = _centre_errors(plan.grid, grid)
    assert np.median(err) < 0.2, np.median(err)
    assert err.max() < 0.5
    assert origin == (0, 0)  # the decoder frames the grid exactly like the truth
    assert abs(grid.rotation_rad - plan.grid.rotation_rad) < 1e-4
    assert grid.residual_px < 0.2
    assert (grid.n_rows, grid.n_cols) == (plan.grid.n_rows, plan.grid.n_cols)


def test_every_valid_view_at_least_30_db_central_32(decoded):
    spec, plan, gt, grid, field = decoded
    n, c = spec.n_views, spec.n_views // 2
    hw = (min(gt.shape[2], field.views.shape[2]), min(gt.shape[3], field.views.shape[3]))
    psnr = np.array(
        [
            [
                _psnr(linear_to_srgb(_crop(field.views[v, u], hw)), _crop(gt[v, u], hw))
                for u in range(n)
            ]
            for v in range(n)
        ]
    )
    assert np.isfinite(field.views).all()
    assert psnr[c, c] >= 32.0, psnr[c, c]
    assert psnr[field.valid].min() >= 30.0, psnr[field.valid].min()
    # the valid set is a disk covering most of the micro-image (pi * 6^2 on the Illum)
    assert field.valid.sum() >= (110 if spec.generation == "ILLUM" else 50)
    # corner views sample outside their own micro-image: beyond the lit radius, into the gap
    # between lenslets or the neighbour's light; the optics give them no usable signal
    assert not field.valid[0, 0]
    assert grid.view_radius_px(n, 0, 0) > grid.lit_radius_px
    assert field.weight[0, 0] < 0.05 and psnr[0, 0] < 30.0


@pytest.mark.parametrize("focus", [-0.3, 0.5, 0.1])
def test_refocus_matches_exact_refocus_of_truth(decoded, focus):
    spec, _plan, gt, _grid, field = decoded
    aperture = 6 if spec.generation == "ILLUM" else 4
    hw = (min(gt.shape[2], field.views.shape[2]), min(gt.shape[3], field.views.shape[3]))
    truth = lf.refocus(srgb_to_linear(gt[:, :, : hw[0], : hw[1]]), focus, aperture)
    got = lf.refocus(field.views[:, :, : hw[0], : hw[1]], focus, aperture)
    assert _psnr(linear_to_srgb(_crop(got, hw)), linear_to_srgb(_crop(truth, hw))) >= 30.0


def test_refocus_blurs_by_aperture_times_disparity_offset():
    """A plane at δ refocused at δ_f: every view aligned when δ_f = δ; blurred otherwise."""
    views = srgb_to_linear(lfsim.plane_lightfield(40, 48, 9, 0.4, seed=3))
    sharp = lf.refocus(views, 0.4, 4)
    assert _psnr(sharp[4:-4, 4:-4], views[4, 4, 4:-4, 4:-4]) > 40
    blurred = lf.refocus(views, -0.6, 4)  # blur radius 4 * 1.0 = 4 px
    assert blurred[4:-4, 4:-4].std() < 0.6 * views[4, 4, 4:-4, 4:-4].std()


def test_square_grid_decodes():
    spec, plan, gt, raw, white = _render("F01", hexagonal=False)
    info = lfsim.frame_info(spec, plan)
    winfo = lfsim.frame_info(spec, plan, modulation=True)
    grid = lf.calibrate_from_white(white, winfo, info.mla)
    assert not grid.hexagonal and grid.width_units == 1.0
    err, origin = _centre_errors(plan.grid, grid)
    assert np.median(err) < 0.2 and origin == (0, 0)
    prep = lf.prepare(raw, info, white, winfo, grid)
    c = spec.n_views // 2
    view = lf.sample_view(prep, spec.n_views, c, c)
    hw = (min(gt.shape[2], view.shape[0]), min(gt.shape[3], view.shape[1]))
    assert _psnr(linear_to_srgb(_crop(np.clip(view, 0, 1), hw)), _crop(gt[c, c], hw)) >= 32.0


def test_metadata_lattice_convention_matches_truth():
    spec = lfsim.camera_spec("ILLUM")
    plan = lfsim.plan_capture(spec, lenslets=LENSLETS)
    info = lfsim.frame_info(spec, plan)
    grid = lf.frame_grid(
        lf.grid_from_metadata(info.mla, plan.width, plan.height), plan.width, plan.height
    )
    err, origin = _centre_errors(plan.grid, grid)
    assert err.max() < 1e-6 and origin == (0, 0)


def test_metadata_lattice_refined_on_raw_without_white_image():
    """Perturbed metadata (0.4 px offset, rotation ×1.3) refined on the picture itself."""
    spec, plan, _gt, raw, _white = _render("ILLUM")
    info = lfsim.frame_info(spec, plan)
    mla = info.mla
    off = (
        mla.sensor_offset_m[0] + 0.4 * 1.4e-6,
        mla.sensor_offset_m[1] - 0.3 * 1.4e-6,
        mla.sensor_offset_m[2],
    )
    bad = replace(info, mla=replace(mla, sensor_offset_m=off, rotation_rad=1.3 * mla.rotation_rad))
    meta_err, _ = _centre_errors(
        plan.grid,
        lf.frame_grid(
            lf.grid_from_metadata(bad.mla, plan.width, plan.height), plan.width, plan.height
        ),
    )
    grid = lf.calibrate_from_raw(raw, bad)
    err, origin = _centre_errors(plan.grid, grid)
    assert origin == (0, 0) and grid.source == "metadata+raw"
    assert np.median(err) < 0.4 and np.median(err) < 0.8 * np.median(meta_err)


def test_full_size_plans_give_paper_view_sizes():
    illum = lfsim.plan_capture(lfsim.camera_spec("ILLUM"), sensor_wh=(7728, 5368))
    h, w = illum.lf_hw
    assert 430 <= h <= 434 and 620 <= w <= 626  # the paper's Illum views: 625×433
    f01 = lfsim.plan_capture(lfsim.camera_spec("F01"), sensor_wh=(3280, 3280))
    assert 370 <= f01.lf_hw[0] <= 380


def test_demosaic_pattern_names():
    rgb = np.array([1000, 2000, 3000], np.uint16)
    for bayer in ("BGGR", "GRBG", "RGGB", "GBRG"):
        lut = np.array(["RGB".index(ch) for ch in bayer]).reshape(2, 2)
        yy, xx = np.mgrid[0:8, 0:8]
        mosaic = rgb[lut[yy % 2, xx % 2]]
        fmt = lytro.RawFormat(
            8,
            8,
            16,
            "big",
            dict.fromkeys(("r", "gr", "gb", "b"), 0),
            dict.fromkeys(("r", "gr", "gb", "b"), 65535),
            bayer,
        )
        out, _black, _span = lf.demosaic(mosaic, fmt)
        np.testing.assert_array_equal(out[3, 3], rgb)


@pytest.mark.slow
def test_scene_engine_light_field_end_to_end():
    """A 'flying' scene from the scene engine: views, and refocus vs its exact defocus."""
    from hdfd_cli.synth import scenes

    spec = lfsim.camera_spec("ILLUM")
    plan = lfsim.plan_capture(spec, lenslets=(90, 80))
    h, w = plan.lf_hw
    config = scenes.SceneConfig("flying", w, h, disparity_min_px=2.0, disparity_max_px=30.0)
    scene = scenes.make_scene(3, config)
    spacing = 0.015  # baselines per view: per-view disparities 0.03 … 0.45 px
    gt = scenes.render_lightfield(scene, spec.n_views, spacing)
    raw, white = lfsim.render_capture(gt, spec, plan, seed=4)
    info = lfsim.frame_info(spec, plan)
    winfo = lfsim.frame_info(spec, plan, modulation=True)
    grid = lf.calibrate_from_white(white, winfo, info.mla)
    field = lf.decode_lightfield(lf.prepare(raw, info, white, winfo, grid), spec.n_views)
    hw = (min(h, field.views.shape[2]), min(w, field.views.shape[3]))
    c = spec.n_views // 2
    psnr = [
        _psnr(linear_to_srgb(_crop(field.views[v, u], hw)), _crop(gt[v, u], hw))
        for v in range(spec.n_views)
        for u in range(spec.n_views)
        if field.valid[v, u]
    ]
    assert min(psnr) >= 30.0
    assert _psnr(linear_to_srgb(_crop(field.views[c, c], hw)), _crop(gt[c, c], hw)) >= 32.0
    focus_px, aperture = 10.0, 6
    got = lf.refocus(field.views[:, :, : hw[0], : hw[1]], spacing * focus_px, aperture)
    exact = scenes.render_defocus_exact(scene, focus_px, aperture * spacing)[: hw[0], : hw[1]]
    assert _psnr(linear_to_srgb(_crop(got, hw)), _crop(exact, hw)) >= 30.0


@pytest.mark.parametrize("generation", ["ILLUM", "F01"])
@pytest.mark.parametrize(
    ("rotation_deg", "offset_px"), [(0.5, (0.0, 0.0)), (-0.5, (4.3, -6.1)), (0.03, (-2.2, 5.0))]
)
def test_full_sensor_rotated_lattice_decodes_97_percent(generation, rotation_deg, offset_px):
    """Full-size sensors, lattices rotated up to 0.5°: the decoded rectangle of lenslets holds
    ≥ 97 % of those inside the sensor, starts at the top-left (not mid-frame) and the decoder
    frames the metadata lattice exactly like the truth."""
    import math

    wh = (7728, 5368) if generation == "ILLUM" else (3280, 3280)
    spec = lfsim.camera_spec(generation, rotation_rad=math.radians(rotation_deg))
    plan = lfsim.plan_capture(spec, sensor_wh=wh, offset_px=offset_px)
    grid = plan.grid
    assert grid.coverage >= 0.97, grid.coverage
    k, r = np.meshgrid(np.arange(grid.n_cols), np.arange(grid.n_rows))
    x, y = grid.centres(k, r)
    m = lf.EDGE_MARGIN_PITCH * grid.pitch_px
    assert (x >= m).all() and (x <= wh[0] - 1 - m).all()
    assert (y >= m).all() and (y <= wh[1] - 1 - m).all()
    # the rectangle spans the sensor: within a few pitches of every edge
    tilt = abs(math.sin(spec.rotation_rad)) * wh[0] + 3 * grid.pitch_px
    assert x.min() < tilt and x.max() > wh[0] - tilt and y.min() < tilt and y.max() > wh[1] - tilt
    info = lfsim.frame_info(spec, plan)
    meta = lf.frame_grid(lf.grid_from_metadata(info.mla, *wh), *wh)
    err, origin = _centre_errors(grid, meta)
    assert origin == (0, 0) and err.max() < 1e-6
    assert (meta.n_rows, meta.n_cols) == (grid.n_rows, grid.n_cols)


def test_view_offset_between_grids_in_view_pixels():
    spec = lfsim.camera_spec("ILLUM")
    grid = lfsim.plan_capture(spec, lenslets=LENSLETS).grid
    x, y = grid.centres(np.array(3), np.array(2))  # 3 lenslets right, 2 rows down
    other = replace(grid, origin_xy=(float(x) + 0.3, float(y)))
    dx, dy = lf.view_offset_between(grid, other)
    assert dy == pytest.approx(2.0, abs=1e-4)
    assert dx == pytest.approx((3 + 0.3 / grid.pitch_px) / grid.width_units, abs=1e-4)
