"""Defocus renderers and shot noise: exact properties and a small scored occlusion scene."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.synth import defocus, scenes


def _texture_linear(h: int, w: int, seed: int = 3) -> np.ndarray:
    return srgb_to_linear(scenes.band_limited_texture(seed, h, w))


def _waves(seed: int, h: int, w: int) -> np.ndarray:
    """Band-limited sRGB texture: 8 plane waves per channel, 0.04–0.2 cycles/px."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    chans = []
    for _ in range(3):
        t = sum(
            np.sin(
                2 * np.pi * rng.uniform(0.04, 0.2) * (xx * np.cos(a) + yy * np.sin(a))
                + rng.uniform(0, 6.3)
            )
            for a in rng.uniform(0, np.pi, 8)
        )
        chans.append(0.5 + 0.075 * t)
    return np.clip(np.dstack(chans), 0, 1).astype(np.float32)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return 10 * math.log10(1.0 / max(float(np.mean((a - b) ** 2)), 1e-12))


@pytest.mark.parametrize("renderer", defocus.RENDERERS)
def test_plane_at_focus_is_unchanged(renderer):
    img = _texture_linear(40, 50)
    disp = np.full((40, 50), 20.0, np.float32)
    out = defocus.defocus_linear(img, disp, 20.0, 0.5, renderer)
    assert np.array_equal(out, img)


def test_in_focus_foreground_is_bit_identical_next_to_blurred_background():
    img = _texture_linear(48, 64)
    disp = np.full((48, 64), 10.0, np.float32)
    disp[:, :30] = 50.0  # near half in focus, far half blurred (r = 8 px)
    out = defocus.defocus_virtual(img, disp, 50.0, 0.2)
    assert np.array_equal(out[:, :30], img[:, :30])
    assert not np.allclose(out[:, 40:], img[:, 40:], atol=1e-3)


@pytest.mark.parametrize("radius_px", [2.5, 6.0, 11.0])
def test_single_plane_equals_disk_convolution(radius_px):
    h, w = 80, 96
    img = _texture_linear(h, w, seed=5)
    disp = np.full((h, w), 30.0, np.float32)
    out = defocus.defocus_virtual(img, disp, 20.0, radius_px / 10.0)
    ref = cv2.filter2D(img, -1, defocus.disk_kernel(radius_px), borderType=cv2.BORDER_REPLICATE)
    m = int(math.ceil(radius_px)) + 2
    assert _psnr(out[m:-m, m:-m], ref[m:-m, m:-m]) > 42.0


def test_point_light_spreads_into_a_disk_of_the_blur_radius():
    img = np.zeros((61, 61, 3), np.float32)
    img[30, 30] = 1.0
    disp = np.full((61, 61), 40.0, np.float32)
    out = defocus.defocus_virtual(img, disp, 20.0, 0.4, view_spacing_px=1.0)  # r = 8 px
    energy = out[:, :, 0]
    assert energy.sum() == pytest.approx(1.0, abs=1e-4)
    yy, xx = np.mgrid[:61, :61]
    second_moment = float((energy * ((xx - 30) ** 2 + (yy - 30) ** 2)).sum())
    assert math.sqrt(2 * second_moment) == pytest.approx(8.0, abs=0.35)  # disk: r²/2


@pytest.mark.parametrize("renderer", defocus.RENDERERS)
def test_energy_is_conserved_on_layer_indicators(renderer):
    """One-hot layer images: every output pixel's light sums to exactly one."""
    h, w = 48, 64
    disp = np.full((h, w), 8.0, np.float32)
    disp[10:38, 20:44] = 40.0
    disp[20:30, 5:15] = 25.0
    onehot = np.zeros((h, w, 3), np.float32)
    for i, value in enumerate((8.0, 25.0, 40.0)):
        onehot[disp == value, i] = 1.0
    out = defocus.defocus_linear(onehot, disp, 25.0, 0.4, renderer)
    np.testing.assert_allclose(out.sum(axis=2), 1.0, atol=1e-5)
    assert out.min() >= -1e-6


