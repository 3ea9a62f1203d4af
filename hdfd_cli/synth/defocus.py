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
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError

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


# ----------------------------------------------------------------------------- parameters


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


# ----------------------------------------------------------------------------- virtual DSLR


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
    interior = _interior_mask(shift_px)
    table = _sample_table(img, shift_px, g)
    warp = _Warper(disp, shift_px, r_max)
    hidden = _Continuation(img, disp, shift_px, interior, g, warp.max_steps) if fill_holes else None
    acc = np.zeros((disp.size, table.shape[1]), dtype=np.float32)
    sample = np.empty_like(acc)
    for (ux, uy), w in zip(offsets, weights, strict=True):
        pixel, holes, found = warp.view(float(ux), float(uy), fill_holes)
        np.take(table, pixel, axis=0, out=sample, mode="clip")  # "raise" would buffer out
        if hidden is not None and holes.size:
            hidden.paint(sample, holes, found, float(ux), float(uy))
        cv2.scaleAdd(sample, float(w), acc, dst=acc)
    out = _merge_layers(acc.reshape(disp.shape + (table.shape[1],)), g)
    still = acc[:, 8].reshape(disp.shape) == 0  # saw only itself in every view: keep exact
    out[still] = img[still]
    return out


_BLURRED_FOOTPRINT_PX = 1.5  # cell footprints from here on are anti-aliased by the post-filter
_POST_STEP_PX = 0.5  # post-filter width quantisation
_FILL_FACTOR = 4.0  # hidden surfaces' prior mean: local mean over FILL_FACTOR·|shift| px


def _sample_table(image: np.ndarray, shift_px: np.ndarray, cell: float) -> np.ndarray:
    """What one view sample carries, per source pixel: ``(H·W, 9)`` float32.

    Columns: linear RGB (pre-filtered to the pixel's footprint); RGB again where the pixel is
    *blurred* (its footprint of one lens cell ≥ 1.5 px), else 0; the blurred flag; ``|shift|``
    where blurred; ``|shift|``. Accumulated over views these give the total colour, the blurred
    layer (premultiplied) with its coverage and mean shift, and a "moved at all" indicator.
    Disocclusion samples take the row of the surface they extend, with its colour replaced
    (`_Continuation.paint`).
    """
    rgb = _prefilter_footprint(image, shift_px, cell).reshape(-1, 3)
    abs_shift = np.abs(shift_px).ravel()
    blurred = (abs_shift * cell >= _BLURRED_FOOTPRINT_PX).astype(np.float32)
    table = np.empty((rgb.shape[0], 9), dtype=np.float32)
    table[:, 0:3] = rgb
    np.multiply(rgb, blurred[:, None], out=table[:, 3:6])
    table[:, 6] = blurred
    table[:, 7] = abs_shift * blurred
    table[:, 8] = abs_shift
    return table


def _merge_layers(acc: np.ndarray, cell: float) -> np.ndarray:
    """Anti-alias the blurred layer's lens-grid staircase and composite over the sharp rest.

    The blurred layer (premultiplied colour + coverage) is box-filtered by its mean cell
    footprint; the sharp remainder is rescaled so that the weights still sum to one. Pixels
    that saw no blurred sample are left as accumulated.
    """
    h, w = acc.shape[:2]
    flat = acc.reshape(-1, acc.shape[2])
    cover = flat[:, 6]
    footprint = np.where(cover > 1e-6, flat[:, 7] / np.maximum(cover, 1e-6), 0.0) * cell
    level = np.rint(footprint / _POST_STEP_PX).astype(np.int32)
    out = flat[:, :3].copy()
    first = math.ceil(_BLURRED_FOOTPRINT_PX / _POST_STEP_PX - 1e-9)
    blurred = np.flatnonzero(level >= first)
    if blurred.size == 0:
        return out.reshape(h, w, 3)
    order = np.argsort(level[blurred], kind="stable")
    blurred = blurred[order]
    values, starts = np.unique(level[blurred], return_index=True)
    stack = acc[:, :, 3:7]  # premultiplied blurred colour and its coverage
    for value, at in zip(values, np.split(blurred, starts[1:]), strict=True):
        ys, xs = np.divmod(at, w)
        smooth = _box_at(stack, ys, xs, float(value) * _POST_STEP_PX)
        here = flat[at]
        sharp_weight = 1.0 - here[:, 6]
        ratio = np.where(
            sharp_weight > 1e-4, (1.0 - smooth[:, 3]) / np.maximum(sharp_weight, 1e-4), 0.0
        )
        merged = smooth[:, :3] + (here[:, :3] - here[:, 3:6]) * ratio[:, None]
        norm = smooth[:, 3] + sharp_weight * ratio
        out[at] = merged / np.maximum(norm, 1e-6)[:, None]
    return out.reshape(h, w, 3)


