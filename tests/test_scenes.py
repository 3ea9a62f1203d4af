"""Tests of the procedural scene engine: geometry of the views, exact defocus, presets."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.synth import scene_render, scenes


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10.0 * np.log10(np.mean((np.asarray(a, np.float64) - b) ** 2)))


def disk_kernel(radius_px: float, supersample: int = 16) -> np.ndarray:
    """Disk of radius_px, each tap = fraction of its pixel cell inside the disk (anti-aliased)."""
    n = int(np.ceil(radius_px + 1))
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    pos = (np.arange(-n, n + 1)[:, None] + off[None, :]).ravel()
    inside = (pos[None, :] ** 2 + pos[:, None] ** 2) <= radius_px**2
    k = inside.reshape(2 * n + 1, supersample, 2 * n + 1, supersample).mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


def blur_like_a_lens(image_srgb: np.ndarray, radius_px: float) -> np.ndarray:
    """The image convolved (in linear light) with the disk of the given radius."""
    lin = srgb_to_linear(image_srgb)
    out = cv2.filter2D(lin, -1, disk_kernel(radius_px), borderType=cv2.BORDER_REFLECT_101)
    return linear_to_srgb(out)


def occluder_scene(d_back: float = 4.0, d_front: float = 12.0, width: int = 160, height: int = 96):
    """Integer-disparity background plus a hard-edged square occluder at integer disparity."""
    back = scenes.band_limited_texture(1, height + 40, width + 40)
    background = scenes.make_layer(back, (0.0, 0.0, d_back), origin=(-20, -20), extend=True)
    front_tex = scenes.make_texture("checkers", 2, 50, 50)
    cov = np.zeros((50, 50), np.float32)
    cov[3:-3, 3:-3] = 1.0
    occluder = scenes.make_layer(front_tex, (0.0, 0.0, d_front), origin=(60, 20), coverage=cov)
    return scenes.scene_from_layers(width, height, [occluder, background])


# --- stereo geometry -----------------------------------------------------------------------


def test_right_view_is_left_view_shifted_by_disparity_exact():
    scene = occluder_scene()
    views = scenes.render_stereo(scene)
    h, w = views.disparity_right.shape
    ys, xs = np.mgrid[0:h, 0:w]
    d_r = views.disparity_right.astype(int)
    assert np.array_equal(d_r, views.disparity_right)  # integer disparities in this scene
    x_left = xs + d_r
    inside = x_left < w
    same = np.zeros_like(inside)
    same[inside] = views.disparity_left[ys[inside], x_left[inside]] == d_r[inside]
    assert same.mean() > 0.8
    diff = np.abs(views.right[same] - views.left[ys[same], x_left[same]])
    assert diff.max() < 1e-5
    # the occluder moved 12 px and the background 4 px: the pair is not a global shift
    assert set(np.unique(d_r)) == {4, 12}


def test_right_view_matches_warped_left_in_a_random_scene():
    cfg = scenes.SceneConfig(width=320, height=180, disparity_min_px=2, disparity_max_px=40)
    views = scenes.render_stereo(scenes.make_scene(7, cfg))
    h, w = views.disparity_right.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    map_x = xs + views.disparity_right
    warped = cv2.remap(views.left, map_x, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    d_back = cv2.remap(views.disparity_left, map_x, ys, cv2.INTER_NEAREST)
    both = (np.abs(d_back - views.disparity_right) < 0.05) & (map_x < w - 2)
    edges = _disparity_edges(views.disparity_left) | _disparity_edges(views.disparity_right)
    valid = both & ~edges
    assert valid.mean() > 0.3
    err = np.abs(warped - views.right)[valid]
    assert err.mean() < 0.004
    assert np.percentile(err, 95) < 0.02
    # control: one pixel of disparity error is clearly visible
    wrong = cv2.remap(views.left, map_x + 1, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    assert np.abs(wrong - views.right)[valid].mean() > 5 * err.mean()


def _disparity_edges(disp: np.ndarray, grow_px: int = 3) -> np.ndarray:
    gy, gx = np.gradient(disp)
    edges = ((np.abs(gx) + np.abs(gy)) > 0.5).astype(np.uint8)
    return cv2.dilate(edges, np.ones((2 * grow_px + 1,) * 2, np.uint8)) > 0


def test_occlusion_mask_means_hidden_in_the_right_view():
    scene = occluder_scene()
    views = scenes.render_stereo(scene)
    occ = views.occlusion_left
    h, w = occ.shape
    ys, xs = np.mgrid[0:h, 0:w]
    x_right = xs - views.disparity_left.astype(int)
    in_frame = x_right >= 0
    seen = np.zeros_like(occ)
    seen[in_frame] = (
        views.disparity_right[ys[in_frame], x_right[in_frame]] == views.disparity_left[in_frame]
    )
    assert np.array_equal(occ, ~seen)
    # background strip left of the occluder (x = 63…106): 8 px wide (12 − 4), plus the left
    # frame border (x − 4 < 0)
    assert occ[40, 55:63].all() and not occ[40, 53:55].any() and not occ[40, 63:107].any()
    assert occ[40, :4].all()


# --- light field -----------------------------------------------------------------------------


def test_lightfield_central_view_is_the_left_view():
    cfg = scenes.SceneConfig(width=200, height=120, disparity_min_px=2, disparity_max_px=30)
    scene = scenes.make_scene(3, cfg)
    lf = scenes.render_lightfield(scene, 3, 0.25)
    left, _ = scenes.render_view(scene, 0.0, 0.0)
    assert lf.shape == (3, 3, 120, 200, 3)
    assert np.array_equal(lf[1, 1], left)
    corner, _ = scenes.render_view(scene, -0.25, 0.25)  # view (v=2, u=0)
    assert np.array_equal(lf[2, 0], corner)
    assert not np.allclose(lf[2, 0], left)


def test_view_offset_moves_points_by_offset_times_disparity():
    tex = scenes.band_limited_texture(5, 80, 120)
    scene = scenes.plane_scene(tex, disparity_px=6.0)
    left, _ = scenes.render_view(scene, 0.0, 0.0)
    down, disp = scenes.render_view(scene, 0.0, 0.5)  # y' = y − 0.5·6 = y − 3
    assert np.allclose(disp, 6.0)
    assert np.abs(down[:-3] - left[3:]).max() < 1e-5


# --- exact defocus ---------------------------------------------------------------------------


@pytest.mark.parametrize(("disparity", "focus", "K"), [(20.0, 10.0, 0.5), (4.0, 16.0, 0.25)])
def test_defocus_of_a_plane_is_the_disk_convolution(disparity, focus, K):
    tex = scenes.band_limited_texture(11, 120, 160, sigma_px=2.5)
    out = scenes.render_defocus_exact(scenes.plane_scene(tex, disparity), focus, K)
    radius = K * abs(disparity - focus)
    b = int(np.ceil(radius)) + 3
    crop = (slice(b, -b), slice(b, -b))
    score = psnr(out[crop], blur_like_a_lens(tex, radius)[crop])
    assert score > 45.0
    # the test discriminates: a disk 1 px too large or too small scores far lower
    assert psnr(out[crop], blur_like_a_lens(tex, radius + 1.0)[crop]) < score - 8.0
    assert psnr(out[crop], blur_like_a_lens(tex, radius - 1.0)[crop]) < score - 8.0


def test_plane_at_focus_disparity_is_unchanged():
    tex = scenes.band_limited_texture(2, 64, 96)
    scene = scenes.plane_scene(tex, 9.0, slope_x=0.0)
    out = scenes.render_defocus_exact(scene, 9.0, K=2.0)
    assert np.abs(out - tex).max() < 1e-5


def test_in_focus_background_stays_sharp_beside_a_blurred_occluder():
    scene = occluder_scene(d_back=4.0, d_front=12.0)
    left, _ = scenes.render_view(scene, 0.0, 0.0)
    out = scenes.render_defocus_exact(scene, 4.0, K=0.5)  # occluder blur radius 4 px
    far = np.ones(left.shape[:2], bool)
    far[20 - 8 : 70 + 8, 60 - 8 : 110 + 8] = False  # occluder box grown by 4 px + margin
    assert np.abs(out[far] - left[far]).max() < 1e-4
    assert np.abs(out[~far] - left[~far]).max() > 0.05


def test_blur_is_symmetric_in_front_of_and_behind_focus():
    tex = scenes.band_limited_texture(4, 96, 128)
    behind = scenes.render_defocus_exact(scenes.plane_scene(tex, 6.0), 10.0, 1.0)
    front = scenes.render_defocus_exact(scenes.plane_scene(tex, 14.0), 10.0, 1.0)
    assert psnr(behind[8:-8, 8:-8], front[8:-8, 8:-8]) > 55.0


def test_lens_samples_cover_the_disk_finely_enough():
    pos, w = scenes.lens_samples(aperture_radius=0.4, max_shift_px=25.0, max_step_px=0.5)
    assert np.isclose(w.sum(), 1.0)
    step = np.diff(np.unique(pos[:, 0])).max()
    assert step * 25.0 <= 0.5 + 1e-9
    assert np.hypot(pos[:, 0], pos[:, 1]).max() <= 0.4 + step
    # about π·(2·r_max/0.5)²/4 samples for r_max = 10 px
    assert abs(len(w) - np.pi * 20**2) / (np.pi * 20**2) < 0.1
    assert np.allclose((pos * w[:, None]).sum(axis=0), 0.0, atol=1e-12)


# --- procedural presets ----------------------------------------------------------------------


def test_same_seed_gives_identical_arrays_and_other_seeds_differ():
    cfg = scenes.SceneConfig(width=240, height=136)
    a = scenes.render_stereo(scenes.make_scene(42, cfg))
    b = scenes.render_stereo(scenes.make_scene(42, cfg))
    c = scenes.render_stereo(scenes.make_scene(43, cfg))
    for name in ("left", "right", "disparity_left", "disparity_right", "occlusion_left"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True)
    assert not np.array_equal(a.left, c.left)


@pytest.mark.parametrize("preset", scenes.PRESETS)
@pytest.mark.parametrize(
    "cfg_args", [{}, {"width": 320, "height": 180, "disparity_min_px": 5, "disparity_max_px": 30}]
)
def test_every_preset_renders_disparities_inside_the_range(preset, cfg_args):
    cfg = scenes.SceneConfig(preset=preset, **cfg_args)
    views = scenes.render_stereo(scenes.make_scene(1, cfg))
    assert views.left.shape == (cfg.height, cfg.width, 3) and views.left.dtype == np.float32
    assert views.occlusion_left.dtype == bool
    for disp in (views.disparity_left, views.disparity_right):
        assert disp.dtype == np.float32 and np.isfinite(disp).all()
        assert disp.min() >= cfg.disparity_min_px - 1e-3
        assert disp.max() <= cfg.disparity_max_px + 1e-3
    spread = views.disparity_left.max() - views.disparity_left.min()
    assert spread > 0.3 * (cfg.disparity_max_px - cfg.disparity_min_px)
    assert views.left.min() >= 0.0 and views.left.max() <= 1.0


def test_staircase_is_textured_only_along_columns():
    cfg = scenes.SceneConfig(preset="staircase-stripes", width=320, height=180)
    views = scenes.render_stereo(scenes.make_scene(5, cfg))
    assert np.ptp(views.left, axis=1).max() < 1e-5  # every row constant: stereo is ambiguous
    assert np.ptp(views.disparity_left, axis=1).max() < 1e-4
    steps = np.unique(np.round(views.disparity_left[:, 0], 3)).size
    assert steps > 20  # risers and slanted treads
    assert np.all(np.diff(views.disparity_left[:, 0]) >= -1e-4)  # nearer towards the bottom


def test_flying_scene_has_many_objects_and_varied_shapes():
    scene = scenes.make_scene(0, scenes.SceneConfig())
    objects = [layer for layer in scene.layers if not layer.extend]
    assert 5 <= len(objects) <= 20
    assert len({layer.name.split(":")[0] for layer in objects}) >= 3


@pytest.mark.parametrize("kind", scenes.SHAPE_KINDS)
def test_shapes_fit_their_raster_and_holes_are_empty(kind):
    cov = scenes.make_shape(kind, 3, 30.0)
    assert cov.shape[0] == cov.shape[1] and cov.dtype == np.float32
    assert cov.max() == pytest.approx(1.0) and cov.min() >= 0.0
    assert cov[:2].max() == 0 and cov[-2:].max() == 0 and cov[:, :2].max() == 0
    if kind in ("ring", "frame"):
        c = cov.shape[0] // 2
        assert cov[c - 2 : c + 3, c - 2 : c + 3].max() == 0.0


@pytest.mark.parametrize("kind", scenes.TEXTURE_KINDS)
def test_textures_are_deterministic_and_in_range(kind):
    a = scenes.make_texture(kind, 9, 64, 80)
    assert a.shape == (64, 80, 3) and a.dtype == np.float32
    assert np.array_equal(a, scenes.make_texture(kind, 9, 64, 80))
    assert a.min() >= 0.0 and a.max() <= 1.0 and a.std() > 0.02


def test_bad_configs_are_refused():
    with pytest.raises(InputError, match="preset"):
        scenes.make_scene(0, scenes.SceneConfig(preset="nope"))
    with pytest.raises(InputError, match="disparity"):
        scenes.make_scene(0, scenes.SceneConfig(disparity_min_px=50, disparity_max_px=10))


def test_crossing_slanted_planes_show_the_nearer_one_everywhere():
    w, h = 120, 80
    tex_a = scenes.band_limited_texture(1, h + 40, w + 40)
    tex_b = scenes.make_texture("stripes", 2, h + 40, w + 40)
    a = scenes.make_layer(tex_a, (0.1, 0.0, 5.0), origin=(-20, -20), extend=True)
    b = scenes.make_layer(tex_b, (-0.1, 0.02, 17.0), origin=(-20, -20))
    scene = scenes.scene_from_layers(w, h, [a, b])
    for offset in ((0.0, 0.0), (1.0, 0.0), (0.3, -0.4)):
        _, disp = scenes.render_view(scene, *offset)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        # plane a·x + b·y + c seen from offset o: D = (a·x' + b·y' + c) / (1 − a·ox − b·oy)
        d_a = (0.1 * xs + 5.0) / (1 - 0.1 * offset[0])
        d_b = (-0.1 * xs + 0.02 * ys + 17.0) / (1 + 0.1 * offset[0] - 0.02 * offset[1])
        assert np.abs(disp - np.maximum(d_a, d_b)).max() < 1e-3


def test_uniform_grey_world_stays_uniform_under_exact_defocus():
    cfg = scenes.SceneConfig(width=160, height=96, disparity_min_px=2, disparity_max_px=30)
    textured = scenes.make_scene(4, cfg)
    grey = [
        scenes.make_layer(
            np.full(layer.texture_linear.shape, 0.6, np.float32),
            layer.plane,
            layer.origin,
            layer.coverage,
            layer.extend,
            layer.name,
        )
        for layer in textured.layers
    ]
    scene = scenes.scene_from_layers(cfg.width, cfg.height, grey)
    out = scenes.render_defocus_exact(scene, 16.0, K=0.25, max_step_px=1.0)
    assert np.abs(out - 0.6).max() < 1e-4  # no holes, no dark or bright silhouettes


@pytest.mark.parametrize("preset", scenes.PRESETS)
def test_small_frames_never_fold_a_plane_in_the_stereo_views(preset):
    """Every layer of the presets faces both stereo views, even in tiny frames."""
    for seed in range(6):
        scene = scenes.make_scene(seed, scenes.SceneConfig(preset=preset, width=48, height=32))
        faces = scene_render._faces_view
        assert all(faces(layer, ox, 0.0) for layer in scene.layers for ox in (0, 1))


def test_steep_staircase_treads_are_culled_not_refused_in_far_lens_views():
    """At 64x32 the staircase's treads are steep (|b| up to ~5 px/px); lens positions that see
    them edge-on or from behind skip them (the risers behind show) instead of failing."""
    scene = scenes.make_scene(
        0, scenes.SceneConfig(preset="staircase-stripes", width=64, height=32)
    )
    assert not all(scene_render._faces_view(layer, 0.0, 0.25) for layer in scene.layers)
    _, disp = scenes.render_view(scene, 0.0, 0.0)
    focus = float(np.nanmean(disp))
    k = 11.0 / max(np.nanmax(disp) - focus, focus - np.nanmin(disp))
    out = scenes.render_defocus_exact(scene, focus, k, max_step_px=2.0)
    assert np.isfinite(out).all() and out.min() > 0.1  # no black holes where treads are culled
