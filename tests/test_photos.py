"""The world preset's photographic textures: real photographs, never the validation pair,
deterministic per seed."""

from __future__ import annotations

import builtins

import numpy as np
import pytest

from hdfd_cli.errors import InputError
from hdfd_cli.synth import photos
from hdfd_cli.synth.scene_presets import SceneConfig, make_scene
from hdfd_cli.synth.scene_render import render_view


def test_photo_textures_are_real_crops_and_deterministic():
    a = photos.photo_texture(np.random.default_rng(4), 64, 96)
    b = photos.photo_texture(np.random.default_rng(4), 64, 96)
    assert a.shape == (64, 96, 3) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert a.min() >= 0.0 and a.max() <= 1.0 and a.std() > 0.005
    # photographs are 1/f-like: far more power at low than at high spatial frequencies
    spectrum = np.abs(np.fft.fft2(a.mean(axis=2) - a.mean()))
    low, high = spectrum[1:6, 1:6].mean(), spectrum[20:40, 30:60].mean()
    assert low > 3 * high


def test_the_validation_photographs_are_never_textures():
    assert "stereo_motorcycle" not in photos.PHOTOS
    with pytest.raises(InputError, match="not one of the usable"):
        photos._photo("stereo_motorcycle")


def test_world_scenes_use_photographs_and_keep_their_range():
    config = SceneConfig(
        preset="world", width=480, height=96, disparity_min_px=0.5, disparity_max_px=16.0
    )
    names = []
    for seed in range(6):
        scene = make_scene(seed, config)
        names += [layer.name for layer in scene.layers]
        left, disparity = render_view(scene, 0.0, 0.0)[:2]
        assert left.shape == (96, 480, 3)
        assert np.nanmin(disparity) >= 0.5 - 1e-3 and np.nanmax(disparity) <= 16.0 + 1e-3
    assert any(n.endswith(":world") for n in names) and any(n.startswith("ground") for n in names)
    again = make_scene(3, config)
    assert [layer.name for layer in again.layers] == [
        layer.name for layer in make_scene(3, config).layers
    ]


def test_without_scikit_image_the_world_preset_says_what_it_needs(monkeypatch):
    photos._photo.cache_clear()
    real_import = builtins.__import__

    def no_skimage(name, *args, **kwargs):
        if name.startswith("skimage"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_skimage)
    with pytest.raises(InputError, match="need scikit-image"):
        photos.photo_texture(np.random.default_rng(0), 8, 8)
    photos._photo.cache_clear()
