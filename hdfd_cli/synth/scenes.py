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

Modules: :mod:`~hdfd_cli.synth.layers` (the scene model and controlled scenes),
:mod:`~hdfd_cli.synth.textures`, :mod:`~hdfd_cli.synth.shapes`, :mod:`~hdfd_cli.synth.scene_render`
(views, light fields, exact defocus) and :mod:`~hdfd_cli.synth.scene_presets` (the scene families);
this module re-exports their public names.
"""

from hdfd_cli.synth.layers import (
    Layer,
    Scene,
    StereoViews,
    make_layer,
    plane_scene,
    scene_from_layers,
)
from hdfd_cli.synth.scene_presets import PRESETS, SceneConfig, make_scene
from hdfd_cli.synth.scene_render import (
    lens_samples,
    render_defocus_exact,
    render_lightfield,
    render_stereo,
    render_view,
)
from hdfd_cli.synth.shapes import SHAPE_KINDS, make_shape
from hdfd_cli.synth.textures import TEXTURE_KINDS, band_limited_texture, make_texture

__all__ = [
    "PRESETS",
    "SHAPE_KINDS",
    "TEXTURE_KINDS",
    "Layer",
    "Scene",
    "SceneConfig",
    "StereoViews",
    "band_limited_texture",
    "lens_samples",
    "make_layer",
    "make_scene",
    "make_shape",
    "make_texture",
    "plane_scene",
    "render_defocus_exact",
    "render_lightfield",
    "render_stereo",
    "render_view",
    "scene_from_layers",
]
