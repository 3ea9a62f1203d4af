"""Lenslet-grid calibration: on a white image, or on the picture itself (no white image).

The metadata lattice (`hdfd_cli.lightfield.lattice.grid_from_metadata`) is the prior; a coarse
search of the cell offset, then intensity-weighted centroids and least-squares lattice fits
over windows growing from the sensor centre refine it (`refine_grid`); the radial micro-image
profile gives the lit radius. Numpy + OpenCV; `hdfd_cli.lightfield.decode` re-exports every
public name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from hdfd_cli.lightfield.lattice import (
    PROFILE_STEP_PX,
    LensletGrid,
    fit_lattice,
    frame_grid,
    grid_from_metadata,
    lattice_coords,
    lattice_points,
)
from hdfd_cli.lightfield.metadata import FrameInfo, MlaModel, RawFormat

#: half-sizes (lenslets) of the growing fitting windows of `refine_grid`
HALF_WINDOWS = (6, 20, 60, 200, 10**6)


def normalised_mosaic(dn: np.ndarray, fmt: RawFormat) -> np.ndarray:
    """(dn − black) / (white − black) per Bayer site, float32 (H, W)."""
    out = np.empty(dn.shape, np.float32)
    for (dy, dx), site in zip(((0, 0), (0, 1), (1, 0), (1, 1)), site_names(fmt.bayer), strict=True):
        b, w = fmt.black[site], fmt.white[site]
        out[dy::2, dx::2] = (dn[dy::2, dx::2].astype(np.float32) - b) / max(w - b, 1.0)
    return out


def site_names(bayer: str) -> list[str]:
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
        for (dy, dx), site in zip(sites, site_names(fmt.bayer), strict=True):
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
    k, r = lattice_points(grid, w, h)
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
# a lattice checked against the capture itself


@dataclass(frozen=True)
class CaptureCheck:
    """A lattice (from a white image) against the micro-images of the capture it decodes.

    Attributes:
        residual_px: median, over the lenslets measured, of the distance between the lattice
            and the lattice fitted to the capture's own centres: the lattice's fit residual
            measured on the capture (texture noise of single centres averages out in the fit).
        mismatch_px: 95th percentile of that distance (a shifted, rotated or scaled lattice
            shows most at the frame's corners).
        scatter_px: median distance of single capture centres from the lattice (scene
            texture inside the micro-images dominates it).
        shift_xy_px: median displacement capture − lattice (px).
        lenslets: lenslets measured (bright enough to centre).
    """

    residual_px: float
    mismatch_px: float
    scatter_px: float
    shift_xy_px: tuple[float, float]
    lenslets: int

    def summary(self) -> dict:
        def num(x: float, nd: int = 4):
            return None if not math.isfinite(x) else round(float(x), nd)

        return {
            "fit_residual_px": num(self.residual_px),
            "white_vs_capture_px": num(self.mismatch_px),
            "capture_centroid_scatter_px": num(self.scatter_px),
            "white_vs_capture_shift_xy_px": [num(v) for v in self.shift_xy_px],
            "lenslets_measured": self.lenslets,
        }


def _disk_centroids(img: MosaicSampler, x: np.ndarray, y: np.ndarray, radius: float):
    """Centroids of the lit disks around (x, y): texture-blind weights.

    Each sample's weight rises from 0 at 20 % to 1 at 50 % of its micro-image's bright level
    (90th percentile inside the disk), so a lit micro-image counts as a uniform disk whatever
    the scene inside it (value-squared weights follow the texture: 5–10× the error here).
    """
    h_img, w_img = img.shape
    h = int(math.ceil(radius))
    oy, ox = np.mgrid[-h : h + 1, -h : h + 1]
    xi = np.clip(np.rint(x).astype(np.int64), h, w_img - 1 - h)
    yi = np.clip(np.rint(y).astype(np.int64), h, h_img - 1 - h)
    val = np.clip(img.take(yi[:, None] + oy.ravel(), xi[:, None] + ox.ravel()), 0, None)
    fx = (xi - x)[:, None] + ox.ravel()[None, :]
    fy = (yi - y)[:, None] + oy.ravel()[None, :]
    inside = fx * fx + fy * fy <= radius * radius
    m = int(inside.sum(axis=1).min())  # the disk holds m or m + a few samples
    ranked = np.where(inside, val, -1.0)
    top = ranked.shape[1] - 1 - int(0.1 * m)
    peak = np.partition(ranked, top, axis=1)[:, top : top + 1]  # ≈ 90th percentile inside
    wgt = np.clip((val - 0.2 * peak) / (0.3 * peak + 1e-9), 0.0, 1.0)
    wgt[~inside] = 0.0
    tot = wgt.sum(axis=1) + 1e-12
    return x + (wgt * fx).sum(axis=1) / tot, y + (wgt * fy).sum(axis=1) / tot


def check_on_capture(
    raw_dn: np.ndarray, fmt: RawFormat, grid: LensletGrid, max_lenslets: int = 6000
) -> CaptureCheck:
    """Measure micro-image centres on the capture and compare them with `grid`.

    Centroids of the lit micro-image disks (`_disk_centroids`) start at the grid's centres
    of up to `max_lenslets` lenslets spread over the framed rectangle; lenslets too dark to
    centre (below 5 % of the image's bright level) are left out. The capture's
    lattice is the least-squares fit through them with the grid's labels (`fit_lattice`).
    """
    img = MosaicSampler.from_white(raw_dn, fmt)
    nan = float("nan")
    if grid.n_rows < 2 or grid.n_cols < 2:
        return CaptureCheck(nan, nan, nan, (nan, nan), 0)
    stride = max(1, int(math.ceil(math.sqrt(grid.n_rows * grid.n_cols / max_lenslets))))
    k, r = np.meshgrid(np.arange(0, grid.n_cols, stride), np.arange(0, grid.n_rows, stride))
    k, r = k.ravel(), r.ravel()
    px, py = grid.centres(k, r)
    x, y = px, py
    for _ in range(4):
        x, y = _disk_centroids(img, x, y, 0.5 * grid.pitch_px)
    bright = img.bilinear(y, x)
    keep = np.isfinite(x) & np.isfinite(y) & (bright > 0.05)
    if keep.sum() < 50:
        return CaptureCheck(nan, nan, nan, (nan, nan), int(keep.sum()))
    k, r, x, y, px, py = (a[keep] for a in (k, r, x, y, px, py))
    fitted, _ = fit_lattice(k, r, x, y, grid.hexagonal)
    fx, fy = fitted.centres(k, r)
    apart = np.hypot(fx - px, fy - py)
    scatter = float(np.median(np.hypot(x - px, y - py)))
    shift = (float(np.median(x - px)), float(np.median(y - py)))
    return CaptureCheck(
        float(np.median(apart)), float(np.percentile(apart, 95)), scatter, shift, len(k)
    )
