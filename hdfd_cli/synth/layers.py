"""The scene model: planar textured layers (:class:`Layer`), a frame of them (:class:`Scene`),
a rendered stereo pair (:class:`StereoViews`) and the constructors of controlled scenes.

Conventions (disparity planes, texel coordinates, 2x oversampled rasters) are described in
:mod:`hdfd_cli.synth.scenes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from hdfd_cli.color import srgb_to_linear
from hdfd_cli.errors import InputError

OVERSAMPLE = 2  # rasters are kept 2x upsampled (bicubic, texel-aligned) and warped bilinearly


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