def _bar_scene(w: int, h: int, onehot: bool):
    def tex(i, seed):
        if not onehot:
            return _waves(seed, h, w)
        t = np.zeros((h, w, 3), np.float32)
        t[:, :, i] = 1.0
        return t

    cov = np.zeros((h, w), np.float32)
    cov[:, 40:60] = 1.0
    bg = scenes.make_layer(tex(0, 1), (0.0, 0.0, 8.0), extend=True)
    fg = scenes.make_layer(tex(1, 2), (0.0, 0.0, 40.0), coverage=cov)
    return scenes.scene_from_layers(w, h, [bg, fg])


def test_virtual_beats_naive_gather_at_an_in_focus_occluder():
    """Against exact light-field defocus, the z-test removes the halo naive gather leaves."""
    w, h = 128, 72
    band = np.zeros((h, w), bool)
    band[10:-10, 28:72] = True
    scores = {}
    for onehot in (False, True):
        scene = _bar_scene(w, h, onehot)
        aif, disp = scenes.render_view(scene, 0.0, 0.0)
        k = defocus.aperture_from_max_kernel(disp, 40.0, 15)
        ref = srgb_to_linear(scenes.render_defocus_exact(scene, 40.0, k, max_step_px=1.0))
        for name in ("virtual", "naive"):
            out = defocus.defocus_linear(srgb_to_linear(aif), disp, 40.0, k, name)
            if onehot:  # light given to the wrong layer
                scores[name, "attribution"] = 0.5 * np.abs(out - ref).sum(axis=2)[band].mean()
            else:
                scores[name, "psnr"] = _psnr(linear_to_srgb(out)[band], linear_to_srgb(ref)[band])
    assert scores["virtual", "psnr"] > 38.0
    assert scores["virtual", "attribution"] < 0.005
    assert scores["naive", "attribution"] > 0.03


def _hidden_background_scene(w: int, h: int, kind: str):
    """A background (ramp or band-limited noise) at d = 8 behind a 20 px bar at d = 40."""
    if kind == "ramp":
        t = 0.2 + 0.6 * np.mgrid[0:h, 0:w][1].astype(np.float32) / w
        background = np.dstack([t, 1 - t, np.full_like(t, 0.5)])
    else:
        background = scenes.band_limited_texture(3, h, w, sigma_px=3.0)
    cov = np.zeros((h, w), np.float32)
    cov[:, 50:70] = 1.0
    bg = scenes.make_layer(background, (0.0, 0.0, 8.0), extend=True)
    fg = scenes.make_layer(scenes.band_limited_texture(5, h, w), (0.0, 0.0, 40.0), coverage=cov)
    return scenes.scene_from_layers(w, h, [bg, fg])


@pytest.mark.parametrize(
    ("kind", "focus", "min_psnr"),
    [("ramp", 40.0, 50.0), ("noise", 40.0, 38.0), ("noise", 8.0, 39.0)],
)
def test_hidden_background_is_continued_behind_the_occluder(kind, focus, min_psnr):
    """Disocclusions show the background continued from its visible texture, not a flat mean.

    (A local-mean fill reaches 44.5 / 34.5 / 36.6 dB here.)
    """
    w, h = 128, 72
    scene = _hidden_background_scene(w, h, kind)
    aif, disp = scenes.render_view(scene, 0.0, 0.0)
    k = defocus.aperture_from_max_kernel(disp, focus, 15)
    ref = scenes.render_defocus_exact(scene, focus, k, max_step_px=1.0)
    out = linear_to_srgb(
        np.clip(defocus.defocus_virtual(srgb_to_linear(aif), disp, focus, k), 0, 1)
    )
    band = np.zeros((h, w), bool)
    band[10:-10, 38:82] = True
    assert _psnr(out[band], ref[band]) > min_psnr


