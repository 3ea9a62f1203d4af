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

No torch here (numpy + OpenCV only).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace

import cv2
import numpy as np

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lightfield.container import FrameInfo, MlaModel, RawFormat

logger = logging.getLogger(__name__)

_BAYER_TO_CV = {
    "BGGR": cv2.COLOR_BayerBGGR2RGB,
    "GRBG": cv2.COLOR_BayerGRBG2RGB,
    "RGGB": cv2.COLOR_BayerRGGB2RGB,
    "GBRG": cv2.COLOR_BayerGBRG2RGB,
}
#: lenslets whose centre is closer than this fraction of the pitch to an edge are not used
EDGE_MARGIN_PITCH = 0.45
#: a view is "valid" when its sample lies this far inside the lit micro-image radius (px):
#: bilinear demosaicing and sampling reach one pixel, beyond that neighbours' light mixes in
RIM_GUARD_PX = 1.0
#: half-sizes (lenslets) of the growing fitting windows of `refine_grid`
HALF_WINDOWS = (6, 20, 60, 200, 10**6)
#: radial step of the micro-image profile (px)
PROFILE_STEP_PX = 0.25


# ---------------------------------------------------------------------------------------------
# lattice


@dataclass(frozen=True)
class LensletGrid:
    """An affine lenslet lattice and the part of it the decoder uses.

    Attributes:
        origin_xy: sensor px of lenslet (0, 0).
        col_step_xy: sensor px from a lenslet to the next one in its row (length = pitch).
        row_step_xy: sensor px from a row to the next, without the hexagonal half shift.
        hexagonal: odd rows are shifted by half a pitch along the row.
        n_rows, n_cols: rows used and lenslets used per row.
        residual_px: median distance of measured centres from the fitted lattice (NaN if none).
        source: how it was obtained ("white", "metadata", "metadata+raw").
        lit_radius_px: radius where the white image's micro-image profile falls to one half.
        profile: that radial profile (steps of `PROFILE_STEP_PX`), 1 at the centre.
        lenslets_inside: lenslets whose disk lies inside the sensor (0 if not framed).
    """

    origin_xy: tuple[float, float]
    col_step_xy: tuple[float, float]
    row_step_xy: tuple[float, float]
    hexagonal: bool
    n_rows: int = 0
    n_cols: int = 0
    residual_px: float = float("nan")
    source: str = ""
    lit_radius_px: float = float("nan")
    profile: tuple[float, ...] = ()
    lenslets_inside: int = 0

    @property
    def pitch_px(self) -> float:
        return float(math.hypot(*self.col_step_xy))

    @property
    def row_spacing_px(self) -> float:
        return float(math.hypot(*self.row_step_xy))

    @property
    def rotation_rad(self) -> float:
        return float(math.atan2(self.col_step_xy[1], self.col_step_xy[0]))

    @property
    def width_units(self) -> float:
        """Output pixel width in pitches (row spacing / pitch on hex grids, 1 on square grids)."""
        return self.row_spacing_px / self.pitch_px if self.hexagonal else 1.0

    @property
    def coverage(self) -> float:
        """Fraction of the lenslets inside the sensor that the rectangle decodes (NaN unframed)."""
        if not self.lenslets_inside:
            return float("nan")
        return self.n_rows * self.n_cols / self.lenslets_inside

    @property
    def out_size_hw(self) -> tuple[int, int]:
        """(H, W) of the decoded views."""
        return self.n_rows, int(math.floor((self.n_cols - 1) / self.width_units + 1e-9)) + 1

    def centres(self, k: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sensor (x, y) of lenslets (k, r) (float64 arrays of the broadcast shape)."""
        k = np.asarray(k, dtype=np.float64)
        r = np.asarray(r, dtype=np.float64)
        kk = k + (0.5 * np.mod(r, 2) if self.hexagonal else 0.0)
        (ox, oy), (ax, ay), (px, py) = self.origin_xy, self.col_step_xy, self.row_step_xy
        return ox + kk * ax + r * px, oy + kk * ay + r * py

    def summary(self) -> dict:
        """JSON-ready calibration figures."""
        return {
            "origin_xy_px": [round(v, 4) for v in self.origin_xy],
            "pitch_px": round(self.pitch_px, 5),
            "row_spacing_px": round(self.row_spacing_px, 5),
            "rotation_rad": round(self.rotation_rad, 7),
            "hexagonal": self.hexagonal,
            "lenslets_rows_cols": [self.n_rows, self.n_cols],
            "lenslets_inside_sensor": self.lenslets_inside,
            "coverage": None if math.isnan(self.coverage) else round(self.coverage, 5),
            "fit_residual_px": None if math.isnan(self.residual_px) else round(self.residual_px, 4),
            "source": self.source,
            "lit_radius_px": None
            if math.isnan(self.lit_radius_px)
            else round(self.lit_radius_px, 3),
        }

    def view_radius_px(self, n_views: int, v: int, u: int) -> float:
        """Distance of view (v, u)'s sample from its lenslet centre, sensor px."""
        c = (n_views - 1) / 2
        return float(math.hypot(u - c, v - c) * self.pitch_px / n_views)

    def view_weight(self, n_views: int, v: int, u: int) -> float:
        """White-image level at view (v, u)'s sample relative to the centre (radial profile)."""
        if not self.profile:
            return 1.0
        rho = self.view_radius_px(n_views, v, u) / PROFILE_STEP_PX
        return float(np.interp(rho, np.arange(len(self.profile)), self.profile, right=0.0))

    def view_valid(self, n_views: int, v: int, u: int) -> bool:
        """True when the sample lies inside the lit micro-image by at least `RIM_GUARD_PX`."""
        lit = self.lit_radius_px if not math.isnan(self.lit_radius_px) else 0.45 * self.pitch_px
        return self.view_radius_px(n_views, v, u) <= lit - RIM_GUARD_PX


def grid_from_metadata(mla: MlaModel, width: int, height: int) -> LensletGrid:
    """The lattice the metadata describes (a lattice point at the image centre + sensorOffset).

    Convention (uncertain for real cameras, refined afterwards): image centre ((W−1)/2, (H−1)/2),
    pitch projected from the exit pupil, rotation counter-clockwise in image axes.
    """
    pitch = mla.lens_pitch_m / mla.pixel_pitch_m
    z = mla.sensor_offset_m[2]
    if mla.exit_pupil_z_m:
        pitch *= (mla.exit_pupil_z_m + z) / mla.exit_pupil_z_m
    th = mla.rotation_rad
    a = pitch * mla.scale_xy[0]
    p = pitch * mla.scale_xy[1] * (math.sqrt(3) / 2 if mla.hexagonal else 1.0)
    ox = (width - 1) / 2 + mla.sensor_offset_m[0] / mla.pixel_pitch_m
    oy = (height - 1) / 2 + mla.sensor_offset_m[1] / mla.pixel_pitch_m
    return LensletGrid(
        (ox, oy),
        (a * math.cos(th), a * math.sin(th)),
        (-p * math.sin(th), p * math.cos(th)),
        mla.hexagonal,
        source="metadata",
    )


def lattice_coords(
    grid: LensletGrid, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous lattice coordinates (kk, r) of sensor points (kk = k + half shift)."""
    m = np.array([grid.col_step_xy, grid.row_step_xy], dtype=np.float64).T
    inv = np.linalg.inv(m)
    dx = np.asarray(x, np.float64) - grid.origin_xy[0]
    dy = np.asarray(y, np.float64) - grid.origin_xy[1]
    return inv[0, 0] * dx + inv[0, 1] * dy, inv[1, 0] * dx + inv[1, 1] * dy


def _lattice_points(grid: LensletGrid, width: int, height: int, pad: int = 2):
    """All lattice indices (k, r) whose centres may fall on a width×height sensor."""
    cx = np.array([0, width - 1, 0, width - 1], np.float64)
    cy = np.array([0, 0, height - 1, height - 1], np.float64)
    kk, rr = lattice_coords(grid, cx, cy)
    r = np.arange(math.floor(rr.min()) - pad, math.ceil(rr.max()) + pad + 1)
    k = np.arange(math.floor(kk.min()) - pad, math.ceil(kk.max()) + pad + 1)
    return np.meshgrid(k, r)


def lenslets_inside(grid: LensletGrid, width: int, height: int):
    """Lattice indices and centres of every lenslet whose disk lies inside the sensor.

    "Inside" means the centre is at least `EDGE_MARGIN_PITCH` pitches from every edge.

    Returns:
        (k, r, inside): int64 (R, C) index grids covering the sensor and bool (R, C) mask.
    """
    k, r = _lattice_points(grid, width, height)
    x, y = grid.centres(k, r)
    m = EDGE_MARGIN_PITCH * grid.pitch_px
    inside = (x >= m) & (x <= width - 1 - m) & (y >= m) & (y <= height - 1 - m)
    return k, r, inside


def _row_extents(grid: LensletGrid, k: np.ndarray, r: np.ndarray, inside: np.ndarray):
    """Per lattice row with inside lenslets: its index and the inside run's first/last abscissa.

    Abscissae are kk = k + half shift (lattice units along the row). Rows are convex runs
    (the sensor is convex), so first/last describe them fully.
    """
    kk = k + (0.5 * np.mod(r, 2) if grid.hexagonal else 0.0)
    rows = np.nonzero(inside.any(axis=1))[0]
    lo = np.array([kk[i][inside[i]].min() for i in rows])
    hi = np.array([kk[i][inside[i]].max() for i in rows])
    return r[rows, 0], lo, hi


def _best_rectangle(lo: np.ndarray, hi: np.ndarray) -> tuple[int, int, float, float]:
    """Rows [i0, i1] and abscissae [L, H] of the largest rectangle inside every row's run.

    The area counts lattice units: (rows) × (H − L + 1). O(rows²) with numpy, ≈10 ms for the
    Illum's 434 rows.
    """
    best = (-1.0, 0, 0, 0.0, 0.0)
    n = len(lo)
    for i0 in range(n):
        lmax = np.maximum.accumulate(lo[i0:])
        hmin = np.minimum.accumulate(hi[i0:])
        area = (np.arange(1, n - i0 + 1)) * np.maximum(hmin - lmax + 1, 0)
        j = int(np.argmax(area))
        if area[j] > best[0]:
            best = (float(area[j]), i0, i0 + j, float(lmax[j]), float(hmin[j]))
    return best[1], best[2], best[3], best[4]


def frame_grid(grid: LensletGrid, width: int, height: int) -> LensletGrid:
    """Re-base a lattice on the largest rectangle of lenslets inside the sensor.

    The rectangle is taken in lattice coordinates (rows × lenslets per row), so a rotated
    lattice loses only the thin wedges at the sensor edges that no rectangle of whole rows can
    hold (≈1–2 % of the lenslets at 0.5°). Lenslet (0, 0) is the rectangle's top-left; the
    counts `n_rows`, `n_cols` and the coverage are recorded.

    Raises:
        InputError: fewer than 4 lenslets fit on the sensor.
    """
    k, r, inside = lenslets_inside(grid, width, height)
    if inside.sum() < 4:
        raise InputError(
            f"lenslet grid (pitch {grid.pitch_px:.2f} px) leaves no lenslet on the sensor"
        )
    rows, lo, hi = _row_extents(grid, k, r, inside)
    i0, i1, left, right = _best_rectangle(lo, hi)
    r0 = int(rows[i0])
    half = 0.5 * (r0 % 2) if grid.hexagonal else 0.0
    k0 = math.ceil(left - half - 1e-9)  # first lenslet of row r0 at or after `left`
    kk0 = k0 + half
    shifted = grid.hexagonal and i1 > i0  # some rows carry the half shift in the new frame
    n_cols = int(math.floor(right - kk0 - (0.5 if shifted else 0.0) + 1e-9)) + 1
    ox, oy = grid.centres(np.array(k0), np.array(r0))
    return replace(
        grid,
        origin_xy=(float(ox), float(oy)),
        n_rows=i1 - i0 + 1,
        n_cols=max(n_cols, 1),
        lenslets_inside=int(inside.sum()),
    )


def output_to_sensor(grid: LensletGrid) -> np.ndarray:
    """2×3 affine map from decoded-view pixels (X, Y) to sensor px: x = A @ (X, Y, 1).

    Pixel (X, Y) lies at lattice abscissa X·`width_units` of row Y (see module docstring).
    """
    col = np.asarray(grid.col_step_xy, np.float64) * grid.width_units
    row = np.asarray(grid.row_step_xy, np.float64)
    return np.stack([col, row, np.asarray(grid.origin_xy, np.float64)], axis=1)


def view_offset_between(ref: LensletGrid, other: LensletGrid) -> tuple[float, float]:
    """Where `other`'s view pixel (0, 0) lies in `ref`'s view pixels (X, Y), same sensor point.

    Two cameras of one model image the scene onto their sensors alike, so equal sensor
    positions are equal scene windows (up to the stereo disparity).
    """
    a = output_to_sensor(ref)
    d = np.linalg.solve(a[:, :2], np.asarray(other.origin_xy) - a[:, 2])
    return float(d[0]), float(d[1])


def fit_lattice(
    k: np.ndarray, r: np.ndarray, x: np.ndarray, y: np.ndarray, hexagonal: bool
) -> tuple[LensletGrid, np.ndarray]:
    """Least-squares affine lattice through measured centres (two passes, outliers dropped).

    Returns:
        (grid, residual distances px of the kept points).
    """
    kk = k + (0.5 * np.mod(r, 2) if hexagonal else 0.0)
    a = np.stack([np.ones_like(kk), kk, r.astype(np.float64)], axis=1)
    keep = np.ones(len(kk), bool)
    for _ in range(3):
        cx, *_ = np.linalg.lstsq(a[keep], x[keep], rcond=None)
        cy, *_ = np.linalg.lstsq(a[keep], y[keep], rcond=None)
        res = np.hypot(a @ cx - x, a @ cy - y)
        mad = np.median(res[keep]) + 1e-6
        keep = res < max(6 * mad, 0.05)
    grid = LensletGrid((cx[0], cy[0]), (cx[1], cy[1]), (cx[2], cy[2]), hexagonal)
    return grid, res[keep]


# ---------------------------------------------------------------------------------------------
# calibration


def normalised_mosaic(dn: np.ndarray, fmt: RawFormat) -> np.ndarray:
    """(dn − black) / (white − black) per Bayer site, float32 (H, W)."""
    out = np.empty(dn.shape, np.float32)
    for (dy, dx), site in zip(
        ((0, 0), (0, 1), (1, 0), (1, 1)), _site_names(fmt.bayer), strict=True
    ):
        b, w = fmt.black[site], fmt.white[site]
        out[dy::2, dx::2] = (dn[dy::2, dx::2].astype(np.float32) - b) / max(w - b, 1.0)
    return out


def _site_names(bayer: str) -> list[str]:
    """Lytro site names ("r", "gr", "gb", "b") of the 2×2 pattern positions."""
    names = []
    for i, c in enumerate(bayer.upper()):
        if c == "G":
            row_other = bayer.upper()[1 - i % 2 + 2 * (i // 2)]
            names.append("gr" if row_other == "R" else "gb")
        else:
            names.append(c.lower())
    return names


class MosaicSampler:
    """Random access to a Bayer mosaic with its four sites equalised, without building it.

    value(y, x) = (dn[y, x] − black[site]) · gain[site]; site = (y mod 2, x mod 2). The gains
    scale each site's 95th percentile to 1 (a white image's bright micro-image centres).
    """

    def __init__(self, data: np.ndarray, black: np.ndarray, gain: np.ndarray):
        self.data = data
        self.flat = data.reshape(-1)
        self.black = np.asarray(black, np.float32).reshape(4)
        self.gain = np.asarray(gain, np.float32).reshape(4)
        self.shape = data.shape

    @classmethod
    def from_white(cls, white_dn: np.ndarray, fmt: RawFormat) -> MosaicSampler:
        gains = np.ones((2, 2), np.float32)
        blacks = np.zeros((2, 2), np.float32)
        sites = ((0, 0), (0, 1), (1, 0), (1, 1))
        for (dy, dx), site in zip(sites, _site_names(fmt.bayer), strict=True):
            sub = white_dn[dy::2, dx::2]
            sample = sub[:: max(1, sub.shape[0] // 256), :: max(1, sub.shape[1] // 256)]
            blacks[dy, dx] = fmt.black[site]
            gains[dy, dx] = 1.0 / max(float(np.percentile(sample, 95)) - fmt.black[site], 1e-6)
        return cls(white_dn, blacks, gains)

    @classmethod
    def dense(cls, img: np.ndarray) -> MosaicSampler:
        return cls(img.astype(np.float32, copy=False), np.zeros(4), np.ones(4))

    def take(self, yi: np.ndarray, xi: np.ndarray) -> np.ndarray:
        """Values at integer (yi, xi) (must be inside the image)."""
        site = (yi & 1) * 2 + (xi & 1)
        vals = self.flat[yi * self.shape[1] + xi].astype(np.float32)
        return (vals - self.black[site]) * self.gain[site]

    def bilinear(self, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Bilinear values at real (y, x), clamped to the image."""
        h, w = self.shape
        y = np.clip(y, 0, h - 1.001)
        x = np.clip(x, 0, w - 1.001)
        y0, x0 = np.floor(y).astype(np.int64), np.floor(x).astype(np.int64)
        fy, fx = (y - y0).astype(np.float32), (x - x0).astype(np.float32)
        top = self.take(y0, x0) * (1 - fx) + self.take(y0, x0 + 1) * fx
        bottom = self.take(y0 + 1, x0) * (1 - fx) + self.take(y0 + 1, x0 + 1) * fx
        return top * (1 - fy) + bottom * fy

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """A dense float32 block [y0:y1, x0:x1]."""
        yy, xx = np.mgrid[y0:y1, x0:x1]
        return self.take(yy, xx)


def _centroids(img: MosaicSampler, x: np.ndarray, y: np.ndarray, radius: float):
    """Intensity-weighted centroids (weights value²) in disks of `radius` around (x, y).

    With `radius` = half a pitch the whole micro-image lies inside the disk, so the centroid
    is its centre whatever the starting point (a few iterations remove the truncation bias).
    """
    h_img, w_img = img.shape
    h = int(math.ceil(radius))
    oy, ox = np.mgrid[-h : h + 1, -h : h + 1]
    xi = np.clip(np.rint(x).astype(np.int64), h, w_img - 1 - h)
    yi = np.clip(np.rint(y).astype(np.int64), h, h_img - 1 - h)
    py = yi[:, None] + oy.ravel()[None, :]
    px = xi[:, None] + ox.ravel()[None, :]
    wgt = np.clip(img.take(py, px), 0, None)
    fx = (xi - x)[:, None] + ox.ravel()[None, :]
    fy = (yi - y)[:, None] + oy.ravel()[None, :]
    wgt *= wgt
    wgt[fx * fx + fy * fy > radius * radius] = 0.0
    tot = wgt.sum(axis=1) + 1e-12
    return x + (wgt * fx).sum(axis=1) / tot, y + (wgt * fy).sum(axis=1) / tot


def radial_profile(img: MosaicSampler, grid: LensletGrid, max_lenslets: int = 3000):
    """Median micro-image profile around the centres, normalised to 1 at the centre.

    Returns:
        (profile at radii 0, 0.25, 0.5 … pitch/2 px, radius px where it falls below one half).
    """
    k, r = np.meshgrid(np.arange(grid.n_cols), np.arange(grid.n_rows))
    stride = max(1, int(math.ceil(math.sqrt(k.size / max_lenslets))))
    cx, cy = grid.centres(k[::stride, ::stride].ravel(), r[::stride, ::stride].ravel())
    rho = np.arange(0, 0.5 * grid.pitch_px + 1e-9, PROFILE_STEP_PX)
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    px = cx[:, None, None] + rho[None, :, None] * np.cos(phi)[None, None, :]
    py = cy[:, None, None] + rho[None, :, None] * np.sin(phi)[None, None, :]
    vals = img.bilinear(py, px)
    prof = np.median(np.median(vals, axis=2), axis=0)
    prof = prof / max(float(prof[0]), 1e-6)
    below = np.nonzero(prof < 0.5)[0]
    if len(below) and below[0] > 0:  # linear interpolation of the half-level crossing
        i = below[0]
        t = (prof[i - 1] - 0.5) / max(prof[i - 1] - prof[i], 1e-9)
        radius = float(rho[i - 1] + t * PROFILE_STEP_PX)
    else:
        radius = float(rho[-1])
    return tuple(float(round(p, 4)) for p in prof), radius


def _with_profile(grid: LensletGrid, img: MosaicSampler) -> LensletGrid:
    prof, radius = radial_profile(img, grid)
    return replace(grid, profile=prof, lit_radius_px=radius)


def _coarse_offset(img: MosaicSampler, grid: LensletGrid) -> LensletGrid:
    """Shift the lattice within one cell to where the (blurred) image is brightest on average.

    Only a window of ±12 pitches around the sensor centre is blurred and searched.
    """
    h, w = img.shape
    p = grid.pitch_px
    half = int(12 * p)
    x0, y0 = max(0, w // 2 - half), max(0, h // 2 - half)
    crop = img.crop(y0, min(h, h // 2 + half), x0, min(w, w // 2 + half))
    smooth = cv2.GaussianBlur(crop, (0, 0), p / 4)
    k, r = np.meshgrid(np.arange(-8, 9), np.arange(-8, 9))
    kk0, r0 = lattice_coords(grid, np.array([(w - 1) / 2]), np.array([(h - 1) / 2]))
    x, y = grid.centres(k + int(np.rint(kk0[0])), r + int(np.rint(r0[0])))
    x, y = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    best, best_off = -1.0, (0.0, 0.0)
    for dy in np.arange(-0.5 * p, 0.5 * p, 0.5):
        for dx in np.arange(-0.5 * p, 0.5 * p, 0.5):
            v = cv2.remap(
                smooth,
                x + np.float32(dx),
                y + np.float32(dy),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
            )
            score = float(v.mean())
            if score > best:
                best, best_off = score, (float(dx), float(dy))
    o = grid.origin_xy
    return replace(grid, origin_xy=(o[0] + best_off[0], o[1] + best_off[1]))


def refine_grid(img: MosaicSampler, prior: LensletGrid, max_points: int = 5000) -> LensletGrid:
    """Refine a lattice on an image whose lenslet centres are bright (white image or similar).

    Fits on growing windows around the sensor centre so that a slightly wrong pitch or
    rotation in the prior cannot mislabel far lenslets. Returns an un-framed grid with the
    residual set.
    """
    h, w = img.shape
    grid = _coarse_offset(img, prior)
    kk0, r0 = lattice_coords(grid, np.array([(w - 1) / 2]), np.array([(h - 1) / 2]))
    kc, rc = int(np.rint(kk0[0])), int(np.rint(r0[0]))
    res = np.array([np.nan])
    for half in HALF_WINDOWS:
        k, r = _window_points(grid, kc, rc, half, w, h, max_points)
        x, y = grid.centres(k, r)
        for _ in range(3 if half <= 20 else 2):
            x, y = _centroids(img, x, y, 0.5 * grid.pitch_px)
        grid, res = fit_lattice(k, r, x, y, grid.hexagonal)
        if half >= 10**6:
            break
    return replace(grid, residual_px=float(np.median(res)))


def _window_points(grid, kc, rc, half, w, h, max_points):
    k, r = _lattice_points(grid, w, h)
    k, r = k.ravel(), r.ravel()
    sel = (np.abs(k - kc) <= half) & (np.abs(r - rc) <= half)
    x, y = grid.centres(k, r)
    m = 0.6 * grid.pitch_px
    sel &= (x >= m) & (x <= w - 1 - m) & (y >= m) & (y <= h - 1 - m)
    k, r = k[sel], r[sel]
    stride = max(1, int(math.ceil(math.sqrt(len(k) / max_points))))
    if stride > 1:
        keep = (np.mod(k, stride) == 0) & (np.mod(r, stride) == 0)
        k, r = k[keep], r[keep]
    return k, r


def calibrate_from_white(white_dn: np.ndarray, white_info: FrameInfo, mla: MlaModel) -> LensletGrid:
    """Lenslet grid from a white image (metadata lattice as the prior, refined on the image)."""
    fmt = white_info.raw
    img = MosaicSampler.from_white(white_dn, fmt)
    prior = grid_from_metadata(mla, fmt.width, fmt.height)
    grid = refine_grid(img, prior)
    grid = frame_grid(grid, fmt.width, fmt.height)
    return replace(_with_profile(grid, img), source="white")


def calibrate_from_raw(raw_dn: np.ndarray, info: FrameInfo) -> LensletGrid:
    """Lenslet grid without a white image: metadata lattice refined on the picture itself.

    The picture is divided by its local mean (a blur over several lenslets) so that the
    micro-image structure (bright centres, dark gaps) dominates the scene texture; the
    affine fit over thousands of lenslets averages out what texture remains.
    """
    fmt = info.raw
    sampler = MosaicSampler.from_white(raw_dn, fmt)
    flat = cv2.GaussianBlur(sampler.crop(0, fmt.height, 0, fmt.width), (0, 0), 0.7)
    local = cv2.GaussianBlur(flat, (0, 0), 2.0 * _pitch_guess(info))
    img = MosaicSampler.dense(flat / np.maximum(local, 1e-3))
    prior = grid_from_metadata(info.mla, fmt.width, fmt.height)
    grid = frame_grid(refine_grid(img, prior), fmt.width, fmt.height)
    return replace(_with_profile(grid, img), source="metadata+raw")


def _pitch_guess(info: FrameInfo) -> float:
    return info.mla.lens_pitch_m / info.mla.pixel_pitch_m


def synthetic_white(grid: LensletGrid, fmt: RawFormat) -> np.ndarray:
    """A white image (uint16 DN) drawn from the grid: a flat disk per lenslet, no vignetting."""
    h, w = fmt.height, fmt.width
    yy, xx = np.mgrid[0:h, 0:w]
    kk, rr = lattice_coords(grid, xx, yy)
    dist = _nearest_lenslet_distance(grid, kk, rr, xx, yy)
    radius = 0.5 * grid.pitch_px
    level = np.clip((radius - dist) / 1.5 + 0.5, 0, 1)
    black = fmt.black["gr"]
    span = fmt.white["gr"] - black
    return np.rint(black + 0.9 * span * level).astype(np.uint16)


def _nearest_lenslet_distance(grid, kk, rr, xx, yy):
    best = np.full(np.shape(xx), np.inf)
    for dr in (0, 1):
        r = np.floor(rr) + dr
        k = np.rint(kk - (0.5 * np.mod(r, 2) if grid.hexagonal else 0.0))
        cx, cy = grid.centres(k, r)
        best = np.minimum(best, np.hypot(xx - cx, yy - cy))
    return best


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
    for (dy, dx), site in zip(
        ((0, 0), (0, 1), (1, 0), (1, 1)), _site_names(fmt.bayer), strict=True
    ):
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
        views: float32 (V, U, H, W, 3) linear RGB, clipped to [0, 1].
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


def decode_lightfield(prep: Prepared, n_views: int) -> LightField:
    """Decode all n_views × n_views views of a prepared capture."""
    h, w = prep.grid.out_size_hw
    views = np.empty((n_views, n_views, h, w, 3), np.float32)
    weight = np.zeros((n_views, n_views), np.float32)
    grid_vu = [(v, u) for v in range(n_views) for u in range(n_views)]
    valid = np.zeros((n_views, n_views), bool)
    for v, u, view in iter_views(prep, n_views, grid_vu):
        np.clip(view, 0.0, 1.0, out=views[v, u])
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
