"""Defocus rendering from one all-focus image and its disparity map, and sensor shot noise.

Pure array functions (numpy + OpenCV, no torch, no files). Images are float32 ``(H, W, 3)``
RGB in [0, 1]; functions whose argument is called ``image_linear`` work on *linear* light
(decode sRGB first with `hdfd_cli.color.srgb_to_linear`, or call `render_defocus`, which does
both conversions). Disparity is float32 ``(H, W)`` px and must be finite here (fill invalid
ground truth before rendering). Blur model: a point at disparity ``d`` images as a uniform
disk of radius ``r = K·|d − d_f|`` px (K = aperture radius in stereo baselines).

Renderers (``RENDERERS``):

``virtual`` (default) — depth-guided light-field rendering in the spirit of Virtual DSLR
    (Yang et al. 2016), without storing the light field. The aperture disk is cut into square
    cells; for each cell centre ``u`` (unit-disk coordinates) every source pixel ``q`` is
    forward-warped to ``q + K·(d_q − d_f)·u`` (nearest pixel) and a z-buffer keeps, per target
    pixel, the nearest surface (largest disparity; ``np.maximum.at`` on keys ordered by
    disparity, ties broken by pixel index). Disocclusion holes — target pixels no source lands
    on, i.e. surfaces the single view never saw — are filled by *extending the background*:
    along ±u the first warped sample on each side is found and the farther one (smaller
    disparity) is continued behind its occluder. The hidden colour is predicted by kriging
    along the edge normal from that surface's visible pixels, with the texture's correlation
    estimated from the image along the image axis (x or y) nearer that normal
    (`_Continuation`): close to the edge it follows the visible texture, deeper it relaxes to
    the surface's local mean (against exact light-field defocus, `bench/defocus_quality.py`,
    this gains 1.0–3.6 dB in the depth-edge band over a plain local-mean fill). Cracks inside
    a surface take the neighbour's own colour. Views are averaged on the fly, weighted by each
    cell's area inside the disk. Anti-aliasing: the cell
    spacing ``g`` is chosen so that neighbouring views shift the most-blurred pixel by
    ``view_spacing_px``; each source pixel is pre-filtered by a box the size of its own
    footprint of one cell (``g·K·|d − d_f|`` px), computed per footprint level and normalised
    within the level so that colour never mixes across depth edges (the MIP-map idea of Yu,
    Wang & Yu 2010). A pixel at the focus disparity has a zero footprint and never moves, so
    it is returned unchanged unless a nearer blurred surface covers it.

``naive`` — per-pixel gather: each output pixel averages the input over its own blur disk
    (the brute-force blur-based synthesis the paper warns about: halos and sharp silhouettes).

``scatter`` — normalised scatter: each source pixel spreads over its own disk with weight
    1/area, the sum normalised by the total weight (BokehMe's classical renderer without its
    neural fix-up); no visibility.

Modules: :mod:`~hdfd_cli.synth.virtual_views` (sample tables, warps, level merge) and
:mod:`~hdfd_cli.synth.continuation` (hidden surfaces) hold the virtual renderer's machinery,
:mod:`~hdfd_cli.synth.noise` the shot noise (re-exported here).
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.synth.continuation import Continuation
from hdfd_cli.synth.noise import add_poisson_noise, add_poisson_noise_srgb
from hdfd_cli.synth.virtual_views import Warper, interior_mask, merge_layers, sample_table

__all__ = [
    "DEFAULT_VIEW_SPACING_PX",
    "RENDERERS",
    "add_poisson_noise",
    "add_poisson_noise_srgb",
    "aperture_from_max_kernel",
    "defocus_gather",
    "defocus_linear",
    "defocus_scatter",
    "defocus_virtual",
    "disk_kernel",
    "lens_grid",
    "max_abs_defocus_px",
    "render_defocus",
]


log = logging.getLogger(__name__)


RENDERERS = ("virtual", "naive", "scatter")


DEFAULT_VIEW_SPACING_PX = 4.4
"""Largest shift (px) between neighbouring lens samples of the virtual renderer."""


_MIN_CELLS = 5  # fewer lens cells across the disk than this and the footprint filters fail


_LEVEL_STEP_PX = 0.5  # radius step of the level-based gather/scatter blurs


_GRID_ANGLE = math.atan2(1.0, 2.0)  # rotated grid: no lens columns aligned with image axes


_GRID_ROTATION = np.array(
    [
        [math.cos(_GRID_ANGLE), -math.sin(_GRID_ANGLE)],
        [math.sin(_GRID_ANGLE), math.cos(_GRID_ANGLE)],
    ]
)


def max_abs_defocus_px(disparity_px: np.ndarray, focus_disparity_px: float) -> float:
    """Largest ``|d − d_f|`` (px) over the finite pixels of a disparity map."""
    d = np.asarray(disparity_px, dtype=np.float64)
    finite = d[np.isfinite(d)]
    if finite.size == 0:
        raise InputError("disparity map has no finite pixel")
    return float(np.max(np.abs(finite - focus_disparity_px)))


def aperture_from_max_kernel(
    disparity_px: np.ndarray, focus_disparity_px: float, max_kernel_px: float
) -> float:
    """Aperture K (px of blur radius per px of disparity) giving a largest kernel of N px.

    The largest kernel diameter N belongs to the pixel farthest from focus:
    ``r_max = (N − 1)/2`` and ``K = r_max / max|d − d_f|``.

    Raises:
        InputError: N < 1, or every pixel lies at the focus disparity (K undefined).
    """
    if max_kernel_px < 1:
        raise InputError(f"largest kernel must be at least 1 px, got {max_kernel_px}")
    span = max_abs_defocus_px(disparity_px, focus_disparity_px)
    if span <= 1e-6:
        raise InputError("every pixel lies at the focus disparity; the aperture is undefined")
    return (max_kernel_px - 1.0) / 2.0 / span


def disk_kernel(radius_px: float, supersample: int = 8) -> np.ndarray:
    """Anti-aliased uniform disk, float32 ``(2R+1, 2R+1)`` with R = ceil(radius − 0.5), sum 1.

    Each tap is the fraction of its pixel square inside the disk (supersampled); a radius below
    0.5 px gives the 1×1 identity kernel.
    """
    half = max(0, math.ceil(radius_px - 0.5))
    n = 2 * half + 1
    sub = (np.arange(n * supersample) + 0.5) / supersample - half - 0.5
    yy, xx = np.meshgrid(sub, sub, indexing="ij")
    inside = (xx**2 + yy**2 <= radius_px**2).astype(np.float64)
    kernel = inside.reshape(n, supersample, n, supersample).mean(axis=(1, 3))
    if kernel.sum() <= 0:
        kernel[half, half] = 1.0
    return (kernel / kernel.sum()).astype(np.float32)


def lens_grid(max_radius_px: float, view_spacing_px: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Square grid of lens samples over the unit disk, with area weights.

    The spacing ``g`` (unit-disk coordinates) is the largest with ``g·max_radius_px ≤
    view_spacing_px`` and a whole number (at least 5) of cells across the disk. The grid is
    rotated by atan(1/2) so that no column of samples lines up with the image axes
    (axis-aligned edges would otherwise see the columns as a staircase).

    Returns:
        offsets ``(S, 2)`` float64 (x, y) cell centres (centroids of the part inside the disk
        for rim cells), weights ``(S,)`` summing to 1 (each
        cell's area inside the disk), and the spacing ``g``.
    """
    cells = max(_MIN_CELLS, math.ceil(2.0 * max_radius_px / max(view_spacing_px, 1e-3)))
    g = 2.0 / cells
    centres = (np.arange(cells) - (cells - 1) / 2) * g
    cy, cx = np.meshgrid(centres, centres, indexing="ij")
    sub = (np.arange(8) + 0.5) / 8 * g - g / 2
    sy, sx = np.meshgrid(sub, sub, indexing="ij")
    px = cx[:, :, None, None] + sx[None, None]
    py = cy[:, :, None, None] + sy[None, None]
    inside = px**2 + py**2 <= 1.0
    area = inside.mean(axis=(2, 3))
    keep = area > 0
    count = inside.sum(axis=(2, 3))[keep]
    centroid_x = (px * inside).sum(axis=(2, 3))[keep] / count  # rim cells: centroid of the
    centroid_y = (py * inside).sum(axis=(2, 3))[keep] / count  # part inside the disk
    offsets = np.stack([centroid_x, centroid_y], axis=1) @ _GRID_ROTATION.T
    weights = area[keep] / area[keep].sum()
    return offsets, weights, g