def test_mixed_edge_pixels_are_not_continued_into_the_hidden_background():
    """An anti-aliased silhouette pixel (part occluder colour) is no evidence for the surface
    behind: with one-hot layer colours, little light goes to the wrong layer (0.031 when such
    pixels are extrapolated)."""
    w, h = 128, 72
    cov = np.zeros((h, w), np.float32)
    cov[:, 51:69] = 1.0
    cov[:, 50], cov[:, 69] = 0.4, 0.3
    layers = []
    for i, (d, c) in enumerate(((8.0, None), (40.0, cov))):
        onehot = np.zeros((h, w, 3), np.float32)
        onehot[:, :, i] = 1.0
        layers.append(scenes.make_layer(onehot, (0.0, 0.0, d), extend=c is None, coverage=c))
    scene = scenes.scene_from_layers(w, h, layers)
    aif, disp = scenes.render_view(scene, 0.0, 0.0)
    k = defocus.aperture_from_max_kernel(disp, 40.0, 15)
    ref = srgb_to_linear(scenes.render_defocus_exact(scene, 40.0, k, max_step_px=1.0))
    out = defocus.defocus_virtual(srgb_to_linear(aif), disp, 40.0, k)
    wrong_light = 0.5 * np.abs(out - ref).sum(axis=2)[10:-10, 38:82].mean()
    assert wrong_light < 0.025


def test_render_depends_on_disparity_relative_to_focus_only_negative_values_included():
    img = _texture_linear(48, 64)
    disp = np.full((48, 64), 4.0, np.float32)
    disp[10:38, 20:44] = 30.0
    disp[20:30, 5:15] = 17.5
    out = defocus.defocus_virtual(img, disp, 17.5, 0.3)
    shifted = defocus.defocus_virtual(img, disp - 40.0, 17.5 - 40.0, 0.3)  # all negative
    assert np.array_equal(out, shifted)


def test_aperture_from_max_kernel():
    disp = np.array([[10.0, 30.0], [np.inf, 20.0]], np.float32)
    assert defocus.aperture_from_max_kernel(disp, 15.0, 23) == pytest.approx(11.0 / 15.0)
    with pytest.raises(InputError):
        defocus.aperture_from_max_kernel(np.full((2, 2), 5.0), 5.0, 9)


def test_lens_grid_weights_and_disk_kernel():
    offsets, weights, g = defocus.lens_grid(11.0, 3.0)
    assert weights.sum() == pytest.approx(1.0)
    assert g * 11.0 <= 3.0 + 1e-9
    assert (np.hypot(offsets[:, 0], offsets[:, 1]) <= 1.0 + 1e-9).all()
    # second moment of the unit disk is 1/4 per axis
    assert (weights * offsets[:, 0] ** 2).sum() == pytest.approx(0.25, abs=0.01)
    assert defocus.disk_kernel(0.3).shape == (1, 1)
    assert defocus.disk_kernel(4.0).sum() == pytest.approx(1.0)


def test_bad_inputs_are_refused():
    img = np.zeros((4, 4, 3), np.float32)
    with pytest.raises(InputError):
        defocus.defocus_virtual(img, np.full((4, 5), 1.0), 1.0, 1.0)
    d = np.full((4, 4), 1.0, np.float32)
    d[0, 0] = np.nan
    with pytest.raises(InputError):
        defocus.defocus_virtual(img, d, 1.0, 1.0)
    with pytest.raises(InputError):
        defocus.defocus_linear(img, np.ones((4, 4)), 1.0, 1.0, renderer="nope")