def _box_at(stack: np.ndarray, ys: np.ndarray, xs: np.ndarray, width_px: float) -> np.ndarray:
    """Plain (unmasked) box filter of ``stack`` (H, W, C) evaluated at pixels (ys, xs): (n, C)."""
    h, w = stack.shape[:2]
    half = int(math.ceil(width_px / 2)) + 1
    y0, y1 = max(int(ys.min()) - half, 0), min(int(ys.max()) + half + 1, h)
    x0, x1 = max(int(xs.min()) - half, 0), min(int(xs.max()) + half + 1, w)
    kern = _box_taps(width_px)
    blurred = cv2.sepFilter2D(
        np.ascontiguousarray(stack[y0:y1, x0:x1]), -1, kern, kern, borderType=cv2.BORDER_REPLICATE
    )
    return blurred[ys - y0, xs - x0]


def _interior_mask(shift_px: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: pixels whose 3×3 neighbourhood has no depth edge (shift spread ≤ 0.5 px).

    Edge pixels may mix two surfaces' colours (anti-aliased silhouettes), so they are never
    used as evidence for a hidden surface's texture.
    """
    square = np.ones((3, 3), np.uint8)
    return cv2.dilate(shift_px, square) - cv2.erode(shift_px, square) <= 0.5


def _edge_means(
    image: np.ndarray, shift_px: np.ndarray, cell: float, interior: np.ndarray
) -> np.ndarray:
    """Each edge pixel's surface mean colour ``(E, 3)``: the prior of its hidden continuation.

    Edge pixels are those outside ``interior`` (in flat order). Per footprint level (as in
    `_prefilter_footprint`), the mean over an odd box of about ``_FILL_FACTOR`` times the
    level's mean ``|shift|`` (3 px for sharp levels) of the level's interior pixels; an edge
    pixel with no such pixel in reach keeps its own colour.
    """
    h, w = shift_px.shape
    level = np.rint(shift_px * cell).astype(np.int32)
    low = int(level.min())
    counts = np.bincount((level - low).ravel())
    mean_shift = np.bincount((level - low).ravel(), weights=np.abs(shift_px).ravel()) / np.maximum(
        counts, 1
    )
    ys, xs = np.nonzero(~interior)
    out = image[ys, xs].copy()
    edge_level = level[ys, xs]
    for value in np.unique(edge_level):
        sel = level == value
        width = _FILL_FACTOR * float(mean_shift[value - low])
        half = int(round(width / 2)) if width >= 1.5 else 1
        at = np.flatnonzero(edge_level == value)
        ty, tx = ys[at], xs[at]
        y0, y1 = max(int(ty.min()) - half, 0), min(int(ty.max()) + half + 1, h)
        x0, x1 = max(int(tx.min()) - half, 0), min(int(tx.max()) + half + 1, w)
        mask = (sel[y0:y1, x0:x1] & interior[y0:y1, x0:x1]).astype(np.float32)
        region = image[y0:y1, x0:x1]
        stack = cv2.merge([region[:, :, c] * mask for c in range(3)] + [mask])
        sums = cv2.boxFilter(
            stack, -1, (2 * half + 1, 2 * half + 1), normalize=False, borderType=cv2.BORDER_CONSTANT
        )
        box = sums[ty - y0, tx - x0]
        ok = box[:, 3] > 1e-6
        out[at[ok]] = box[ok, :3] / box[ok, 3:4]
    return out


def _prefilter_footprint(image: np.ndarray, shift_px: np.ndarray, cell: float) -> np.ndarray:
    """Box-filter each pixel over its footprint of one lens cell, ``cell·|shift|`` px wide.

    Footprints are quantised to whole px per signed level; each level is filtered with a mask
    of its own pixels only (normalised convolution), so no colour crosses a depth edge.
    """
    level = np.rint(shift_px * cell).astype(np.int32)
    out = image.copy()
    for value in np.unique(level):
        if abs(value) < 2:  # footprints under 1.5 px: the nearest-pixel warp is finer
            continue
        _masked_box(image, level == value, float(abs(int(value))), out)
    return out


def _masked_box(image: np.ndarray, sel: np.ndarray, width_px: float, out: np.ndarray) -> None:
    """Write into ``out[sel]`` the box-filtered ``image`` using only pixels of ``sel``."""
    rows, cols = np.nonzero(sel.any(axis=1))[0], np.nonzero(sel.any(axis=0))[0]
    half = int(math.ceil(width_px / 2)) + 1
    y0, y1 = max(rows[0] - half, 0), min(rows[-1] + half + 1, sel.shape[0])
    x0, x1 = max(cols[0] - half, 0), min(cols[-1] + half + 1, sel.shape[1])
    mask = sel[y0:y1, x0:x1].astype(np.float32)
    region = image[y0:y1, x0:x1]
    stack = cv2.merge([region[:, :, c] * mask for c in range(3)] + [mask])
    if width_px > 6.0:  # wide: running-sum box of the nearest odd width, O(1) per pixel
        size = 2 * int(round(width_px / 2)) + 1
        blurred = cv2.boxFilter(
            stack, -1, (size, size), normalize=False, borderType=cv2.BORDER_CONSTANT
        )
    else:
        kern = _box_taps(width_px)
        blurred = cv2.sepFilter2D(stack, -1, kern, kern, borderType=cv2.BORDER_CONSTANT)
    ys, xs = np.nonzero(sel[y0:y1, x0:x1] & (blurred[:, :, 3] > 1e-6))
    picked = blurred[ys, xs]
    out[ys + y0, xs + x0] = picked[:, :3] / picked[:, 3:4]


def _box_taps(width_px: float) -> np.ndarray:
    """1-D box of width ``width_px`` centred on a pixel, as pixel-overlap taps (sum 1)."""
    half = width_px / 2.0
    n = int(math.ceil(half - 0.5))
    pos = np.arange(-n, n + 1, dtype=np.float64)
    taps = np.clip(np.minimum(pos + 0.5, half) - np.maximum(pos - 0.5, -half), 0.0, None)
    return (taps / taps.sum()).astype(np.float32)


def _ordered_bits(values: np.ndarray) -> np.ndarray:
    """Non-negative int64 (< 2³²) ordered exactly like the float32 ``values`` (−0 = +0)."""
    bits = (np.asarray(values, dtype=np.float32) + np.float32(0.0)).view(np.int32)
    return (bits ^ ((bits >> 31) & np.int32(0x7FFFFFFF))).astype(np.int64) + (1 << 31)


class _Warper:
    """Forward warps of one image into lens views, with a z-test and background fill.

    The z-buffer holds int64 keys ``order << bits | pixel``: ``order`` is an integer that
    grows with the pixel's disparity (its float32 bit pattern, `_ordered_bits`), so "nearest
    surface wins" is ``np.maximum.at`` on keys (ties broken by pixel index) and the winner's
    pixel index is the key's low bits. Targets land in a buffer padded by ``ceil(2·r_max) + 2``
    px on every side, so neither a sample nor the hole march is ever out of range, and
    samples just outside the frame can fill border holes.
    """

    def __init__(self, disp: np.ndarray, shift_px: np.ndarray, r_max: float):
        self.h, self.w = disp.shape
        self.pad = int(math.ceil(2 * r_max)) + 2  # room for the hole march, unclipped
        self.wp, self.hp = self.w + 2 * self.pad, self.h + 2 * self.pad
        self.max_steps = int(math.ceil(2 * r_max)) + 1
        n = disp.size
        self.bits = max(1, int(n - 1).bit_length())
        self.mask = (1 << self.bits) - 1
        self.key = (_ordered_bits(disp.ravel()) << self.bits) | np.arange(n, dtype=np.int64)
        yy, xx = np.mgrid[0 : self.h, 0 : self.w]
        self.shift = shift_px.ravel().astype(np.float32)
        self.x = (xx.ravel() + self.pad + 0.5).astype(np.float32)  # +0.5: int() rounds
        self.y = (yy.ravel() + self.pad + 0.5).astype(np.float32)
        self.buffer = np.empty(self.hp * self.wp, dtype=np.int64)
        self.crop = ((yy + self.pad) * self.wp + (xx + self.pad)).ravel()
        self._pos = np.empty(n, dtype=np.float32)
        self._tx = np.empty(n, dtype=np.int32)
        self._target = np.empty(n, dtype=np.int32)

    def view(
        self, ux: float, uy: float, fill_holes: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What is seen from lens position (ux, uy) of the disk.

        Returns:
            ``pixel`` ``(H·W,)`` int64, the source pixel seen at each target pixel (for a
            hole: the surface extended into it, see `_fill`); ``holes`` (n,) int64, the target
            pixels no source landed on; ``found`` (n,) int64, the source pixel extended into
            each hole (with ``fill_holes`` False, the hole's own pixel).
        """
        pos, tx, target = self._pos, self._tx, self._target
        np.multiply(self.shift, np.float32(ux), out=pos)
        pos += self.x
        np.copyto(tx, pos, casting="unsafe")  # truncation = rounding (+0.5 above)
        np.multiply(self.shift, np.float32(uy), out=pos)
        pos += self.y
        np.copyto(target, pos, casting="unsafe")
        target *= self.wp
        target += tx
        self.buffer.fill(-1)
        np.maximum.at(self.buffer, target, self.key)
        seen = self.buffer[self.crop]
        holes = np.flatnonzero(seen < 0)
        pixel = seen & self.mask
        found = self._fill(holes, ux, uy) if fill_holes and holes.size else holes
        pixel[holes] = found
        return pixel, holes, found

    def _fill(self, holes: np.ndarray, ux: float, uy: float) -> np.ndarray:
        """Source pixels extended into holes: the farther of the first samples along ±(ux, uy).

        A hole with no sample in reach on either side extends its own pixel.
        """
        norm = math.hypot(ux, uy)
        if norm == 0:
            return holes
        dx, dy = ux / norm, uy / norm
        hy, hx = np.divmod(holes, self.w)
        base = (hy + self.pad) * self.wp + (hx + self.pad)
        none = np.iinfo(np.int64).max
        best = np.full(holes.size, none, dtype=np.int64)
        for sign in (1.0, -1.0):
            found = self._march(base, sign * dx, sign * dy)
            np.minimum(best, np.where(found >= 0, found, none), out=best)
        return np.where(best == none, holes, best & self.mask)

    def _march(self, base: np.ndarray, dx: float, dy: float) -> np.ndarray:
        """First non-hole key along (dx, dy) from padded-buffer positions ``base``; −1 if none.

        Step k looks at ``base + round(k·dy)·wp + round(k·dx)`` (the same offset for all).
        """
        found = np.full(base.size, -1, dtype=np.int64)
        pending = np.arange(base.size)
        at = base.copy()
        for step in range(1, self.max_steps + 1):
            offset = math.floor(step * dy + 0.5) * self.wp + math.floor(step * dx + 0.5)
            value = self.buffer[at + offset]
            hit = value >= 0
            found[pending[hit]] = value[hit]
            miss = ~hit
            pending, at = pending[miss], at[miss]
            if pending.size == 0:
                break
        return found


_LINE_SAMPLES = 6  # interior samples per continuation line
_LINE_START_PX = 2  # a line's first interior sample lies at most this far from its edge pixel
_CORRELATION_LAGS = 40  # texture correlation tapered to 0 at this lag, px
_CORRELATION_ANCHORS = 5000  # anchor pixels of the correlation estimate
_KRIGING_NUGGET = 1e-2  # relative noise on every sample: keeps the systems well conditioned
_DEPTH_STEP_PX = 0.25  # hidden depths are quantised to this for the weight tables
_MIXED_KAPPA = 4.0  # an edge pixel is "mixed" when it departs from its surface's continuation
_MIXED_TOLERANCE = 2e-3  # by more than KAPPA x the line's RMS step plus this (linear light)


class _Continuation:
    """Colours of hidden surfaces: each surface continued behind its occluder by kriging.

    A disocclusion hole extends the surface of an edge pixel ``e`` (the farther of the two
    samples `_Warper._fill` finds). The hidden point seen there lies at depth ``t`` behind
    ``e`` along the edge normal ``n`` (from the disparity gradient, pointing into ``e``'s
    surface). Its colour is predicted from the visible samples on the line ``e + k·n``
    (``e`` itself unless it looks mixed with the occluder, then up to `_LINE_SAMPLES` interior
    pixels of the same surface) by simple kriging around the surface's local mean, with the
    texture correlation estimated from the image itself along the image axis (x or y)
    nearer ``n`` (pooled over both, stripes along the edge look smooth across it and their
    last stripe was extrapolated far behind the edge). Near the edge the prediction follows
    the visible texture (gradients, oscillations); deeper it relaxes to the local mean, which
    is the best guess when nothing is known.

    Everything that does not depend on the view (normals, line samples, weights per depth) is
    computed once; `paint` only looks up weights by depth.
    """

    def __init__(
        self,
        image: np.ndarray,
        disp: np.ndarray,
        shift_px: np.ndarray,
        interior: np.ndarray,
        cell: float,
        max_depth_px: int,
    ):
        self.h, self.w = disp.shape
        edge = np.flatnonzero(~interior.ravel())
        self.index = np.full(disp.size, -1, dtype=np.int64)
        self.index[edge] = np.arange(edge.size)
        self.normal = _edge_normals(disp, edge)
        self.mean = _edge_means(image, shift_px, cell, interior)
        reach = min(_CORRELATION_LAGS, max_depth_px + _LINE_START_PX + _LINE_SAMPLES + 2)
        # the correlation along the image axis nearer the edge normal (x, y): pooled over both,
        # a texture that is constant along the edge (stripes) looks smooth across it and the
        # continuation extrapolates its last stripe far behind the edge (issue 15)
        rho = _texture_correlation(image, disp, interior, reach)
        tables = np.stack([_kriging_tables(r, max_depth_px + 2) for r in rho])
        axis = (np.abs(self.normal[:, 1]) > np.abs(self.normal[:, 0])).astype(np.int64)
        self.depths = tables.shape[4]
        self.weights = tables.reshape(-1, tables.shape[5])  # row: config · depths + depth
        resid, config = self._lines(
            image.reshape(-1, 3), disp.ravel(), interior.ravel(), edge, tables, axis
        )
        self.resid = resid
        self.row0 = (
            np.ravel_multi_index(np.column_stack([axis, config]).T, tables.shape[:4]) * self.depths
        )
        # depth of a hole behind e = (e + s·u − hole)·n: the view-independent parts, in steps
        ey, ex = np.divmod(edge, self.w)
        nx, ny = self.normal[:, 0], self.normal[:, 1]
        s = shift_px.ravel()[edge].astype(np.float64)
        self.depth0 = ((ex * nx + ey * ny) / _DEPTH_STEP_PX + 0.5).astype(np.float32)
        self.snx = (s * nx / _DEPTH_STEP_PX).astype(np.float32)
        self.sny = (s * ny / _DEPTH_STEP_PX).astype(np.float32)
        self.nx = (nx / _DEPTH_STEP_PX).astype(np.float32)
        self.ny = (ny / _DEPTH_STEP_PX).astype(np.float32)

    def _lines(self, rgb, disp, interior, edge, tables, axis):
        """Residual samples ``(E, 1 + M, 3)`` (slot 0: the edge pixel) and table configs."""
        m = _LINE_SAMPLES
        ey, ex = np.divmod(edge, self.w)
        nx, ny = self.normal[:, 0], self.normal[:, 1]
        values = np.zeros((edge.size, m, 3), dtype=np.float32)
        count = np.zeros(edge.size, dtype=np.int64)
        start = np.zeros(edge.size, dtype=np.int64)
        alive = np.ones(edge.size, dtype=bool)
        for k in range(1, m + _LINE_START_PX + 1):
            sx = np.rint(ex + k * nx).astype(np.int64)
            sy = np.rint(ey + k * ny).astype(np.int64)
            inside = (sx >= 0) & (sx < self.w) & (sy >= 0) & (sy < self.h)
            idx = np.clip(sy, 0, self.h - 1) * self.w + np.clip(sx, 0, self.w - 1)
            ok = inside & interior[idx] & (np.abs(disp[idx] - disp[edge]) <= 1.0 + 0.15 * k)
            begin = (start == 0) & ok & (k <= _LINE_START_PX)
            start[begin] = k
            alive &= (start > 0) & ok | (start == 0) & (k < _LINE_START_PX)
            take = alive & (start > 0) & (count < m)
            values[take, count[take]] = rgb[idx[take]]
            count += take
        resid = np.zeros((edge.size, 1 + m, 3), dtype=np.float32)
        used = (np.arange(m)[None, :] < count[:, None])[:, :, None]
        resid[:, 1:] = (values - self.mean[:, None, :]) * used
        own = rgb[edge] - self.mean
        lag = np.maximum(start, 1) - 1
        predicted = np.einsum("ns,nsc->nc", tables[axis, 0, lag, count, 0], resid)
        steps = np.diff(values, axis=1) * used[:, 1:]
        rms_step = np.sqrt((steps**2).sum(axis=1) / np.maximum(count - 1, 1)[:, None])
        clean = (np.abs(own - predicted) <= _MIXED_KAPPA * rms_step + _MIXED_TOLERANCE).all(1)
        with_own = clean | (count == 0)
        resid[with_own, 0] = own[with_own]
        config = np.stack([with_own.astype(np.int64), lag, count], axis=1)
        return resid, config

    def paint(
        self, sample: np.ndarray, holes: np.ndarray, found: np.ndarray, ux: float, uy: float
    ) -> None:
        """Overwrite the colour of hole samples ``sample[holes]`` with the continuation."""
        k = self.index[found]
        sel = k >= 0  # holes extending an interior pixel are cracks: keep its own colour
        if not sel.any():
            return
        k, rows = k[sel], holes[sel]
        hy, hx = np.divmod(rows, self.w)
        step = self.depth0[k] + np.float32(ux) * self.snx[k] + np.float32(uy) * self.sny[k]
        step -= hx * self.nx[k] + hy * self.ny[k]
        step = np.clip(step, 0, self.depths - 1).astype(np.int64)  # +0.5 in depth0: rounding
        w = self.weights[self.row0[k] + step]
        colour = self.mean[k] + np.einsum("ns,nsc->nc", w, self.resid[k])
        block = np.empty((rows.size, 6), dtype=np.float32)
        block[:, 0:3] = colour
        np.multiply(colour, sample[rows, 6:7], out=block[:, 3:6])
        sample[rows, 0:6] = block


def _edge_normals(disp: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Unit normals ``(E, 2)`` (x, y) at edge pixels, pointing away from the nearer side."""
    d = np.ascontiguousarray(disp, dtype=np.float32)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3).ravel()[edge]
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3).ravel()[edge]
    norm = np.maximum(np.hypot(gx, gy), 1e-12)
    return np.stack([-gx / norm, -gy / norm], axis=1).astype(np.float64)


def _texture_correlation(
    image: np.ndarray, disp: np.ndarray, interior: np.ndarray, lags: int
) -> np.ndarray:
    """Correlations ``ρ_x(τ), ρ_y(τ)`` ``(2, lags + 1)``, τ = 0…lags px, of the image texture
    within surfaces, along x and along y.

    From interior anchor pixels on a regular grid (about `_CORRELATION_ANCHORS` of them),
    pairs at horizontal (row 0) or vertical (row 1) lag τ count when both pixels are interior
    and their disparities agree to within ``0.5 + 0.15·τ`` px; colour residuals are taken from
    the anchors' mean. Tapered by ``cos²(π/2 · τ / _CORRELATION_LAGS)``. An untextured image
    (or axis) gives ``ρ = δ(τ)``.
    """
    h, w = disp.shape
    stride = max(1, int(math.sqrt(h * w / _CORRELATION_ANCHORS)))
    ay, ax = np.mgrid[0:h:stride, 0:w:stride]
    keep = interior[ay, ax]
    anchor_y, anchor_x = ay[keep][:, None], ax[keep][:, None]
    rgb, flat_int, flat_disp = image.reshape(-1, 3), interior.ravel(), disp.ravel()
    anchor = anchor_y * w + anchor_x
    a_rgb, a_disp = rgb[anchor], flat_disp[anchor]
    mean = a_rgb.mean(axis=(0, 1)) if a_rgb.size else np.zeros(3, np.float32)
    a_resid = a_rgb - mean
    tau = np.arange(lags + 1)
    num, den = np.zeros((2, lags + 1)), np.zeros((2, lags + 1))
    for axis, (py, px) in enumerate(
        ((anchor_y + 0 * tau, anchor_x + tau), (anchor_y + tau, anchor_x + 0 * tau))
    ):
        inside = (px < w) & (py < h)
        partner = np.minimum(py, h - 1) * w + np.minimum(px, w - 1)
        pair = inside & flat_int[partner]
        pair &= np.abs(flat_disp[partner] - a_disp) <= 0.5 + 0.15 * tau
        prod = ((rgb[partner] - mean) * a_resid).sum(axis=2)
        num[axis] = np.where(pair, prod, 0.0).sum(axis=0)
        den[axis] = pair.sum(axis=0)
    cov = num / np.maximum(den, 1.0)
    rho = np.zeros((2, lags + 1))
    rho[:, 0] = 1.0
    for axis in range(2):
        if cov[axis, 0] > 1e-12:
            rho[axis] = np.clip(cov[axis] / cov[axis, 0], -1.0, 1.0)
    return rho * np.cos(np.minimum(np.arange(lags + 1) / _CORRELATION_LAGS, 1.0) * math.pi / 2) ** 2


def _kriging_tables(rho: np.ndarray, max_depth_px: float) -> np.ndarray:
    """Simple-kriging weights ``(2, S, M + 1, T, 1 + M)`` for points behind an edge pixel.

    Index ``[with_own, lag, m, t]``: samples at 0 (the edge pixel, when ``with_own``) and at
    ``lag + 1 … lag + m`` along the normal; the target at ``−t·_DEPTH_STEP_PX``. The last
    axis is the weight of each residual slot (slot 0: the edge pixel).
    """
    m_max = _LINE_SAMPLES
    depths = np.arange(0.0, max_depth_px + _DEPTH_STEP_PX, _DEPTH_STEP_PX)
    lag_axis = np.arange(rho.size, dtype=np.float64)

    def corr(tau: np.ndarray) -> np.ndarray:
        return np.interp(np.abs(tau), lag_axis, rho, right=0.0)

    out = np.zeros((2, _LINE_START_PX, m_max + 1, depths.size, 1 + m_max))
    for with_own in (0, 1):
        for lag in range(_LINE_START_PX):
            for m in range(m_max + 1):
                pos = np.concatenate([[0.0] * with_own, lag + 1.0 + np.arange(m)])
                if pos.size == 0:
                    continue
                a = corr(pos[:, None] - pos[None, :]) + _KRIGING_NUGGET * np.eye(pos.size)
                b = corr(-depths[:, None] - pos[None, :])
                w = np.linalg.solve(a, b.T).T
                slots = ([0] if with_own else []) + list(range(1, m + 1))
                out[with_own, lag, m][:, slots] = w
    return out.astype(np.float32)


# ----------------------------------------------------------------------------- baselines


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


# ----------------------------------------------------------------------------- entry points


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


# ----------------------------------------------------------------------------- noise


_EXACT_POISSON_BELOW = 20.0
"""Expected photon counts below this are drawn exactly; above, by the skew-corrected normal."""


def add_poisson_noise(
    image_linear: np.ndarray, peak_photons: float, rng: np.random.Generator
) -> np.ndarray:
    """Shot noise: ``Poisson(λ·x)/λ`` for linear x in [0, 1], λ = photons at full scale.

    Counts with mean ``μ = λ·x < _EXACT_POISSON_BELOW`` are exact Poisson draws
    (`numpy.random.Generator.poisson`, slow for large means). Larger means use the normal
    approximation with the first Cornish–Fisher (skewness) term, rounded to an integer:
    ``⌊μ + √μ·z + (z² − 1)/6 + ½⌋`` with z standard normal. From μ = 20 up this matches the
    Poisson mean, variance (+0.8 % at μ = 20, less above) and skewness, and its total
    variation distance to the Poisson law is ≈ 0.001 (the plain normal approximation: 0.03
    at μ = 20, 0.005 at μ = 1000). One normal per pixel is drawn first, then the exact draws,
    so the result is deterministic for a given ``rng`` state.

    Returns float32 linear RGB clipped to [0, 1].
    """
    if peak_photons <= 0:
        raise InputError(f"noise peak must be positive, got {peak_photons}")
    mean = np.clip(np.asarray(image_linear, dtype=np.float32), 0.0, 1.0)
    mean *= np.float32(peak_photons)
    z = rng.standard_normal(mean.shape, dtype=np.float32)
    counts = np.sqrt(mean) * z
    counts += mean
    z *= z
    z -= np.float32(1.0)
    z *= np.float32(1.0 / 6.0)
    counts += z
    counts += np.float32(0.5)
    np.floor(counts, out=counts)
    small = mean < _EXACT_POISSON_BELOW
    counts[small] = rng.poisson(mean[small])
    counts *= np.float32(1.0 / peak_photons)
    return np.clip(counts, 0.0, 1.0, out=counts)


def add_poisson_noise_srgb(
    image_srgb: np.ndarray, peak_photons: float, rng: np.random.Generator
) -> np.ndarray:
    """`add_poisson_noise` on an sRGB image (decode, noise in linear light, re-encode)."""
    linear = srgb_to_linear(np.asarray(image_srgb, dtype=np.float32))
    return linear_to_srgb(add_poisson_noise(linear, peak_photons, rng)).astype(np.float32)
