"""Lenslet images → 4D light fields: calibration, devignetting, demosaicing, slicing, refocus.

Geometry (sensor pixel coordinates, pixel centres at integers, x right, y down). A lenslet grid
is an affine lattice::

    centre(k, r) = origin + (k + s·(r mod 2))·col_step + r·row_step,   s = ½ (hex) or 0 (square)

The decoder uses the largest rectangle of lenslets (rows × lenslets per row, in lattice
coordinates) whose disks lie inside the sensor (`frame_grid`); row 0 is its top row, lenslet
(0, 0) its top-left. Views are sampled at ``centre + ((u − c)·â + (v − c)·n̂)·step`` where â
is the row direction, n̂ its normal (pointing down), ``step = pitch / n_views`` and c = (n − 1)/2.

Spatial resampling ("dehex"): output pixels are square with the size of one lenslet row
spacing; pixel (X, r) lies at lattice abscissa ``X·w`` (w = row spacing / pitch ≈ √3/2 on a
hexagonal grid, 1 on a square grid); each row is interpolated along x only (cubic).

Radiometry: raw and white image are demosaiced separately (OpenCV bilinear Bayer) and every
sample is the ratio (raw − black) / (white − black) of the two, which devignets. The division
also cancels the sensor's per-channel response, which the metadata's white-balance gains
assume is still there, so the white image's channel levels are put back first (as LFToolbox
does with ``SensorNormalizeRBGains``); then camera RGB → linear sRGB primaries is
``ccm @ diag(wb_gains)`` (`ratio_matrix`).
Light fields are float32 (V, U, H, W, 3) *linear* RGB; display images are sRGB-encoded.

This module prepares a capture (devignetting, demosaicing, colour) and samples views and
refocuses; the lattice is `hdfd_cli.lightfield.lattice` and the calibration
`hdfd_cli.lightfield.calibrate`, whose public names are re-exported here. No torch here
(numpy + OpenCV only).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lightfield.calibrate import HALF_WINDOWS as HALF_WINDOWS
from hdfd_cli.lightfield.calibrate import MosaicSampler as MosaicSampler
from hdfd_cli.lightfield.calibrate import calibrate_from_raw as calibrate_from_raw
from hdfd_cli.lightfield.calibrate import calibrate_from_white as calibrate_from_white
from hdfd_cli.lightfield.calibrate import normalised_mosaic as normalised_mosaic
from hdfd_cli.lightfield.calibrate import radial_profile as radial_profile
from hdfd_cli.lightfield.calibrate import refine_grid as refine_grid
from hdfd_cli.lightfield.calibrate import site_names as site_names
from hdfd_cli.lightfield.calibrate import synthetic_white as synthetic_white
from hdfd_cli.lightfield.lattice import EDGE_MARGIN_PITCH as EDGE_MARGIN_PITCH
from hdfd_cli.lightfield.lattice import PROFILE_STEP_PX as PROFILE_STEP_PX
from hdfd_cli.lightfield.lattice import RIM_GUARD_PX as RIM_GUARD_PX
from hdfd_cli.lightfield.lattice import LensletGrid as LensletGrid
from hdfd_cli.lightfield.lattice import fit_lattice as fit_lattice
from hdfd_cli.lightfield.lattice import frame_grid as frame_grid
from hdfd_cli.lightfield.lattice import grid_from_metadata as grid_from_metadata
from hdfd_cli.lightfield.lattice import lattice_coords as lattice_coords
from hdfd_cli.lightfield.lattice import lattice_points as lattice_points
from hdfd_cli.lightfield.lattice import lenslets_inside as lenslets_inside
from hdfd_cli.lightfield.lattice import output_to_sensor as output_to_sensor
from hdfd_cli.lightfield.lattice import view_offset_between as view_offset_between
from hdfd_cli.lightfield.metadata import FrameInfo, RawFormat

logger = logging.getLogger(__name__)

_BAYER_TO_CV = {
    "BGGR": cv2.COLOR_BayerBGGR2RGB,
    "GRBG": cv2.COLOR_BayerGRBG2RGB,
    "RGGB": cv2.COLOR_BayerRGGB2RGB,
    "GBRG": cv2.COLOR_BayerGBRG2RGB,
}


# ---------------------------------------------------------------------------------------------
# decoding


@dataclass
class Prepared:
    """A capture ready for view sampling.

    Attributes:
        linear: float32 (H, W, 3) devignetted linear RGB of the whole lenslet image:
            ``ratio_matrix @ (demosaic(raw) − black) / (demosaic(white) − black)``, 0 where the
            white image is dark (below 2 % of its range).
        info, grid: capture metadata and lenslet grid.
        base_x, base_y: float32 (n_rows, n_cols + 4) sensor centres of lenslets k = −2 … n_cols+1.
        dehex: the (map_x, map_y) of the row-wise resampling to square pixels.
        white_is_synthetic: the white image was drawn from the grid (no devignetting).
    """

    linear: np.ndarray
    info: FrameInfo
    grid: LensletGrid
    base_x: np.ndarray
    base_y: np.ndarray
    dehex: tuple[np.ndarray, np.ndarray]
    white_is_synthetic: bool = False


def _levels_rgb(fmt: RawFormat) -> tuple[np.ndarray, np.ndarray]:
    """(black, white − black) per RGB channel, digital numbers."""
    black = np.array([fmt.black["r"], 0.5 * (fmt.black["gr"] + fmt.black["gb"]), fmt.black["b"]])
    white = np.array([fmt.white["r"], 0.5 * (fmt.white["gr"] + fmt.white["gb"]), fmt.white["b"]])
    return black.astype(np.float32), np.maximum(white - black, 1.0).astype(np.float32)


def demosaic(dn: np.ndarray, fmt: RawFormat) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear demosaic (OpenCV) at 16-bit scale.

    Returns:
        (uint16 (H, W, 3) RGB scaled by 2^(16 − bits), black (3,), span white − black (3,)),
        levels in the same scaled units.
    """
    code = _BAYER_TO_CV.get(fmt.bayer.upper())
    if code is None:
        raise FormatError(f"unsupported Bayer pattern {fmt.bayer}")
    shift = max(16 - fmt.bits, 0)
    scaled = dn if shift == 0 else np.left_shift(dn, shift, dtype=np.uint16)
    black, span = _levels_rgb(fmt)
    mul = np.float32(1 << shift)
    return cv2.cvtColor(scaled, code), black * mul, span * mul


