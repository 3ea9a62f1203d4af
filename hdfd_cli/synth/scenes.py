"""Procedural layered scenes and their exact rendering (stereo, light fields, exact defocus).

A `Scene` is a stack of planar layers. Layer ``L`` has a disparity plane
``d(x, y) = a·x + b·y + c`` (px, as a function of left-view pixel position; exact for planes
under perspective), a texture and a coverage mask (shape, holes, thin parts), both stored as
rasters in the layer's own coordinates: texel ``(i, j)`` is the surface point seen at left-view
pixel ``(x0 + j, y0 + i)``. Pixel centres are at integer coordinates.

A pinhole view of the left camera moved by ``(ox, oy)`` baselines shows the surface point of
disparity ``d`` at ``(x − ox·d, y − oy·d)``; offset ``(1, 0)`` is the right camera. For a planar
layer this map is affine, so every view of a layer is an affine warp of its rasters, solved in
closed form and resampled with `cv2.warpAffine` (bilinear, from rasters kept 2x upsampled by
a texel-aligned cubic filter: the left view reproduces the texture exactly, and the exact
defocus of a band-limited plane matches the disk convolution at 68–80 dB PSNR). Views are
composited with
nearest-surface visibility: layers are painted far to near with a per-pixel z-test against the
analytic disparity of the layer; the colour is anti-aliased by the layer's fractional coverage
and the disparity is that of the nearest layer covering the pixel centre (coverage ≥ 0.5).

Exact defocus averages (in linear light) views over a disk aperture of radius ``K`` baselines,
refocused so that ``d = d_f`` is still; lens samples lie on a square grid fine enough that
neighbouring views shift by at most ``max_step_px`` and are weighted by their cell's area inside
the disk. This is light-field integration, so visibility and hidden surfaces are exact.

Anti-aliasing: coverage masks are drawn at 4x and area-averaged; generated textures are
smooth (noise is low-passed, stripes/checkers have edges ≥ ~1.5 px wide, glyphs are drawn
anti-aliased and lightly blurred). A view is one sample per pixel of these (no further
supersampling). Rasters beyond a background's border are mirrored; the default margin
(d_max + 8 px) keeps stereo views inside the generated texture.

Shapes: images ``(H, W, 3)`` float32 RGB in [0, 1] (sRGB-encoded unless named ``linear``),
disparities ``(H, W)`` float32 px.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError

log = logging.getLogger(__name__)

PRESETS = ("flying", "staircase-stripes", "repetitive", "thin")
TEXTURE_KINDS = ("noise", "fractal", "stripes", "checkers", "glyphs")
SHAPE_KINDS = ("ellipse", "polygon", "star", "ring", "frame", "fence", "wheel", "stick", "glyph")

_WARP_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
_OVERSAMPLE = 2  # rasters are kept 2x upsampled (bicubic, texel-aligned) and warped bilinearly
_PAD_PX = 3  # empty texels around every object raster (cubic support + margin)
_SUPERSAMPLE = 4  # coverage masks are drawn at 4x and area-averaged


# ----------------------------------------------------------------------------------------------
# Data types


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


@dataclass(frozen=True, eq=False)
class Layer:
    """One planar textured surface.

    Attributes:
        plane: ``(a, b, c)`` with disparity ``d(x, y) = a·x + b·y + c`` px at left pixel (x, y).
        origin: left-view position ``(x0, y0)`` of texel (0, 0).
        texture_linear: ``(h, w, 3)`` float32 linear RGB in [0, 1].
        coverage: ``(h, w)`` float32 in [0, 1] (1 = surface present; fractional at edges).
        extend: True to repeat the rasters by reflection beyond their border (backgrounds);
            False for objects (nothing outside the raster).
        name: free text for logs and metadata.
    """

    plane: tuple[float, float, float]
    origin: tuple[float, float]
    texture_linear: np.ndarray
    coverage: np.ndarray
    extend: bool = False
    name: str = "layer"
    colour_os: np.ndarray = field(init=False, repr=False)
    coverage_os: np.ndarray = field(init=False, repr=False)
    opaque: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        tex = np.asarray(self.texture_linear, dtype=np.float32)
        cov = np.asarray(self.coverage, dtype=np.float32)
        if tex.ndim != 3 or tex.shape[2] != 3 or cov.shape != tex.shape[:2]:
            raise InputError(
                f"layer {self.name}: texture {tex.shape} and coverage {cov.shape} do not match"
            )
        object.__setattr__(self, "texture_linear", tex)
        object.__setattr__(self, "coverage", cov)
        object.__setattr__(self, "colour_os", _upsample(tex, self.extend))
        object.__setattr__(self, "coverage_os", _upsample(cov, self.extend))
        object.__setattr__(self, "opaque", bool(cov.min() >= 1.0))

    def disparity_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        """Disparity (px) of the layer's plane at left-view position (x, y)."""
        a, b, c = self.plane
        return a * x + b * y + c

    def corners(self) -> np.ndarray:
        """Left-view positions ``(4, 2)`` of the raster's corner texels."""
        x0, y0 = self.origin
        h, w = self.coverage.shape
        return np.array([[x0, y0], [x0 + w - 1, y0], [x0, y0 + h - 1], [x0 + w - 1, y0 + h - 1]])


