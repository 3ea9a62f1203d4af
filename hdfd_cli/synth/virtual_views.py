"""The machinery of the ``virtual`` renderer (:func:`hdfd_cli.synth.defocus.defocus_virtual`):
per-pixel sample tables pre-filtered to each pixel's footprint of one lens cell, forward
warps into the lens views with a z-buffer and the background fill of disocclusions
(:class:`Warper`), and the merge of the footprint levels. The renderer is described in
:mod:`hdfd_cli.synth.defocus`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

_BLURRED_FOOTPRINT_PX = 1.5  # cell footprints from here on are anti-aliased by the post-filter


_POST_STEP_PX = 0.5  # post-filter width quantisation


_FILL_FACTOR = 4.0  # hidden surfaces' prior mean: local mean over FILL_FACTOR·|shift| px


def sample_table(image: np.ndarray, shift_px: np.ndarray, cell: float) -> np.ndarray:
    """What one view sample carries, per source pixel: ``(H·W, 9)`` float32.

    Columns: linear RGB (pre-filtered to the pixel's footprint); RGB again where the pixel is
    *blurred* (its footprint of one lens cell ≥ 1.5 px), else 0; the blurred flag; ``|shift|``
    where blurred; ``|shift|``. Accumulated over views these give the total colour, the blurred
    layer (premultiplied) with its coverage and mean shift, and a "moved at all" indicator.
    Disocclusion samples take the row of the surface they extend, with its colour replaced
    (`Continuation.paint`).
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


def merge_layers(acc: np.ndarray, cell: float) -> np.ndarray:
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


def interior_mask(shift_px: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool: pixels whose 3×3 neighbourhood has no depth edge (shift spread ≤ 0.5 px).

    Edge pixels may mix two surfaces' colours (anti-aliased silhouettes), so they are never
    used as evidence for a hidden surface's texture.
    """
    square = np.ones((3, 3), np.uint8)
    return cv2.dilate(shift_px, square) - cv2.erode(shift_px, square) <= 0.5


def edge_means(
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


class Warper:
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