def white_response(white_dn: np.ndarray, fmt: RawFormat) -> np.ndarray:
    """Per-channel level (r, g, b) of a white image relative to green, from its mean per site.

    Every channel of a white image has the same shape (micro-image disks × vignetting), so
    the ratio of the means is the sensor's channel response to the calibration light.
    """
    level = {}
    for (dy, dx), site in zip(((0, 0), (0, 1), (1, 0), (1, 1)), site_names(fmt.bayer), strict=True):
        b, w = fmt.black[site], fmt.white[site]
        mean = float(white_dn[dy::2, dx::2][::2, ::2].mean())  # every other site: ample
        level[site] = (mean - b) / max(w - b, 1.0)
    g = max(0.5 * (level["gr"] + level["gb"]), 1e-6)
    return np.array([level["r"] / g, 1.0, level["b"] / g], np.float32).clip(1e-3, None)


def ratio_matrix(info: FrameInfo, white_info: FrameInfo, response: np.ndarray) -> np.ndarray:
    """3×3 matrix turning ``(raw − b_r) / (white − b_w)`` (digital numbers) into linear sRGB.

    ``color_matrix(info) · diag(response) · diag(s_w / s_r)``: the level spans s make both
    images relative to their white levels, and `response` puts the sensor's channel
    response back, which the division by the white image removed, so that the metadata's
    white-balance gains (made for raw sensor values) are applied exactly once.
    """
    _, s_r = _levels_rgb(info.raw)
    _, s_w = _levels_rgb(white_info.raw)
    scale = np.diag(np.asarray(response, np.float32) * s_w / s_r)
    return (color_matrix(info) @ scale).astype(np.float32)


def devignetted(
    raw_dn: np.ndarray,
    info: FrameInfo,
    white_dn: np.ndarray,
    white_info: FrameInfo,
    band_rows: int = 512,
) -> np.ndarray:
    """Linear RGB (H, W, 3) float32, not clipped: `ratio_matrix` applied to raw / white.

    ``(raw − b_r) / (white − b_w)`` per demosaiced channel; white samples below 2 % of their
    range give 0. Works in bands of rows (demosaiced with a 2-row overlap) to bound memory.
    """
    h, w = raw_dn.shape
    out = np.empty((h, w, 3), np.float32)
    m = ratio_matrix(info, white_info, white_response(white_dn, white_info.raw))
    for y0 in range(0, h, band_rows):
        y1 = min(h, y0 + band_rows)
        p0, p1 = max(0, y0 - 2), min(h, y1 + 2)
        num, b_r, _ = demosaic(raw_dn[p0:p1], info.raw)
        den, b_w, sw16 = demosaic(white_dn[p0:p1], white_info.raw)
        num = cv2.subtract(num[y0 - p0 : y1 - p0], (*b_r.tolist(), 0.0), dtype=cv2.CV_32F)
        den = cv2.subtract(den[y0 - p0 : y1 - p0], (*b_w.tolist(), 0.0), dtype=cv2.CV_32F)
        dark = 0.02 * float(sw16.min())
        cv2.threshold(den, dark, 0.0, cv2.THRESH_TOZERO, dst=den)
        with np.errstate(divide="ignore"):
            np.reciprocal(den, out=den)  # inf where the white image is dark ...
        cv2.threshold(den, 1.0 / dark, 0.0, cv2.THRESH_TOZERO_INV, dst=den)  # ... then 0
        cv2.transform(cv2.multiply(num, den), m, dst=out[y0:y1])
    return out