def _upsample(raster: np.ndarray, extend: bool) -> np.ndarray:
    """2x upsampling that keeps texel (i, j) at (2i, 2j); result clipped to [0, 1].

    New texels are the 4-tap cubic (Catmull-Rom) midpoints ``(−1, 9, 9, −1)/16``, separably.
    Views are then resampled bilinearly from this raster: about 10x cheaper than bicubic
    warps in OpenCV, and accurate for textures band-limited below ~0.25 cycles/px.
    """
    border = cv2.BORDER_REFLECT_101 if extend else cv2.BORDER_CONSTANT
    kernel = np.array([[-1.0, 9.0, 9.0, -1.0]], np.float32) / 16.0
    out = np.ascontiguousarray(raster, dtype=np.float32)
    for axis in (1, 0):
        k = kernel if axis == 1 else kernel.T
        anchor = (1, 0) if axis == 1 else (0, 1)
        mid = cv2.filter2D(out, -1, k, anchor=anchor, borderType=border)
        n = out.shape[axis]
        shape = list(out.shape)
        shape[axis] = 2 * n - 1
        up = np.empty(shape, np.float32)
        index = [slice(None)] * out.ndim
        index[axis] = slice(0, None, 2)
        up[tuple(index)] = out
        head = [slice(None)] * out.ndim
        head[axis] = slice(0, n - 1)
        index[axis] = slice(1, None, 2)
        up[tuple(index)] = mid[tuple(head)]
        out = up
    return np.clip(out, 0.0, 1.0, out=out)


@dataclass(frozen=True, eq=False)
class Scene:
    """A frame size and its layers (kept sorted far to near for painting)."""

    width: int
    height: int
    layers: tuple[Layer, ...]
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.layers:
            raise InputError("scene: at least one layer is needed")
        order = sorted(self.layers, key=lambda layer: _layer_depth_key(layer, self))
        object.__setattr__(self, "layers", tuple(order))

    def disparity_bounds(self, margin_px: float = 0.0) -> tuple[float, float]:
        """Min and max disparity (px) any layer has inside the frame grown by margin_px."""
        lo, hi = np.inf, -np.inf
        for layer in self.layers:
            pts = _clip_corners(layer, self, margin_px)
            if pts is None:
                continue
            d = layer.disparity_at(pts[:, 0], pts[:, 1])
            lo, hi = min(lo, float(d.min())), max(hi, float(d.max()))
        return lo, hi


@dataclass(frozen=True, eq=False)
class StereoViews:
    """Rendered stereo pair.

    Attributes:
        left, right: ``(H, W, 3)`` float32 sRGB in [0, 1]; right = view at offset (1, 0).
        disparity_left, disparity_right: ``(H, W)`` float32 px, positive; x_right = x_left − d
            (for the right map: x_left = x_right + d).
        occlusion_left: ``(H, W)`` bool, True where the left pixel's surface point is hidden
            in the right view by a nearer surface or falls outside the right frame.
    """

    left: np.ndarray
    right: np.ndarray
    disparity_left: np.ndarray
    disparity_right: np.ndarray
    occlusion_left: np.ndarray


def _layer_depth_key(layer: Layer, scene: Scene) -> float:
    pts = _clip_corners(layer, scene, 0.0)
    pts = layer.corners() if pts is None else pts
    return float(layer.disparity_at(pts[:, 0].mean(), pts[:, 1].mean()))


