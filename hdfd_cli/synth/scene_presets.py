"""The procedural scene families (:data:`PRESETS`): ``flying`` (textured objects over a
slanted background), ``staircase-stripes`` (horizontal bands of stepped disparity),
``repetitive`` (periodic textures) and ``thin`` (fences, sticks, rings); :func:`make_scene`
builds one from a seed and a :class:`SceneConfig`.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass

import numpy as np

from hdfd_cli.errors import InputError
from hdfd_cli.synth.layers import Layer, Scene, make_layer
from hdfd_cli.synth.shapes import SHAPE_KINDS, make_shape
from hdfd_cli.synth.textures import TEXTURE_KINDS, checkers, colourise, make_texture, stripes

log = logging.getLogger("hdfd_cli.synth.scenes")
"""Messages keep the logger name they had before the module was split."""


PRESETS = ("flying", "staircase-stripes", "repetitive", "thin")


@dataclass(frozen=True)
class SceneConfig:
    """What `make_scene` builds.

    Attributes:
        preset: one of `PRESETS`.
        width, height: frame size in px.
        disparity_min_px, disparity_max_px: every surface's disparity lies in this range.
    """

    preset: str = "flying"
    width: int = 960
    height: int = 540
    disparity_min_px: float = 2.0
    disparity_max_px: float = 96.0


def make_scene(seed: int, config: SceneConfig) -> Scene:
    """Build the preset's random scene; the same (seed, config) always gives the same scene.

    Every surface's disparity lies in [disparity_min_px, disparity_max_px] over the frame.
    """
    _check_config(config)
    key = zlib.crc32(config.preset.encode())
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), key]))
    layers = _BUILDERS[config.preset](rng, config)
    meta = {
        "preset": config.preset,
        "seed": int(seed),
        "disparity_range_px": [config.disparity_min_px, config.disparity_max_px],
        "layers": [layer.name for layer in layers],
    }
    log.debug("scene %s seed %d: %d layers", config.preset, seed, len(layers))
    return Scene(config.width, config.height, tuple(layers), meta)


def _check_config(cfg: SceneConfig) -> None:
    if cfg.preset not in PRESETS:
        raise InputError(f"scene: unknown preset {cfg.preset!r} (choose from {', '.join(PRESETS)})")
    if cfg.width < 16 or cfg.height < 16:
        raise InputError(f"scene: frame {cfg.width}x{cfg.height} is too small (min 16x16)")
    if not 0.0 <= cfg.disparity_min_px < cfg.disparity_max_px:
        raise InputError(
            f"scene: need 0 ≤ disparity_min_px < disparity_max_px, "
            f"got {cfg.disparity_min_px}, {cfg.disparity_max_px}"
        )


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(2**63))


def _margin_px(cfg: SceneConfig) -> int:
    """Raster margin around the frame: the right view looks up to d_max px past the edge."""
    return int(np.ceil(cfg.disparity_max_px)) + 8


def _random_plane(
    rng, box, lo: float, hi: float, tilt: float, max_slope: float = 0.15
) -> tuple[float, float, float]:
    """A plane whose disparity stays in [lo, hi] over box ``(x0, y0, x1, y1)``.

    ``tilt`` in [0, 1] is the fraction of the available head-room used by the slant; the
    slope is at most ``max_slope`` px of disparity per px (so views rarely fore-shorten much).
    """
    x0, y0, x1, y1 = box
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    hw, hh = max((x1 - x0) / 2.0, 1.0), max((y1 - y0) / 2.0, 1.0)
    dc = rng.uniform(lo, hi)
    room = tilt * min(dc - lo, hi - dc)
    share = rng.uniform()
    gx = rng.choice([-1.0, 1.0]) * share * room / hw
    gy = rng.choice([-1.0, 1.0]) * (1.0 - share) * room / hh
    shrink = min(1.0, max_slope / max(abs(gx), abs(gy), 1e-12))
    gx, gy = gx * shrink, gy * shrink
    return gx, gy, dc - gx * cx - gy * cy


def _background(rng, cfg: SceneConfig, texture: np.ndarray | str, lo: float, hi: float) -> Layer:
    """A slanted plane covering the frame plus margin, disparity in [lo, hi]."""
    m = _margin_px(cfg)
    h, w = cfg.height + 2 * m, cfg.width + 2 * m
    tex = make_texture(texture, _seed(rng), h, w) if isinstance(texture, str) else texture
    plane = _random_plane(rng, (-m, -m, w - m - 1, h - m - 1), lo, hi, rng.uniform(0.0, 1.0))
    name = f"background:{texture if isinstance(texture, str) else 'custom'}"
    return make_layer(tex, plane, origin=(-m, -m), extend=True, name=name)


def _object(
    rng, cfg: SceneConfig, shape: str, texture, lo: float, hi: float, size=(0.04, 0.22)
) -> Layer:
    """A shaped, textured, possibly slanted plane at a random place, disparity in [lo, hi].

    ``size``: log-uniform range of the shape's radius as a fraction of the frame's short side.
    """
    short = min(cfg.width, cfg.height)
    radius = float(np.exp(rng.uniform(np.log(size[0] * short), np.log(size[1] * short))))
    cov = make_shape(shape, _seed(rng), max(radius, 4.0))
    n = cov.shape[0]
    tex = texture(rng, n, n) if callable(texture) else make_texture(texture, _seed(rng), n, n)
    x0 = rng.uniform(0, cfg.width - 1) - n // 2
    y0 = rng.uniform(0, cfg.height - 1) - n // 2
    plane = _random_plane(rng, (x0, y0, x0 + n - 1, y0 + n - 1), lo, hi, rng.uniform(0.0, 0.7))
    name = f"{shape}:{texture if isinstance(texture, str) else 'periodic'}"
    return make_layer(tex, plane, origin=(x0, y0), coverage=cov, name=name)


def _object_range(cfg: SceneConfig) -> tuple[float, float, float]:
    """(background max, object min, object max) disparities for layered presets."""
    span = cfg.disparity_max_px - cfg.disparity_min_px
    bg_hi = cfg.disparity_min_px + 0.25 * span
    return bg_hi, bg_hi + 0.02 * span, cfg.disparity_max_px


def _build_flying(rng, cfg: SceneConfig) -> list[Layer]:
    bg_hi, lo, hi = _object_range(cfg)
    layers = [_background(rng, cfg, str(rng.choice(TEXTURE_KINDS)), cfg.disparity_min_px, bg_hi)]
    for _ in range(int(rng.integers(5, 21))):
        shape, texture = str(rng.choice(SHAPE_KINDS)), str(rng.choice(TEXTURE_KINDS))
        layers.append(_object(rng, cfg, shape, texture, lo, hi))
    return layers


def _periodic_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Near-vertical stripes or checkers with an 8–24 px period (ambiguous for stereo)."""
    period = rng.uniform(8.0, 24.0)
    if rng.uniform() < 0.5:
        t = stripes(rng, h, w, rng.uniform(-0.4, 0.4), period)
    else:
        t = checkers(rng, h, w, period)
    return colourise(rng, t.astype(np.float32))