def prepare(
    raw_dn: np.ndarray,
    info: FrameInfo,
    white_dn: np.ndarray,
    white_info: FrameInfo,
    grid: LensletGrid,
    white_is_synthetic: bool = False,
) -> Prepared:
    """Devignette, demosaic and colour-correct one capture for `sample_view`."""
    linear = devignetted(raw_dn, info, white_dn, white_info)
    k = np.arange(-2, grid.n_cols + 2)
    kg, rg = np.meshgrid(k, np.arange(grid.n_rows))
    x, y = grid.centres(kg, rg)
    return Prepared(
        linear,
        info,
        grid,
        x.astype(np.float32),
        y.astype(np.float32),
        _dehex_maps(grid),
        white_is_synthetic,
    )


def view_step_px(grid: LensletGrid, n_views: int) -> float:
    """Sensor px between neighbouring views inside a micro-image (pitch / n_views)."""
    return grid.pitch_px / n_views


def view_offset_px(grid: LensletGrid, n_views: int, v: int, u: int) -> tuple[float, float]:
    """Sensor (dx, dy) of view (v, u)'s sample from its lenslet centre."""
    c = (n_views - 1) / 2
    step = view_step_px(grid, n_views)
    ax, ay = np.asarray(grid.col_step_xy) / grid.pitch_px
    du, dv = (u - c) * step, (v - c) * step
    return float(du * ax - dv * ay), float(du * ay + dv * ax)


def _dehex_maps(grid: LensletGrid):
    h, w = grid.out_size_hw
    xs = np.arange(w, dtype=np.float64) * grid.width_units
    r = np.arange(h)
    shift = 0.5 * np.mod(r, 2)[:, None] if grid.hexagonal else 0.0
    mapx = np.broadcast_to(xs[None, :] - shift + 2, (h, w)).astype(np.float32)
    mapy = np.repeat(r[:, None].astype(np.float32), w, axis=1)
    return mapx, mapy


def color_matrix(info: FrameInfo) -> np.ndarray:
    """3×3 camera RGB → linear sRGB-primaries matrix: ccm @ diag(white-balance gains)."""
    return (info.color.matrix() @ np.diag(info.color.wb_gains)).astype(np.float32)