def _clip_corners(layer: Layer, scene: Scene, margin_px: float) -> np.ndarray | None:
    """Corners of the layer's raster (or of the frame, if extended) clipped to the frame."""
    lo_x, lo_y = -margin_px, -margin_px
    hi_x, hi_y = scene.width - 1 + margin_px, scene.height - 1 + margin_px
    if layer.extend:
        x0, x1, y0, y1 = lo_x, hi_x, lo_y, hi_y
    else:
        c = layer.corners()
        x0, x1 = max(c[:, 0].min(), lo_x), min(c[:, 0].max(), hi_x)
        y0, y1 = max(c[:, 1].min(), lo_y), min(c[:, 1].max(), hi_y)
        if x0 > x1 or y0 > y1:
            return None
    return np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# Public constructors for controlled scenes


def make_layer(
    texture_srgb: np.ndarray,
    plane: tuple[float, float, float],
    origin: tuple[float, float] = (0.0, 0.0),
    coverage: np.ndarray | None = None,
    extend: bool = False,
    name: str = "layer",
) -> Layer:
    """Build a layer from an sRGB texture ``(h, w, 3)`` in [0, 1] and optional coverage ``(h, w)``.

    Args:
        texture_srgb: surface colours, texel (i, j) at left-view pixel (x0 + j, y0 + i).
        plane: ``(a, b, c)``, disparity ``a·x + b·y + c`` px.
        origin: left-view position of texel (0, 0).
        coverage: shape mask in [0, 1]; None = the whole raster.
        extend: reflect the rasters beyond their border (use for backgrounds).
        name: label.
    """
    tex = np.asarray(texture_srgb, dtype=np.float32)
    cov = np.ones(tex.shape[:2], np.float32) if coverage is None else coverage
    plane = tuple(float(v) for v in plane)
    return Layer(plane, tuple(map(float, origin)), srgb_to_linear(tex), cov, extend, name)


def plane_scene(
    texture_srgb: np.ndarray,
    disparity_px: float,
    slope_x: float = 0.0,
    slope_y: float = 0.0,
) -> Scene:
    """A single plane filling the frame; the frame is the texture's size.

    Args:
        texture_srgb: ``(H, W, 3)`` sRGB in [0, 1]; the left view shows it unchanged.
        disparity_px: disparity at pixel (0, 0).
        slope_x, slope_y: disparity change per px in x and y (0 = fronto-parallel).
    """
    h, w = texture_srgb.shape[:2]
    layer = make_layer(texture_srgb, (slope_x, slope_y, disparity_px), extend=True, name="plane")
    return Scene(w, h, (layer,), {"kind": "plane"})


def scene_from_layers(width: int, height: int, layers: list[Layer], meta: dict | None = None):
    """A scene of the given frame size from explicit layers (any order)."""
    return Scene(int(width), int(height), tuple(layers), dict(meta or {}))


# ----------------------------------------------------------------------------------------------
# Textures (sRGB float32 (h, w, 3) in [0, 1]); all deterministic from their seed


def band_limited_texture(
    seed: int, height: int, width: int, sigma_px: float = 2.5, contrast: float = 0.15
) -> np.ndarray:
    """Colour noise low-passed by a Gaussian of ``sigma_px`` (spectrum ≈ 0 above 0.25 cycles/px).

    Mean 0.5, per-channel standard deviation ``contrast``; linear in the noise (no squashing),
    so it stays band-limited. Returns ``(height, width, 3)`` float32 sRGB.
    """
    rng = np.random.default_rng(seed)
    chans = [_smooth_noise(rng, height, width, sigma_px) for _ in range(3)]
    return np.clip(0.5 + contrast * np.dstack(chans), 0.0, 1.0).astype(np.float32)


def make_texture(kind: str, seed: int, height: int, width: int) -> np.ndarray:
    """A random texture of one of `TEXTURE_KINDS`, ``(height, width, 3)`` float32 sRGB."""
    rng = np.random.default_rng(seed)
    if kind == "noise":
        t = 0.5 + 0.5 * np.tanh(0.8 * _smooth_noise(rng, height, width, rng.uniform(1.2, 6.0)))
    elif kind == "fractal":
        t = 0.5 + 0.5 * np.tanh(0.9 * _fractal_noise(rng, height, width))
    elif kind == "stripes":
        t = _stripes(rng, height, width, rng.uniform(0, np.pi))
    elif kind == "checkers":
        t = _checkers(rng, height, width)
    elif kind == "glyphs":
        t = _glyph_field(rng, height, width)
    else:
        raise InputError(f"texture: unknown kind {kind!r} (choose from {', '.join(TEXTURE_KINDS)})")
    return _colourise(rng, t.astype(np.float32))


