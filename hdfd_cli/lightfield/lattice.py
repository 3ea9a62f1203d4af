"""Lenslet lattices: the affine grid model, its metadata prior, framing on the sensor, fits.

Geometry (sensor pixel coordinates, pixel centres at integers, x right, y down). A lenslet grid
is an affine lattice::

    centre(k, r) = origin + (k + s·(r mod 2))·col_step + r·row_step,   s = ½ (hex) or 0 (square)

The decoder uses the largest rectangle of lenslets (rows × lenslets per row, in lattice
coordinates) whose disks lie inside the sensor (`frame_grid`); row 0 is its top row, lenslet
(0, 0) its top-left. Output pixel (X, r) of a view lies at lattice abscissa ``X·w`` of row r
(w = row spacing / pitch on a hexagonal grid, 1 on a square grid; `output_to_sensor`).

Numpy only; `hdfd_cli.lightfield.decode` re-exports every public name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from hdfd_cli.errors import InputError
from hdfd_cli.lightfield.metadata import MlaModel

#: lenslets whose centre is closer than this fraction of the pitch to an edge are not used
EDGE_MARGIN_PITCH = 0.45
#: a view is "valid" when its sample lies this far inside the lit micro-image radius (px):
#: bilinear demosaicing and sampling reach one pixel, beyond that neighbours' light mixes in
RIM_GUARD_PX = 1.0
#: radial step of the micro-image profile (px)
PROFILE_STEP_PX = 0.25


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


def lattice_points(grid: LensletGrid, width: int, height: int, pad: int = 2):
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
    k, r = lattice_points(grid, width, height)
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