def sample_view(prep: Prepared, n_views: int, v: int, u: int) -> np.ndarray:
    """Decode one sub-aperture view: linear RGB float32 (H, W, 3), not clipped.

    Bilinear sampling at every lenslet centre + the view's offset, then row-wise cubic
    resampling of the hexagonal rows onto square pixels.
    """
    dx, dy = view_offset_px(prep.grid, n_views, v, u)
    mx = prep.base_x + np.float32(dx)
    my = prep.base_y + np.float32(dy)
    rows = cv2.remap(prep.linear, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.remap(rows, *prep.dehex, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)


def sample_views_direct(
    raw_dn: np.ndarray,
    info: FrameInfo,
    white_dn: np.ndarray,
    white_info: FrameInfo,
    grid: LensletGrid,
    n_views: int,
    views: Iterable[tuple[int, int]],
) -> dict[tuple[int, int], np.ndarray]:
    """Decode a few views without devignetting the whole image (e.g. a right central view).

    Demosaiced raw and white are sampled separately at the view positions and divided there
    (normalised interpolation); otherwise as `sample_view`.

    Returns:
        (v, u) → linear RGB float32 (H, W, 3), not clipped.
    """
    raw_rgb, b_r, _ = demosaic(raw_dn, info.raw)
    white_rgb, b_w, s_w = demosaic(white_dn, white_info.raw)
    k = np.arange(-2, grid.n_cols + 2)
    kg, rg = np.meshgrid(k, np.arange(grid.n_rows))
    bx, by = (a.astype(np.float32) for a in grid.centres(kg, rg))
    dehex = _dehex_maps(grid)
    m = ratio_matrix(info, white_info, white_response(white_dn, white_info.raw))
    out = {}
    for v, u in views:
        dx, dy = view_offset_px(grid, n_views, v, u)
        mx, my = bx + np.float32(dx), by + np.float32(dy)
        num = cv2.remap(raw_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        den = cv2.remap(white_rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        num = num.astype(np.float32) - b_r
        den = den.astype(np.float32) - b_w
        ratio = np.divide(num, den, out=np.zeros_like(num), where=den > 0.02 * s_w)
        rows = cv2.transform(ratio, m)
        out[(v, u)] = cv2.remap(rows, *dehex, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    return out


def iter_views(
    prep: Prepared, n_views: int, views: Iterable[tuple[int, int]]
) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield (v, u, linear view) for each requested view."""
    for v, u in views:
        yield v, u, sample_view(prep, n_views, v, u)


@dataclass
class LightField:
    """A decoded light field.

    Attributes:
        views: float32 (V, U, H, W, 3) linear RGB, clipped to [0, 1] (unless decoded with
            ``clip=False``).
        weight: float32 (V, U) white-image level at each view's sample (1 at the centre).
        valid: bool (V, U) views whose samples lie inside the lit micro-image (see
            `LensletGrid.view_valid`); the others mix in neighbouring lenslets' light.
        step_px: sensor px between neighbouring views.
    """

    views: np.ndarray
    weight: np.ndarray
    valid: np.ndarray
    step_px: float

    @property
    def n_views(self) -> int:
        return self.views.shape[0]

    def central(self) -> np.ndarray:
        c = self.n_views // 2
        return self.views[c, c]


def decode_lightfield(prep: Prepared, n_views: int, clip: bool = True) -> LightField:
    """Decode all n_views × n_views views of a prepared capture.

    With `clip` False the views keep the linear values `sample_view` gives (highlights above
    1 and the matrix's negatives): exactly the arrays a streaming decoder would see.
    """
    h, w = prep.grid.out_size_hw
    views = np.empty((n_views, n_views, h, w, 3), np.float32)
    weight = np.zeros((n_views, n_views), np.float32)
    grid_vu = [(v, u) for v in range(n_views) for u in range(n_views)]
    valid = np.zeros((n_views, n_views), bool)
    for v, u, view in iter_views(prep, n_views, grid_vu):
        if clip:
            np.clip(view, 0.0, 1.0, out=views[v, u])
        else:
            views[v, u] = view
        weight[v, u] = prep.grid.view_weight(n_views, v, u)
        valid[v, u] = prep.grid.view_valid(n_views, v, u)
    return LightField(views, weight, valid, view_step_px(prep.grid, n_views))


def aperture_views(n_views: int, aperture_views_radius: float) -> list[tuple[int, int]]:
    """Views (v, u) with (u − c)² + (v − c)² ≤ radius² (c = centre index)."""
    c = (n_views - 1) / 2
    rad2 = aperture_views_radius**2 + 1e-9
    return [
        (v, u)
        for v in range(n_views)
        for u in range(n_views)
        if (u - c) ** 2 + (v - c) ** 2 <= rad2
    ]


def shift_view(view: np.ndarray, du: float, dv: float, disparity_px_per_view: float) -> np.ndarray:
    """Resample a view so points of the given disparity align with the central view.

    A point of per-view disparity δ appears in view (u, v) at x − (u − c)·δ; the result is
    ``view(x − du·δ, y − dv·δ)`` with du = u − c, dv = v − c (bilinear, edges replicated).
    """
    m = np.array(
        [[1, 0, -du * disparity_px_per_view], [0, 1, -dv * disparity_px_per_view]], np.float32
    )
    h, w = view.shape[:2]
    return cv2.warpAffine(
        view,
        m,
        (w, h),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


class RefocusAccumulator:
    """Shift-and-add refocus, one view at a time (linear light, mean over accepted views)."""

    def __init__(self, n_views: int, disparity_px_per_view: float):
        self.c = (n_views - 1) / 2
        self.disparity = float(disparity_px_per_view)
        self.total: np.ndarray | None = None
        self.count = 0

    def add(self, v: int, u: int, view_linear: np.ndarray) -> None:
        shifted = shift_view(view_linear, u - self.c, v - self.c, self.disparity)
        if self.total is None:
            self.total = shifted
        else:
            self.total += shifted
        self.count += 1

    def result(self) -> np.ndarray:
        if self.total is None:
            raise InputError("refocus: no views inside the aperture")
        return (self.total / self.count).astype(np.float32)


def refocus(
    views: np.ndarray,
    disparity_px_per_view: float,
    aperture_views_radius: float,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Shift-and-add refocus of a (V, U, H, W, 3) linear light field over a disk of views.

    Points of per-view disparity δ get a blur disk of radius ``aperture·|δ − disparity|`` px.
    """
    n = views.shape[0]
    acc = RefocusAccumulator(n, disparity_px_per_view)
    for v, u in aperture_views(n, aperture_views_radius):
        if valid is None or valid[v, u]:
            acc.add(v, u, views[v, u])
    return acc.result()