def _build_repetitive(rng, cfg: SceneConfig) -> list[Layer]:
    bg_hi, lo, hi = _object_range(cfg)
    m = _margin_px(cfg)
    bg_tex = _periodic_texture(rng, cfg.height + 2 * m, cfg.width + 2 * m)
    layers = [_background(rng, cfg, bg_tex, cfg.disparity_min_px, bg_hi)]
    for _ in range(int(rng.integers(4, 11))):
        shape = str(rng.choice(["ellipse", "polygon", "frame", "ring", "star"]))
        layers.append(_object(rng, cfg, shape, _periodic_texture, lo, hi))
    return layers


def _build_thin(rng, cfg: SceneConfig) -> list[Layer]:
    bg_hi, lo, hi = _object_range(cfg)
    bg_kind = str(rng.choice(["fractal", "noise", "glyphs"]))
    layers = [_background(rng, cfg, bg_kind, cfg.disparity_min_px, bg_hi)]
    thin = ["fence", "wheel", "stick", "ring", "frame", "glyph"]
    for i in range(int(rng.integers(6, 15))):
        shape = str(rng.choice(thin if i % 4 else ["ellipse", "polygon"]))
        texture = str(rng.choice(TEXTURE_KINDS))
        layers.append(_object(rng, cfg, shape, texture, lo, hi, size=(0.06, 0.3)))
    return layers