def test_poisson_noise_is_seeded_and_has_shot_noise_variance():
    x = np.full((200, 200, 3), 0.25, np.float32)
    a = defocus.add_poisson_noise(x, 1000.0, np.random.default_rng(7))
    b = defocus.add_poisson_noise(x, 1000.0, np.random.default_rng(7))
    c = defocus.add_poisson_noise(x, 1000.0, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.mean() == pytest.approx(0.25, abs=2e-3)
    assert a.var() == pytest.approx(0.25 / 1000.0, rel=0.05)
    with pytest.raises(InputError):
        defocus.add_poisson_noise(x, 0.0, np.random.default_rng(0))


@pytest.mark.parametrize("mean_photons", [3.0, 19.5, 20.0, 45.0, 400.0, 2500.0])
def test_shot_noise_matches_poisson_moments_on_both_sides_of_the_exact_split(mean_photons):
    """Exact draws below 20 photons, skew-corrected normal above: Poisson mean/var/skewness."""
    peak = 3000.0
    x = np.full((400, 500, 1), mean_photons / peak, np.float32)
    counts = np.rint(defocus.add_poisson_noise(x, peak, np.random.default_rng(11)) * peak)
    n, mu = counts.size, mean_photons
    assert np.allclose(counts, np.round(counts))  # whole photons
    assert abs(counts.mean() - mu) < 4 * math.sqrt(mu / n)
    var = counts.var()
    assert abs(var / mu - 1.0) < 4 * math.sqrt((2.0 + 1.0 / mu) / n) + 0.01
    skew = float(((counts - counts.mean()) ** 3).mean() / var**1.5)
    assert abs(skew - 1.0 / math.sqrt(mu)) < 4 * math.sqrt(6.0 / n) + 0.01


def _hard_stripe_edge_scene(w: int, h: int, edge: float, shared: bool):
    """Issue 15: a far step (d = 27, hard horizontal stripes, period 12 px, light just above
    the edge, dark just below it) continuing behind an in-focus near step (d = 40) whose top
    edge is at row ``edge``; ``shared``: the near step carries the same stripes."""
    m = 40
    dark, light = np.array([0.05, 0.06, 0.07]), np.array([0.55, 0.60, 0.50])

    def stripes(y0: int, n: int, period: float, phase: float, c0, c1):
        y = np.arange(n, dtype=np.float64) + y0 - edge + phase
        wave = ((y % period) < period / 2).astype(np.float64)[:, None]
        rows = c0 + wave * (c1 - c0)
        return np.repeat(rows[:, None, :], w + 2 * m, axis=1).astype(np.float32)

    def step(top, bottom, d, tex):
        y0 = -m if top is None else int(math.floor(top)) - 2
        n = int(math.ceil(bottom)) + 3 - y0
        y = y0 + np.arange(n, dtype=np.float64)
        cov = np.clip(
            np.minimum(y + 0.5, bottom) - np.maximum(y - 0.5, -1e9 if top is None else top),
            0.0,
            1.0,
        )
        cov = np.repeat(cov[:, None], w + 2 * m, axis=1).astype(np.float32)
        return scenes.make_layer(tex(y0, n), (0.0, 0.0, d), origin=(-m, y0), coverage=cov)

    def far(y0, n):
        return stripes(y0, n, 12.0, 6.0, dark, light)

    def near(y0, n):
        return far(y0, n) if shared else stripes(y0, n, 9.0, 0.0, light, dark)

    return scenes.scene_from_layers(
        w, h, [step(None, edge + m, 27.0, far), step(edge, h + m, 40.0, near)]
    )


@pytest.mark.parametrize("shared", [False, True])
def test_hidden_stripes_behind_an_in_focus_edge_are_not_extrapolated(shared):
    """A hard-edged stripe staircase with the near step in focus: in the blurred far step's
    rows above the edge, the virtual renderer is no worse than naive gather − 0.5 dB (with
    shared stripes naive gather is exact there, and the virtual renderer must reach 40 dB).

    (Kriging with the correlation pooled over x and y — stripes are constant along x, so the
    texture looks smooth — continued the light stripe far behind the edge: 30.0 / 37.6 dB
    against naive gather's 35.1 / exact; with the correlation along y, 47.1 / 46.9 dB.)
    """
    w, h, edge = 120, 80, 44.5
    scene = _hard_stripe_edge_scene(w, h, edge, shared)
    aif, disp = scenes.render_view(scene, 0.0, 0.0)
    k = defocus.aperture_from_max_kernel(disp, 40.0, 23)
    ref = scenes.render_defocus_exact(scene, 40.0, k, max_step_px=1.0)
    band = np.zeros((h, w), bool)
    band[int(edge) - 12 : int(edge) + 1, 13:-13] = True  # the far step's rows within r_max + 1
    score = {}
    for name in ("virtual", "naive"):
        out = defocus.defocus_linear(srgb_to_linear(aif), disp, 40.0, k, name)
        score[name] = _psnr(linear_to_srgb(np.clip(out, 0, 1))[band], ref[band])
    assert score["virtual"] >= min(score["naive"] - 0.5, 40.0), score