def _smooth_noise(rng: np.random.Generator, h: int, w: int, sigma_px: float) -> np.ndarray:
    """Zero-mean unit-variance Gaussian-filtered white noise ``(h, w)`` float32."""
    step = max(1, int(sigma_px // 3))  # coarse noise is made small, filtered, then upsampled
    hs, ws = -(-h // step) + 2, -(-w // step) + 2
    n = rng.standard_normal((hs, ws)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma_px / step, borderType=cv2.BORDER_REFLECT)
    if step > 1:
        n = cv2.resize(n, (ws * step, hs * step), interpolation=cv2.INTER_CUBIC)
    n = n[:h, :w]
    return (n - n.mean()) / (n.std() + 1e-12)


def _fractal_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """1/f^beta-like noise: octaves of smooth noise from 1.2 px to ~1/4 of the raster."""
    beta = rng.uniform(0.6, 1.2)
    total = np.zeros((h, w), np.float32)
    sigma = 1.2
    while sigma < max(h, w) / 4:
        total += sigma**beta * _smooth_noise(rng, h, w, sigma)
        sigma *= 2.0
    return (total - total.mean()) / (total.std() + 1e-12)


def _grid(h: int, w: int, theta: float) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    c, s = np.cos(theta), np.sin(theta)
    return x * c + y * s, -x * s + y * c


def _stripes(
    rng: np.random.Generator, h: int, w: int, theta: float, period: float | None = None
) -> np.ndarray:
    """Soft square-wave stripes varying along direction theta (0 = along x, i.e. vertical
    stripes; pi/2 = horizontal stripes); edges ≥ ~1.5 px wide (anti-aliased)."""
    period = rng.uniform(6.0, 40.0) if period is None else period
    sharp = min(rng.uniform(0.8, 4.0), period / (1.5 * np.pi))
    u, _ = _grid(h, w, theta)
    return 0.5 + 0.5 * np.tanh(sharp * np.sin(2 * np.pi * u / period + rng.uniform(0, 6.3)))


def _checkers(rng: np.random.Generator, h: int, w: int, period: float | None = None) -> np.ndarray:
    period = rng.uniform(8.0, 48.0) if period is None else period
    sharp = min(rng.uniform(1.0, 4.0), period / (1.5 * np.pi))
    u, v = _grid(h, w, rng.uniform(0, np.pi / 2))
    su = np.tanh(sharp * np.sin(np.pi * u / (period / 2)))
    sv = np.tanh(sharp * np.sin(np.pi * v / (period / 2)))
    return 0.5 + 0.5 * su * sv


def _glyph_field(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Rows of random anti-aliased characters (text-like texture), values in [0, 1]."""
    canvas = np.zeros((h, w), np.uint8)
    scale = rng.uniform(0.35, 1.4)
    thick = int(rng.integers(1, 3))
    (_, line_h), _ = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    pitch = int(line_h * rng.uniform(1.4, 2.2)) + 2
    chars = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))
    for y in range(line_h + 1, h + line_h, pitch):
        text = "".join(rng.choice(chars, size=max(4, w // max(4, line_h // 2))))
        x = int(rng.integers(-line_h, 1))
        cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thick, cv2.LINE_AA)
    return cv2.GaussianBlur(canvas.astype(np.float32) / 255.0, (0, 0), 0.5)


def _colourise(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Map a scalar field t in [0, 1] to a blend of two random sRGB colours."""
    c0, c1 = rng.uniform(0.05, 0.95, size=(2, 3)).astype(np.float32)
    if np.abs(c1 - c0).max() < 0.3:
        c1 = np.where(c0 > 0.5, c0 - 0.4, c0 + 0.4).astype(np.float32)
    return np.clip(c0 + t[..., None] * (c1 - c0), 0.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Rendering


_EDGE_ON = 0.05  # a plane whose view map shrinks it below this factor is seen edge-on


def _faces_view(layer: Layer, ox: float, oy: float) -> bool:
    """False when the view sees the layer's plane edge-on or from behind.

    The view map scales the plane by ``1 − (a·ox + b·oy)`` along its slope; at or below
    `_EDGE_ON` the plane folds over (a steep staircase tread seen from a far lens position,
    say). Such a layer is not drawn in that view (back-face culling: the solid it bounds hides
    it); stereo views of the built-in presets (``|a| ≤ 0.15``) never cull.
    """
    a, b, _ = layer.plane
    return 1.0 - (a * ox + b * oy) > _EDGE_ON


def _view_maps(
    layer: Layer, ox: float, oy: float, focus_px: float
) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Closed-form view → raster map of a layer, and its disparity plane in view coordinates.

    The view shows the surface point (x, y) of disparity D at ``(x − ox·(D − f), y − oy·(D − f))``
    (f = focus_px; f = 0 for plain pinhole views). Returns the 2×3 affine matrix taking view pixel
    (x', y') to raster coordinates (u, v) and ``(pa, pb, pc)`` with ``D = pa·x' + pb·y' + pc``.

    Raises:
        InputError: the view sees the plane edge-on or from behind (see `_faces_view`).
    """
    a, b, c = layer.plane
    s = a * ox + b * oy
    den = 1.0 - s
    if not _faces_view(layer, ox, oy):
        raise InputError(f"layer {layer.name}: view offset ({ox}, {oy}) folds the plane over")
    pa, pb, pc = a / den, b / den, (c - s * focus_px) / den
    x0, y0 = layer.origin
    mat = np.array(
        [
            [1.0 + ox * pa, ox * pb, ox * (pc - focus_px) - x0],
            [oy * pa, 1.0 + oy * pb, oy * (pc - focus_px) - y0],
        ]
    )
    return mat, (pa, pb, pc)


def _view_roi(layer: Layer, scene: Scene, ox: float, oy: float, focus_px: float):
    """Pixel box ``(x0, y0, x1, y1)`` (end exclusive) of the frame the layer can touch, or None."""
    if layer.extend:
        return 0, 0, scene.width, scene.height
    c = layer.corners()
    d = layer.disparity_at(c[:, 0], c[:, 1]) - focus_px
    xs, ys = c[:, 0] - ox * d, c[:, 1] - oy * d
    x0 = max(int(np.floor(xs.min())) - 2, 0)
    y0 = max(int(np.floor(ys.min())) - 2, 0)
    x1 = min(int(np.ceil(xs.max())) + 3, scene.width)
    y1 = min(int(np.ceil(ys.max())) + 3, scene.height)
    return None if x0 >= x1 or y0 >= y1 else (x0, y0, x1, y1)


def _paint_layer(layer, scene, ox, oy, focus_px, colour, zbuf, first: bool) -> None:
    """Composite one layer into ``colour`` (H, W, 3 linear) and ``zbuf`` (H, W px) in place.

    A layer seen edge-on or from behind (`_faces_view`) is skipped.
    """
    roi = _view_roi(layer, scene, ox, oy, focus_px)
    if roi is None or not _faces_view(layer, ox, oy):
        return
    x0, y0, x1, y1 = roi
    mat, (pa, pb, pc) = _view_maps(layer, ox, oy, focus_px)
    mat[:, 2] += mat[:, 0] * x0 + mat[:, 1] * y0
    mat *= _OVERSAMPLE
    size = (x1 - x0, y1 - y0)
    border = cv2.BORDER_REFLECT_101 if layer.extend else cv2.BORDER_CONSTANT
    xs = np.arange(x0, x1, dtype=np.float32) * np.float32(pa)
    ys = np.arange(y0, y1, dtype=np.float32) * np.float32(pb) + np.float32(pc)
    if first and layer.extend and layer.opaque:
        cv2.warpAffine(layer.colour_os, mat, size, dst=colour, flags=_WARP_FLAGS, borderMode=border)
        np.add(xs[None, :], ys[:, None], out=zbuf)
        return
    rgb = cv2.warpAffine(layer.colour_os, mat, size, flags=_WARP_FLAGS, borderMode=border)
    alpha = cv2.warpAffine(layer.coverage_os, mat, size, flags=_WARP_FLAGS, borderMode=border)
    disp = xs[None, :] + ys[:, None]
    zr, cr = zbuf[y0:y1, x0:x1], colour[y0:y1, x0:x1]
    alpha[disp < zr] = 0.0
    cr += alpha[..., None] * (rgb - cr)
    np.copyto(zr, disp, where=alpha >= 0.5)


def _render_linear(
    scene: Scene, ox: float, oy: float, focus_px: float = 0.0, colour=None, zbuf=None
) -> tuple[np.ndarray, np.ndarray]:
    """One view in linear light ``(H, W, 3)`` and its nearest-surface disparity ``(H, W)``."""
    shape = (scene.height, scene.width)
    colour = np.empty((*shape, 3), np.float32) if colour is None else colour
    zbuf = np.empty(shape, np.float32) if zbuf is None else zbuf
    base = scene.layers[0]
    if not (base.extend and base.opaque and _faces_view(base, ox, oy)):
        colour.fill(0.0)
        zbuf.fill(-np.inf)
    for i, layer in enumerate(scene.layers):
        _paint_layer(layer, scene, ox, oy, focus_px, colour, zbuf, first=i == 0)
    return colour, zbuf


def render_view(scene: Scene, offset_x: float, offset_y: float) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole view of the left camera moved by (offset_x, offset_y) baselines.

    A surface point of disparity d appears at ``(x − offset_x·d, y − offset_y·d)``; offset
    (1, 0) is the right camera. Returns the image ``(H, W, 3)`` float32 sRGB and the disparity
    of the nearest surface ``(H, W)`` float32 px (NaN where no surface).
    """
    colour, zbuf = _render_linear(scene, float(offset_x), float(offset_y))
    zbuf[~np.isfinite(zbuf)] = np.nan
    return linear_to_srgb(colour), zbuf


def render_stereo(scene: Scene) -> StereoViews:
    """Left (offset 0) and right (offset (1, 0)) views, both disparities and left occlusions."""
    left, disp_left = render_view(scene, 0.0, 0.0)
    right, disp_right = render_view(scene, 1.0, 0.0)
    occlusion = _occlusion_left(scene, disp_left)
    return StereoViews(left, right, disp_left, disp_right, occlusion)


def _occlusion_left(scene: Scene, disp_left: np.ndarray, tol_px: float = 0.01) -> np.ndarray:
    """True where the left pixel's surface point is hidden in (or outside) the right view.

    Exact test: the point of left pixel (x, y) lands at ``x_r = x − d`` in the right view; it is
    hidden when any layer covering ``(x_r, y)`` there is nearer by more than ``tol_px``.
    """
    h, w = disp_left.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    d = np.nan_to_num(disp_left, nan=-np.inf)
    xr = xs - np.nan_to_num(disp_left, nan=0.0)
    occluded = (xr < -0.5) | ~np.isfinite(d)
    for layer in scene.layers:
        r0, r1 = _layer_rows(layer, scene)
        if r0 >= r1 or not _faces_view(layer, 1.0, 0.0):
            continue
        mat, (pa, pb, pc) = _view_maps(layer, 1.0, 0.0, 0.0)
        x, y = xr[r0:r1], ys[r0:r1]
        u = (mat[0, 0] * x + mat[0, 1] * y + mat[0, 2]).astype(np.float32)
        v = (mat[1, 0] * x + mat[1, 1] * y + mat[1, 2]).astype(np.float32)
        border = cv2.BORDER_REFLECT_101 if layer.extend else cv2.BORDER_CONSTANT
        cov = cv2.remap(layer.coverage, u, v, cv2.INTER_LINEAR, borderMode=border, borderValue=0)
        nearer = pa * x + pb * y + pc > d[r0:r1] + tol_px
        occluded[r0:r1] |= (cov >= 0.5) & nearer
    return occluded


def _layer_rows(layer: Layer, scene: Scene) -> tuple[int, int]:
    """Rows a layer can cover in a horizontally offset view (rows are preserved)."""
    if layer.extend:
        return 0, scene.height
    ys = layer.corners()[:, 1]
    return max(int(np.floor(ys.min())) - 1, 0), min(int(np.ceil(ys.max())) + 2, scene.height)


def render_lightfield(scene: Scene, n_views: int, spacing: float) -> np.ndarray:
    """U×V grid of sub-aperture views of the left camera, ``(V, U, H, W, 3)`` float32 sRGB.

    View (v, u) is at offset ``((u − c)·spacing, (v − c)·spacing)`` baselines with
    ``c = (n_views − 1)/2``; for odd n_views the central view is the left view.
    """
    if n_views < 1:
        raise InputError(f"light field: n_views must be ≥ 1, got {n_views}")
    c = (n_views - 1) / 2.0
    out = np.empty((n_views, n_views, scene.height, scene.width, 3), np.float32)
    for v in range(n_views):
        for u in range(n_views):
            out[v, u] = render_view(scene, (u - c) * spacing, (v - c) * spacing)[0]
    return out


def lens_samples(
    aperture_radius: float, max_shift_px: float, max_step_px: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Square-grid lens positions inside a disk and their area weights.

    Args:
        aperture_radius: disk radius K (baselines).
        max_shift_px: largest |d − d_f| in the scene (px); a lens step of h baselines moves
            such a point by h·max_shift_px px.
        max_step_px: largest allowed shift between neighbouring views.

    Returns:
        positions ``(N, 2)`` float64 (baselines, x then y) and weights ``(N,)`` summing to 1,
        each the area of the sample's grid cell inside the disk (exact disk, anti-aliased rim).
    """
    if aperture_radius * max_shift_px <= 0.0:
        return np.zeros((1, 2)), np.ones(1)
    m = int(np.ceil(aperture_radius * max_shift_px / max_step_px))
    h = aperture_radius / m
    idx = np.arange(-m, m + 1, dtype=np.float64) * h
    px, py = np.meshgrid(idx, idx)
    sub = ((np.arange(8) + 0.5) / 8 - 0.5) * h
    sx, sy = np.meshgrid(sub, sub)
    inside = (px[..., None, None] + sx) ** 2 + (py[..., None, None] + sy) ** 2
    weights = (inside <= aperture_radius**2).mean(axis=(-1, -2)).ravel()
    keep = weights > 0
    pos = np.stack([px.ravel(), py.ravel()], axis=1)[keep]
    return pos, weights[keep] / weights[keep].sum()


def render_defocus_exact(
    scene: Scene, focus_disparity_px: float, K: float, max_step_px: float = 0.5
) -> np.ndarray:
    """Exact defocused left view for a disk aperture, ``(H, W, 3)`` float32 sRGB.

    Averages, in linear light, refocused views over a disk of radius K baselines: a point of
    disparity d is blurred into a disk of radius ``K·|d − focus_disparity_px|`` px, with exact
    per-sample visibility. Neighbouring lens samples shift any point by ≤ max_step_px.
    """
    if K < 0 or max_step_px <= 0:
        raise InputError(f"defocus: need K ≥ 0 and max_step_px > 0, got {K}, {max_step_px}")
    lo, hi = scene.disparity_bounds(margin_px=4.0)
    max_shift = max(abs(lo - focus_disparity_px), abs(hi - focus_disparity_px))
    positions, weights = lens_samples(K, max_shift, max_step_px)
    log.debug("exact defocus: %d lens samples, r_max %.2f px", len(weights), K * max_shift)
    acc = np.zeros((scene.height, scene.width, 3), np.float32)
    colour = np.empty_like(acc)
    zbuf = np.empty(acc.shape[:2], np.float32)
    for (ux, uy), wgt in zip(positions, weights):
        _render_linear(scene, ux, uy, focus_disparity_px, colour, zbuf)
        cv2.scaleAdd(colour, float(wgt), acc, dst=acc)
    return linear_to_srgb(acc)


# ----------------------------------------------------------------------------------------------
# Shapes: coverage masks (h, w) float32 in [0, 1], drawn at 4x and area-averaged


def make_shape(kind: str, seed: int, radius_px: float) -> np.ndarray:
    """Coverage mask of one of `SHAPE_KINDS`, centred in a square raster with empty borders.

    Args:
        kind: shape family (``ring``/``frame``/``wheel``/``glyph`` have holes; ``fence``,
            ``wheel`` and ``stick`` have thin parts 1.5–4 px wide).
        seed: randomises proportions and orientation.
        radius_px: outer radius of the shape (px).

    Returns:
        ``(n, n)`` float32 coverage with n = 2·ceil(radius_px) + 2·pad + 1.
    """
    if kind not in SHAPE_KINDS:
        raise InputError(f"shape: unknown kind {kind!r} (choose from {', '.join(SHAPE_KINDS)})")
    rng = np.random.default_rng(seed)
    n = 2 * (int(np.ceil(radius_px)) + _PAD_PX) + 1
    canvas = np.zeros((n * _SUPERSAMPLE, n * _SUPERSAMPLE), np.uint8)
    centre = n * _SUPERSAMPLE / 2.0
    _DRAWERS[kind](canvas, rng, centre, radius_px * _SUPERSAMPLE)
    return cv2.resize(canvas, (n, n), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _pts(centre: float, radii: np.ndarray, angles: np.ndarray) -> np.ndarray:
    xy = centre + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    return np.round(xy).astype(np.int32)


def _thin_px(rng: np.random.Generator) -> int:
    return max(1, round(rng.uniform(1.5, 4.0) * _SUPERSAMPLE))


def _draw_ellipse(canvas, rng, centre, r) -> None:
    axes = (int(r), int(r * rng.uniform(0.4, 1.0)))
    c = (int(centre), int(centre))
    cv2.ellipse(canvas, c, axes, rng.uniform(0, 180), 0, 360, 255, -1, cv2.LINE_8)


def _draw_polygon(canvas, rng, centre, r) -> None:
    k = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    cv2.fillPoly(canvas, [_pts(centre, r * rng.uniform(0.75, 1.0, k), angles)], 255)


def _draw_star(canvas, rng, centre, r) -> None:
    k = int(rng.integers(5, 10))
    angles = rng.uniform(0, 2 * np.pi) + np.arange(2 * k) * np.pi / k
    radii = np.where(np.arange(2 * k) % 2 == 0, r, r * rng.uniform(0.35, 0.6))
    cv2.fillPoly(canvas, [_pts(centre, radii, angles)], 255)


def _draw_ring(canvas, rng, centre, r) -> None:
    c, angle = (int(centre), int(centre)), rng.uniform(0, 180)
    ratio, inner = rng.uniform(0.6, 1.0), rng.uniform(0.45, 0.8)
    cv2.ellipse(canvas, c, (int(r), int(r * ratio)), angle, 0, 360, 255, -1)
    cv2.ellipse(canvas, c, (int(r * inner), int(r * ratio * inner)), angle, 0, 360, 0, -1)


def _draw_frame(canvas, rng, centre, r) -> None:
    angle = rng.uniform(0, np.pi / 2)
    corners = angle + np.array([0.25, 0.75, 1.25, 1.75]) * np.pi
    cv2.fillPoly(canvas, [_pts(centre, np.full(4, r), corners)], 255)
    cv2.fillPoly(canvas, [_pts(centre, np.full(4, r * rng.uniform(0.4, 0.8)), corners)], 0)


def _draw_fence(canvas, rng, centre, r) -> None:
    half = r / np.sqrt(2)
    k = int(rng.integers(3, 8))
    pos = np.linspace(centre - half, centre + half, k)
    lo, hi = int(centre - half), int(centre + half)
    for p in pos:
        cv2.line(canvas, (int(p), lo), (int(p), hi), 255, _thin_px(rng))
        if rng.uniform() < 0.7:
            cv2.line(canvas, (lo, int(p)), (hi, int(p)), 255, _thin_px(rng))
    rot = cv2.getRotationMatrix2D((centre, centre), rng.uniform(-30, 30), 1.0)
    canvas[...] = cv2.warpAffine(canvas, rot, canvas.shape[::-1], flags=cv2.INTER_NEAREST)


def _draw_wheel(canvas, rng, centre, r) -> None:
    c = (int(centre), int(centre))
    rim = max(_thin_px(rng), int(r * rng.uniform(0.05, 0.15)))
    cv2.circle(canvas, c, int(r - rim / 2), 255, rim)
    for a in rng.uniform(0, 2 * np.pi) + np.arange(int(rng.integers(3, 13))) * 2 * np.pi / 12:
        end = (int(centre + r * np.cos(a)), int(centre + r * np.sin(a)))
        cv2.line(canvas, c, end, 255, _thin_px(rng))
    cv2.circle(canvas, c, int(r * rng.uniform(0.1, 0.25)), 255, -1)


def _draw_stick(canvas, rng, centre, r) -> None:
    for _ in range(int(rng.integers(1, 4))):
        a = rng.uniform(0, np.pi)
        dx, dy = r * np.cos(a), r * np.sin(a)
        p0 = (int(centre - dx), int(centre - dy))
        p1 = (int(centre + dx), int(centre + dy))
        cv2.line(canvas, p0, p1, 255, _thin_px(rng))


def _draw_glyph(canvas, rng, centre, r) -> None:
    ch = str(rng.choice(list("ABDOPQR08&%#@")))
    thick = max(2, int(r * rng.uniform(0.12, 0.25)))
    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), _ = cv2.getTextSize(ch, font, 1.0, thick)
    scale = 1.6 * r / max(w, h)
    thick = max(2, int(thick * scale))
    (w, h), _ = cv2.getTextSize(ch, font, scale, thick)
    org = (int(centre - w / 2), int(centre + h / 2))
    cv2.putText(canvas, ch, org, font, scale, 255, thick, cv2.LINE_8)


_DRAWERS = {
    "ellipse": _draw_ellipse,
    "polygon": _draw_polygon,
    "star": _draw_star,
    "ring": _draw_ring,
    "frame": _draw_frame,
    "fence": _draw_fence,
    "wheel": _draw_wheel,
    "stick": _draw_stick,
    "glyph": _draw_glyph,
}


# ----------------------------------------------------------------------------------------------
# Procedural scenes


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
        t = _stripes(rng, h, w, rng.uniform(-0.4, 0.4), period)
    else:
        t = _checkers(rng, h, w, period)
    return _colourise(rng, t.astype(np.float32))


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
    column = _stripes(rng, h, 1, np.pi / 2, rng.uniform(6.0, 30.0)).astype(np.float32)
    return _colourise(rng, np.broadcast_to(column, (h, w)))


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