def _horizontal_stripes(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Stripes that vary only down the image (constant along every row), sRGB (h, w, 3)."""
    column = stripes(rng, h, 1, np.pi / 2, rng.uniform(6.0, 30.0)).astype(np.float32)
    return colourise(rng, np.broadcast_to(column, (h, w)))


def _band_coverage(y0: int, n_rows: int, top: float, bottom: float) -> np.ndarray:
    """Per-row coverage (n_rows,) of the band [top, bottom] for rows y0 … y0 + n_rows − 1."""
    y = y0 + np.arange(n_rows, dtype=np.float64)
    return np.clip(np.minimum(y + 0.5, bottom) - np.maximum(y - 0.5, top), 0.0, 1.0)


def _band_layer(rng, cfg: SceneConfig, top: float, bottom: float, plane, name: str) -> Layer:
    """A full-width horizontal band of the staircase, textured with horizontal stripes."""
    m = _margin_px(cfg)
    y0 = int(np.floor(top)) - 2
    n_rows = int(np.ceil(bottom)) + 3 - y0
    w = cfg.width + 2 * m
    cov = np.repeat(_band_coverage(y0, n_rows, top, bottom)[:, None], w, axis=1)
    tex = _horizontal_stripes(rng, n_rows, w)
    return make_layer(tex, plane, origin=(-m, y0), coverage=cov, name=name)


def _build_staircase(rng, cfg: SceneConfig) -> list[Layer]:
    """Risers (fronto-parallel) and treads (slanted in y) of a staircase seen from the front.

    The bottom step is nearest. Every riser extends down behind the nearer steps (by the raster
    margin, ≥ d_max px) so that views from other lens positions see real surfaces; all
    textures are horizontal stripes.
    """
    lo, span = cfg.disparity_min_px, cfg.disparity_max_px - cfg.disparity_min_px
    n = int(rng.integers(5, 10))
    d_far, d_near = lo + rng.uniform(0.0, 0.15) * span, lo + rng.uniform(0.7, 1.0) * span
    riser_d = d_near + (d_far - d_near) * np.arange(n) / (n - 1)
    tread_h, riser_h = _step_heights(rng, cfg.height, n, abs(riser_d[0] - riser_d[1]))
    m = _margin_px(cfg)
    bg = make_layer(
        _horizontal_stripes(rng, cfg.height + 2 * m, cfg.width + 2 * m),
        (0.0, 0.0, lo),
        origin=(-m, -m),
        extend=True,
        name="background:stripes",
    )
    layers, bottom_edge = [bg], cfg.height - 0.5
    for k in range(n):
        top = bottom_edge - riser_h if k < n - 1 else -m
        hidden_bottom = min(bottom_edge + m, cfg.height + m)  # m px of surface behind nearer steps
        layers.append(
            _band_layer(rng, cfg, top, hidden_bottom, (0.0, 0.0, riser_d[k]), f"riser{k}:stripes")
        )
        if k < n - 1:
            t_top = top - tread_h
            slope = (riser_d[k] - riser_d[k + 1]) / (top - t_top)
            plane = (0.0, slope, riser_d[k] - slope * top)
            layers.append(_band_layer(rng, cfg, t_top, top, plane, f"tread{k}:stripes"))
        bottom_edge = top - tread_h
    return layers


def _step_heights(rng, height: int, n: int, step_px: float) -> tuple[float, float]:
    """Tread and riser heights (px) of n steps filling the frame height.

    Treads are tall enough that their disparity slope is ≤ 0.3 px/px where the frame allows
    (a horizontal plane seen from a camera above it has a modest slope).
    """
    tread_h = rng.uniform(0.25, 0.45) * height / n
    tread_h = min(max(tread_h, step_px / 0.3), 0.6 * height / (n - 1))
    return tread_h, (height - (n - 1) * tread_h) / n


_BUILDERS = {
    "flying": _build_flying,
    "staircase-stripes": _build_staircase,
    "repetitive": _build_repetitive,
    "thin": _build_thin,
}
