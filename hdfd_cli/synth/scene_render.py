"""Exact rendering of a :class:`~hdfd_cli.synth.layers.Scene`: pinhole views as affine warps
of each layer's rasters composited with nearest-surface visibility, the stereo pair with
its occlusions, light fields, and exact defocus by integration over the lens (see
:mod:`hdfd_cli.synth.scenes`).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb
from hdfd_cli.errors import InputError
from hdfd_cli.synth.layers import OVERSAMPLE, Layer, Scene, StereoViews

log = logging.getLogger("hdfd_cli.synth.scenes")
"""Messages keep the logger name they had before the module was split."""


_WARP_FLAGS = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP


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
    mat *= OVERSAMPLE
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