def _check_inputs(image: np.ndarray, disparity_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    img = np.ascontiguousarray(image, dtype=np.float32)
    disp = np.ascontiguousarray(disparity_px, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"image must be (H, W, 3), got shape {img.shape}")
    if disp.shape != img.shape[:2]:
        raise InputError(f"disparity {disp.shape} does not match image {img.shape[:2]}")
    if not np.isfinite(disp).all():
        raise InputError("disparity has non-finite pixels; fill them before rendering")
    return img, disp


def defocus_virtual(
    image_linear: np.ndarray,
    disparity_px: np.ndarray,
    focus_disparity_px: float,
    aperture_k: float,
    view_spacing_px: float = DEFAULT_VIEW_SPACING_PX,
    fill_holes: bool = True,
) -> np.ndarray:
    """Occlusion-aware defocus by depth-guided light-field rendering (see module docstring).

    Args:
        image_linear: ``(H, W, 3)`` float32 linear RGB, the all-focus view.
        disparity_px: ``(H, W)`` float32 finite disparity of that view, px.
        focus_disparity_px: disparity that stays sharp.
        aperture_k: K, blur radius (px) per px of ``|d − d_f|``.
        view_spacing_px: largest shift between neighbouring lens samples (anti-aliasing is by
            pre-filtering to this footprint; smaller is slower and closer to exact).
        fill_holes: extend the background into disocclusions (False: leave the z-buffer's
            nearest neighbour, i.e. the occluder, which dilates blurred foregrounds).

    Returns:
        ``(H, W, 3)`` float32 linear RGB.
    """
    img, disp = _check_inputs(image_linear, disparity_px)
    shift_px = (aperture_k * (disp.astype(np.float64) - focus_disparity_px)).astype(np.float32)
    r_max = float(np.abs(shift_px).max())
    if r_max < 1e-6:
        return img.copy()
    offsets, weights, g = lens_grid(r_max, view_spacing_px)
    interior = interior_mask(shift_px)
    table = sample_table(img, shift_px, g)
    warp = Warper(disp, shift_px, r_max)
    hidden = Continuation(img, disp, shift_px, interior, g, warp.max_steps) if fill_holes else None
    acc = np.zeros((disp.size, table.shape[1]), dtype=np.float32)
    sample = np.empty_like(acc)
    for (ux, uy), w in zip(offsets, weights, strict=True):
        pixel, holes, found = warp.view(float(ux), float(uy), fill_holes)
        np.take(table, pixel, axis=0, out=sample, mode="clip")  # "raise" would buffer out
        if hidden is not None and holes.size:
            hidden.paint(sample, holes, found, float(ux), float(uy))
        cv2.scaleAdd(sample, float(w), acc, dst=acc)
    out = merge_layers(acc.reshape(disp.shape + (table.shape[1],)), g)
    still = acc[:, 8].reshape(disp.shape) == 0  # saw only itself in every view: keep exact
    out[still] = img[still]
    return out


def _radius_levels(radius_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levels every ``_LEVEL_STEP_PX`` up to max radius; per pixel lower index and weight."""
    top = float(radius_px.max())
    levels = np.arange(0.0, top + _LEVEL_STEP_PX, _LEVEL_STEP_PX)
    pos = np.clip(radius_px / _LEVEL_STEP_PX, 0, len(levels) - 1)
    low = np.minimum(np.floor(pos).astype(np.int32), max(len(levels) - 2, 0))
    frac = (pos - low).astype(np.float32)
    return levels, low, frac


def _level_weight(low: np.ndarray, frac: np.ndarray, index: int) -> np.ndarray:
    """Weight of level ``index`` for each pixel under linear interpolation between levels."""
    return np.where(low == index, 1.0 - frac, 0.0) + np.where(low == index - 1, frac, 0.0)


def defocus_gather(
    image_linear: np.ndarray,
    disparity_px: np.ndarray,
    focus_disparity_px: float,
    aperture_k: float,
) -> np.ndarray:
    """Naive gather blur: each output pixel is the mean of the input over its own disk.

    Implemented as a stack of disk blurs every 0.5 px of radius, interpolated per pixel.
    Returns ``(H, W, 3)`` float32 linear RGB.
    """
    img, disp = _check_inputs(image_linear, disparity_px)
    radius = np.abs(aperture_k * (disp - focus_disparity_px)).astype(np.float32)
    levels, low, frac = _radius_levels(radius)
    out = np.zeros_like(img)
    for index, r in enumerate(levels):
        weight = _level_weight(low, frac, index).astype(np.float32)
        if not weight.any():
            continue
        blurred = cv2.filter2D(img, -1, disk_kernel(r), borderType=cv2.BORDER_REFLECT)
        out += blurred * weight[:, :, None]
    return out


def defocus_scatter(
    image_linear: np.ndarray,
    disparity_px: np.ndarray,
    focus_disparity_px: float,
    aperture_k: float,
) -> np.ndarray:
    """Normalised scatter: each pixel spreads over its own disk (weight 1/area), no z-test.

    Returns ``(H, W, 3)`` float32 linear RGB: the splatted colour divided by the splatted
    weight.
    """
    img, disp = _check_inputs(image_linear, disparity_px)
    radius = np.abs(aperture_k * (disp - focus_disparity_px)).astype(np.float32)
    levels, low, frac = _radius_levels(radius)
    acc = np.zeros(img.shape[:2] + (4,), dtype=np.float32)
    for index, r in enumerate(levels):
        weight = _level_weight(low, frac, index).astype(np.float32)
        if not weight.any():
            continue
        stack = np.dstack([img * weight[:, :, None], weight])
        acc += cv2.filter2D(stack, -1, disk_kernel(r), borderType=cv2.BORDER_REFLECT)
    return acc[:, :, :3] / np.maximum(acc[:, :, 3:], 1e-12)


def defocus_linear(
    image_linear: np.ndarray,
    disparity_px: np.ndarray,
    focus_disparity_px: float,
    aperture_k: float,
    renderer: str = "virtual",
    view_spacing_px: float = DEFAULT_VIEW_SPACING_PX,
) -> np.ndarray:
    """Dispatch to one of `RENDERERS` on linear light; returns ``(H, W, 3)`` float32."""
    if renderer == "virtual":
        return defocus_virtual(
            image_linear, disparity_px, focus_disparity_px, aperture_k, view_spacing_px
        )
    if renderer == "naive":
        return defocus_gather(image_linear, disparity_px, focus_disparity_px, aperture_k)
    if renderer == "scatter":
        return defocus_scatter(image_linear, disparity_px, focus_disparity_px, aperture_k)
    raise InputError(f"unknown renderer {renderer!r}; expected one of {', '.join(RENDERERS)}")


def render_defocus(
    image_srgb: np.ndarray,
    disparity_px: np.ndarray,
    focus_disparity_px: float,
    aperture_k: float,
    renderer: str = "virtual",
    view_spacing_px: float = DEFAULT_VIEW_SPACING_PX,
) -> np.ndarray:
    """Defocus an sRGB all-focus image: decode to linear light, render, re-encode.

    Returns ``(H, W, 3)`` float32 sRGB in [0, 1].
    """
    linear = srgb_to_linear(np.asarray(image_srgb, dtype=np.float32))
    out = defocus_linear(
        linear, disparity_px, focus_disparity_px, aperture_k, renderer, view_spacing_px
    )
    return linear_to_srgb(np.clip(out, 0.0, 1.0)).astype(np.float32)
