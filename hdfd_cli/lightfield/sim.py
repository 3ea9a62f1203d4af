"""Synthetic Lytro captures: a lenslet-image renderer and format-faithful files, for tests/demos.

`render_capture` turns any light field (V, U, H, W, 3) sRGB in [0, 1] into a raw lenslet image
and its white image, as a plenoptic camera with a hexagonal (or square) microlens array would
record them: every lenslet (k, r) integrates the light field at its own spatial position
(output-grid abscissa ``(k + ½·(r mod 2)) / w``, row r — see `hdfd_cli.lightfield.decode`), each
sensor pixel under it sees the direction given by its offset from the lenslet centre
(``step = pitch / n_views`` px per view), micro-images are disks with soft rims, the main lens
vignettes towards the corners, the sensor has a Bayer mosaic, per-channel response, shot and
read noise, black level and 10- or 12-bit quantisation. Colour is physical: the raw holds the
sensor's values ``inv(ccm @ diag(wb)) · scene`` (the white-balance gains neutralise the scene
light), while the white image, the same optics without a scene, carries the channel levels
``response`` of the calibration light; the decoder must divide by the white image and put
that response back before the gains (see `hdfd_cli.lightfield.decode.ratio_matrix`).

`write_capture_file` stores the result in any of the real layouts (F01 ``.lfp``, Illum ``.lfr``,
Desktop-exported Illum ``.lfp`` with the white image, white LFP, ``MOD_*.RAW``/``.TXT`` pairs,
``data.C.*`` calibration archives, ``caldata-<serial>.tar``). `plane_lightfield` and
`two_plane_lightfield` make exact test light fields from band-limited periodic textures.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import tarfile
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.io import write_bytes
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield.container import ColorInfo, FrameInfo, MlaModel, RawFormat
from hdfd_cli.lightfield.decode import (
    EDGE_MARGIN_PITCH,
    LensletGrid,
    color_matrix,
    frame_grid,
    lattice_coords,
    output_to_sensor,
)

PIXEL_PITCH_M = 1.4e-6


@dataclass(frozen=True)
class CameraSpec:
    """A synthetic camera. Defaults are close to the real F01 / Illum (see `camera_spec`)."""

    model: str
    pitch_px: float
    n_views: int
    bits: int
    endianness: str
    black: float
    white: float
    bayer: str
    rotation_rad: float = 1.0e-3
    scale_y: float = 1.0003
    hexagonal: bool = True
    fill: float = 0.97
    rim_px: float = 1.5
    vignetting: float = 0.25
    response: tuple[float, float, float] = (0.78, 1.0, 0.74)  # white image's r, g, b levels
    read_noise: float = 0.0015
    shot_noise: float = 0.004
    white_level: float = 0.85
    wb_gains: tuple[float, float, float] = (1.38, 1.0, 1.15)
    ccm: tuple[float, ...] = (1.6, -0.45, -0.15, -0.25, 1.45, -0.2, -0.05, -0.5, 1.55)
    gamma: float | None = None
    exit_pupil_z_m: float = 0.0973
    mla_z_m: float = 3.7e-5
    serial: str = "B5100000001"
    zoom_step: float = 100.0
    focus_step: float = 300.0

    @property
    def generation(self) -> str:
        return lytro.CAMERA_MODELS[self.model][0]

    @property
    def row_spacing_px(self) -> float:
        return self.pitch_px * self.scale_y * (math.sqrt(3) / 2 if self.hexagonal else 1.0)


def camera_spec(generation: str, **overrides) -> CameraSpec:
    """Defaults of a synthetic F01 (10 px pitch, 12-bit BGGR) or Illum (14.3 px, 10-bit GRBG)."""
    if generation.upper() == "F01":
        base = CameraSpec(
            "F01",
            1.4e-5 / PIXEL_PITCH_M * (0.2236 + 2.5e-5) / 0.2236,  # 14 µm lenses, pupil-projected
            11,
            12,
            "big",
            168.0,
            4095.0,
            "BGGR",
            gamma=0.41666,
            exit_pupil_z_m=0.2236,
            mla_z_m=2.5e-5,
            serial="A303100001",
            rotation_rad=-8.6e-4,
            scale_y=1.00037,
        )
    else:
        base = CameraSpec(
            "ILLUM",
            2.0e-5 / PIXEL_PITCH_M * (0.0973 + 3.7e-5) / 0.0973,
            15,
            10,
            "little",
            64.0,
            1023.0,
            "GRBG",
            rotation_rad=-5.4e-4,
            scale_y=1.00034,
        )
    return replace(base, **overrides)


# ---------------------------------------------------------------------------------------------
# geometry


@dataclass(frozen=True)
class CapturePlan:
    """Truth lattice (framed as the decoder frames it), sensor size and light-field size."""

    grid: LensletGrid
    width: int
    height: int

    @property
    def lf_hw(self) -> tuple[int, int]:
        return self.grid.out_size_hw


def _truth_grid(spec: CameraSpec, origin: tuple[float, float]) -> LensletGrid:
    th = spec.rotation_rad
    a, p = spec.pitch_px, spec.row_spacing_px
    return LensletGrid(
        origin,
        (a * math.cos(th), a * math.sin(th)),
        (-p * math.sin(th), p * math.cos(th)),
        spec.hexagonal,
        source="truth",
    )


def plan_capture(
    spec: CameraSpec,
    lenslets: tuple[int, int] | None = None,
    sensor_wh: tuple[int, int] | None = None,
    offset_px: tuple[float, float] = (0.0, 0.0),
) -> CapturePlan:
    """Place the lattice on a sensor: give (cols, rows) of lenslets or a (width, height) sensor.

    The truth lattice is framed exactly as the decoder frames it (`frame_grid`: the largest
    rectangle of lenslets inside the sensor), so truth and decoded light fields share their
    pixel grid. `offset_px` moves the lattice on the sensor (sensor px).
    """
    a, rs = spec.pitch_px, spec.row_spacing_px
    m = EDGE_MARGIN_PITCH * a
    ox = m + 0.25 * a + offset_px[0]
    if lenslets is not None:
        n_cols, n_rows = lenslets
        tilt = abs(math.sin(spec.rotation_rad)) * n_cols * a
        oy = m + 0.3 * rs + tilt
        width = _round_up(ox + (n_cols + 1) * a + m + 0.3 * a, 4)
        height = _round_up(oy + (n_rows - 1) * rs + m + 0.3 * rs + tilt, 2)
    elif sensor_wh is not None:
        width, height = sensor_wh
        n_cols = int((width - 1 - m - ox - 0.5 * a) // a) + 1
        tilt = abs(math.sin(spec.rotation_rad)) * n_cols * a
        oy = m + 0.3 * rs + tilt
        n_rows = int((height - 1 - m - oy - tilt) // rs) + 1
    else:
        raise ValueError("plan_capture needs lenslets or sensor_wh")
    oy += offset_px[1]
    grid = _truth_grid(spec, (ox, oy))
    with contextlib.suppress(InputError):  # a sensor too small for any lenslet: metadata tests
        grid = frame_grid(grid, int(width), int(height))
    return CapturePlan(grid, int(width), int(height))


def _round_up(x: float, multiple: int) -> int:
    return int(math.ceil(x / multiple) * multiple)


def frame_info(spec: CameraSpec, plan: CapturePlan, modulation: bool = False) -> FrameInfo:
    """Metadata of a synthetic capture; the MLA fields describe the truth lattice exactly
    in `hdfd_cli.lightfield.decode.grid_from_metadata`'s convention."""
    g = plan.grid
    cx, cy = (plan.width - 1) / 2, (plan.height - 1) / 2
    kk, rr = lattice_coords(g, np.array([cx]), np.array([cy]))
    r = float(np.rint(rr[0]))
    k = float(np.rint(kk[0] - (0.5 * (r % 2) if g.hexagonal else 0.0)))
    px, py = g.centres(np.array(k), np.array(r))
    proj = (spec.exit_pupil_z_m + spec.mla_z_m) / spec.exit_pupil_z_m
    mla = MlaModel(
        "hexUniformRowMajor" if spec.hexagonal else "squareUniform",
        spec.pitch_px * PIXEL_PITCH_M / proj,
        PIXEL_PITCH_M,
        spec.rotation_rad,
        (1.0, spec.scale_y),
        ((float(px) - cx) * PIXEL_PITCH_M, (float(py) - cy) * PIXEL_PITCH_M, spec.mla_z_m),
        spec.exit_pupil_z_m,
    )
    levels = dict.fromkeys(("r", "gr", "gb", "b"), spec.black)
    whites = dict.fromkeys(("r", "gr", "gb", "b"), spec.white)
    raw = RawFormat(plan.width, plan.height, spec.bits, spec.endianness, levels, whites, spec.bayer)
    model = spec.model
    if modulation and spec.generation == "ILLUM":
        model = "B01"
    return FrameInfo(
        model,
        spec.generation,
        raw,
        mla,
        ColorInfo(spec.wb_gains, spec.ccm, spec.gamma),
        serial=spec.serial,
        sensor_serial="0C220593",
        zoom_step=spec.zoom_step,
        focus_step=spec.focus_step,
        modulation=modulation,
    )


# ---------------------------------------------------------------------------------------------
# rendering


def _lenslet_samples(
    lf_cam: np.ndarray, grid: LensletGrid, scene_grid: LensletGrid | None = None
) -> np.ndarray:
    """Light field at every lenslet position: (rows + 2, cols + 4, V, U, 3) for r ≥ −1, k ≥ −2.

    Light-field pixel (X, Y) lies where `scene_grid`'s view pixel (X, Y) lies on the sensor
    (default: `grid` itself, so the light field is on the decoder's pixel grid).
    """
    n_v, n_u, h, w = lf_cam.shape[:4]
    k = np.arange(-2, grid.n_cols + 2)
    r = np.arange(-1, grid.n_rows + 1)
    kg, rg = np.meshgrid(k, r)
    if scene_grid is None:
        shift = 0.5 * np.mod(rg, 2) if grid.hexagonal else 0.0
        mapx = ((kg + shift) / grid.width_units).astype(np.float32)
        mapy = np.clip(rg, 0, h - 1).astype(np.float32)
    else:
        a = output_to_sensor(scene_grid)
        x, y = grid.centres(kg, rg)
        inv = np.linalg.inv(a[:, :2])
        dx, dy = x - a[0, 2], y - a[1, 2]
        mapx = (inv[0, 0] * dx + inv[0, 1] * dy).astype(np.float32)
        mapy = np.clip(inv[1, 0] * dx + inv[1, 1] * dy, 0, h - 1).astype(np.float32)
    out = np.empty((len(r), len(k), n_v, n_u, 3), np.float32)
    for v in range(n_v):
        for u in range(n_u):
            out[:, :, v, u] = cv2.remap(
                lf_cam[v, u], mapx, mapy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE
            )
    return out


def _pixel_geometry(grid: LensletGrid, xx: np.ndarray, yy: np.ndarray):
    """Nearest lenslet (k, r) of each pixel and the pixel's offset (along row, across row)."""
    kk, rr = lattice_coords(grid, xx, yy)
    best = np.full(xx.shape, np.inf)
    k_best = np.zeros(xx.shape, np.int64)
    r_best = np.zeros(xx.shape, np.int64)
    for dr in (0, 1):
        r = np.floor(rr) + dr
        k = np.rint(kk - (0.5 * np.mod(r, 2) if grid.hexagonal else 0.0))
        cx, cy = grid.centres(k, r)
        d = np.hypot(xx - cx, yy - cy)
        better = d < best
        best = np.where(better, d, best)
        k_best = np.where(better, k, k_best).astype(np.int64)
        r_best = np.where(better, r, r_best).astype(np.int64)
    cx, cy = grid.centres(k_best, r_best)
    ax, ay = np.asarray(grid.col_step_xy) / grid.pitch_px
    dx, dy = xx - cx, yy - cy
    return k_best, r_best, dx * ax + dy * ay, -dx * ay + dy * ax, best


def _bayer_channels(bayer: str, yy: np.ndarray, xx: np.ndarray) -> np.ndarray:
    lut = np.array(["RGB".index(c) for c in bayer.upper()]).reshape(2, 2)
    return lut[yy % 2, xx % 2]


def render_capture(
    lf_srgb: np.ndarray,
    spec: CameraSpec,
    plan: CapturePlan,
    seed: int = 0,
    rows_per_chunk: int = 256,
    scene_grid: LensletGrid | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render the raw lenslet image and the white image of a light field.

    Args:
        lf_srgb: float32 (V, U, H, W, 3) sRGB in [0, 1], V = U = spec.n_views, (H, W) = plan.lf_hw
            (or `scene_grid`'s view size).
        seed: noise seed (same seed → same bytes).
        scene_grid: the lattice whose view pixels the light field's pixels are (another unit
            of a rig, whose lattice sits elsewhere on its sensor); default `plan.grid`.

    Returns:
        (raw, white): uint16 (height, width) digital numbers including the black level.
    """
    n = spec.n_views
    hw = plan.lf_hw if scene_grid is None else scene_grid.out_size_hw
    if lf_srgb.shape[:2] != (n, n) or lf_srgb.shape[2:4] != hw or lf_srgb.shape[4] != 3:
        raise ValueError(f"light field {lf_srgb.shape} does not match plan {hw}, {n} views")
    info = frame_info(spec, plan)
    minv = np.linalg.inv(color_matrix(info)).astype(np.float32)
    lf_cam = srgb_to_linear(lf_srgb.astype(np.float32)).reshape(-1, 3) @ minv.T
    samples = _lenslet_samples(
        lf_cam.reshape(lf_srgb.shape).astype(np.float32), plan.grid, scene_grid
    )
    raw = np.empty((plan.height, plan.width), np.uint16)
    white = np.empty_like(raw)
    rng = np.random.default_rng(seed)
    for y0 in range(0, plan.height, rows_per_chunk):
        y1 = min(plan.height, y0 + rows_per_chunk)
        raw[y0:y1], white[y0:y1] = _render_rows(samples, spec, plan, y0, y1, rng)
    return raw, white


def _render_rows(samples, spec: CameraSpec, plan: CapturePlan, y0: int, y1: int, rng):
    grid, n = plan.grid, spec.n_views
    yy, xx = np.mgrid[y0:y1, 0 : plan.width]
    k, r, along, across, dist = _pixel_geometry(grid, xx.astype(np.float64), yy.astype(np.float64))
    ch = _bayer_channels(spec.bayer, yy, xx)
    step = grid.pitch_px / n
    c = (n - 1) / 2
    u = np.clip(c + along / step, 0, n - 1)
    v = np.clip(c + across / step, 0, n - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), n - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), n - 2)
    fu, fv = u - u0, v - v0
    ri = np.clip(r + 1, 0, samples.shape[0] - 1)
    ki = np.clip(k + 2, 0, samples.shape[1] - 1)
    scene = sum(
        wgt * samples[ri, ki, v0 + dv, u0 + du, ch]
        for dv, du, wgt in (
            (0, 0, (1 - fu) * (1 - fv)),
            (0, 1, fu * (1 - fv)),
            (1, 0, (1 - fu) * fv),
            (1, 1, fu * fv),
        )
    )
    light = _optics(spec, plan, xx, yy, dist)
    span = spec.white - spec.black
    raw = _quantise(light * scene, spec, span, rng, 1.0)
    white = _quantise(light * np.asarray(spec.response, np.float32)[ch], spec, span, rng, 0.25)
    return raw, white


def _optics(spec: CameraSpec, plan: CapturePlan, xx, yy, dist) -> np.ndarray:
    """Relative light level: white level × micro-image disk × main-lens vignetting."""
    radius = spec.fill * spec.pitch_px / 2
    t = np.clip((radius - dist) / spec.rim_px + 0.5, 0.0, 1.0)
    disk = t * t * (3 - 2 * t)
    cx, cy = (plan.width - 1) / 2, (plan.height - 1) / 2
    rad2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx**2 + cy**2)
    return spec.white_level * disk * (1 - spec.vignetting * rad2)


def _quantise(
    rel: np.ndarray, spec: CameraSpec, span: float, rng, noise_scale: float
) -> np.ndarray:
    sigma = np.sqrt(spec.read_noise**2 + spec.shot_noise**2 * np.clip(rel, 0, None)) * noise_scale
    dn = spec.black + span * (rel + sigma * rng.standard_normal(rel.shape))
    return np.clip(np.rint(dn), 0, spec.white).astype(np.uint16)


# ---------------------------------------------------------------------------------------------
# test light fields


def bandlimited_texture(h: int, w: int, seed: int, f_max: float = 0.15) -> np.ndarray:
    """Periodic colour texture (H, W, 3) in sRGB [0.15, 0.85], no energy above `f_max` cycles/px."""
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    f = np.hypot(fx, fy)
    filt = np.clip((f_max - f) / (0.3 * f_max), 0, 1) * (f > 0)
    spec = [np.fft.fft2(rng.standard_normal((h, w))) * filt for _ in range(4)]
    fields = [np.real(np.fft.ifft2(s)) for s in spec]
    fields = [x / (x.std() + 1e-12) for x in fields]
    lum = 0.5 + 0.13 * fields[0]
    out = np.stack([lum + 0.04 * fields[i] for i in (1, 2, 3)], axis=-1)
    return np.clip(out, 0.15, 0.85).astype(np.float32)


def plane_lightfield(
    h: int,
    w: int,
    n_views: int,
    disparity_px_per_view: float,
    seed: int = 0,
    f_max: float = 0.15,
    shift_x_px: float = 0.0,
) -> np.ndarray:
    """Fronto-parallel textured plane: view (v, u) = T(x + s + (u−c)δ, y + (v−c)δ), sRGB.

    Returns (V, U, H, W, 3). Exact for the periodic band-limited texture T (shifts applied as
    Fourier phases); `shift_x_px` s moves the whole plane (a second camera's view).
    """
    tex = bandlimited_texture(h, w, seed, f_max)
    spec = np.fft.rfft2(tex, axes=(0, 1))
    fx = np.fft.rfftfreq(w)[None, :, None]
    fy = np.fft.fftfreq(h)[:, None, None]
    c = (n_views - 1) / 2
    out = np.empty((n_views, n_views, h, w, 3), np.float32)
    for v in range(n_views):
        row_phase = np.exp(2j * np.pi * fy * (v - c) * disparity_px_per_view)
        for u in range(n_views):
            phase = row_phase * np.exp(
                2j * np.pi * fx * ((u - c) * disparity_px_per_view + shift_x_px)
            )
            out[v, u] = np.fft.irfft2(spec * phase, s=(h, w), axes=(0, 1))
    return np.clip(out, 0, 1, out=out)


def two_plane_lightfield(
    h: int,
    w: int,
    n_views: int,
    back_px_per_view: float,
    front_px_per_view: float,
    seed: int = 0,
    f_max: float = 0.15,
) -> np.ndarray:
    """A textured disk (front plane) over a textured background plane, with occlusion."""
    back = plane_lightfield(h, w, n_views, back_px_per_view, seed, f_max)
    front = plane_lightfield(h, w, n_views, front_px_per_view, seed + 1, f_max)
    c = (n_views - 1) / 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    radius = 0.3 * min(h, w)
    for v in range(n_views):
        for u in range(n_views):
            d = np.hypot(
                xx + (u - c) * front_px_per_view - w / 2, yy + (v - c) * front_px_per_view - h / 2
            )
            alpha = np.clip(radius - d + 0.5, 0, 1)[..., None]
            lin = srgb_to_linear(front[v, u]) * alpha + srgb_to_linear(back[v, u]) * (1 - alpha)
            back[v, u] = linear_to_srgb(lin)
    return back


@dataclass(frozen=True)
class StereoRig:
    """Two captures of one scene from a translation stage (the paper's real-scene rig).

    A point of stereo disparity d px (between the two central views, x_right = x_left − d)
    has the per-view disparity ``δ = view_disparity_ratio · d + offset_px_per_view`` inside
    each capture, in the decoder's sensor view convention: |ratio| is the view baseline over
    the stereo baseline, the offset the per-view disparity at infinity (set by the main
    lens's focus). **Both signs of the ratio are real rigs**: positive when the views run
    along the stereo baseline, negative when against it (micro-images are inverted images of
    the aperture, so it depends on the camera and on how it sits on the stage).
    """

    view_disparity_ratio: float = 0.02
    offset_px_per_view: float = -0.2

    def per_view_px(self, stereo_px: float) -> float:
        return self.view_disparity_ratio * stereo_px + self.offset_px_per_view

    def optics(self, focus_px_per_view: float, blur_radius_views: float) -> tuple[float, float]:
        """Exact (focus_disparity_px, K) of a refocus at δ_f over a disk of that radius.

        The blur radius ``R·|δ − δ_f|`` equals ``K·|d − d_f|`` with K = R·|ratio| and
        d_f = (δ_f − offset) / ratio.
        """
        a = self.view_disparity_ratio
        return (focus_px_per_view - self.offset_px_per_view) / a, blur_radius_views * abs(a)

    def far_focus_px_per_view(self, stereo_px: tuple[float, ...]) -> float:
        """The per-view disparity of the farthest (smallest stereo disparity) of these."""
        return self.per_view_px(min(stereo_px))


def stereo_band_lightfields(
    h: int,
    w: int,
    n_views: int,
    rig: StereoRig,
    stereo_px: tuple[float, ...] = (6.0, 12.0, 18.0),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right light fields of fronto-parallel bands, one per stereo disparity.

    Band i (rows i·h/n … (i+1)·h/n) is a textured plane (its own texture, periodic over the
    band) at stereo disparity ``stereo_px[i]`` with the rig's per-view disparity; the right
    camera sees it shifted: right(x) = left(x + d).

    Returns:
        (left, right): float32 (V, U, H, W, 3) sRGB each.
    """
    left = np.empty((n_views, n_views, h, w, 3), np.float32)
    right = np.empty_like(left)
    edges = np.linspace(0, h, len(stereo_px) + 1).round().astype(int)
    for i, d in enumerate(stereo_px):
        y0, y1 = edges[i], edges[i + 1]
        delta = rig.per_view_px(d)
        left[:, :, y0:y1] = plane_lightfield(y1 - y0, w, n_views, delta, seed + i)
        right[:, :, y0:y1] = plane_lightfield(y1 - y0, w, n_views, delta, seed + i, shift_x_px=d)
    return left, right


@dataclass
class StereoPair:
    """A rendered and written stereo pair of a `StereoRig` (see `write_stereo_pair`).

    Attributes:
        paths: "L", "R" (captures) and "Lw", "Rw" (white-image LFPs).
        rig, stereo_px: the rig and the bands' stereo disparities.
        disparity: float32 (H, W) true stereo disparity of the left central view's pixels.
        central: "L", "R" → float32 (H, W, 3) sRGB true central views.
        specs, plans: per side.
    """

    paths: dict
    rig: StereoRig
    stereo_px: tuple[float, ...]
    disparity: np.ndarray
    central: dict
    specs: dict
    plans: dict


def write_stereo_pair(
    folder: str | Path,
    generation: str,
    rig: StereoRig,
    stereo_px: tuple[float, ...] = (6.0, 12.0, 18.0),
    sensor_wh: tuple[int, int] | None = None,
    lenslets: tuple[int, int] | None = None,
    seed: int = 0,
    right_offset_px: tuple[float, float] = (0.0, 0.0),
    **spec_overrides,
) -> StereoPair:
    """Render a rig's two captures (bands at `stereo_px`) and write them with their whites.

    Two units (serials ``…1`` and ``…2``) of `camera_spec(generation, **spec_overrides)`
    (e.g. ``rotation_rad``); the right unit's lattice may sit `right_offset_px` elsewhere on
    its sensor (the light field follows the left unit's pixel grid, `render_capture`'s
    ``scene_grid``). Files: ``L`` / ``R`` in the camera's own layout, ``L_white.lfp`` /
    ``R_white.lfp``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ext = ".lfr" if lytro.CAMERA_MODELS[generation.upper()][0] == "ILLUM" else ".lfp"
    specs, plans, paths, central = {}, {}, {}, {}
    base = camera_spec(generation, **spec_overrides).serial[:-1]
    for i, side in enumerate("LR"):
        specs[side] = camera_spec(generation, **{**spec_overrides, "serial": f"{base}{i + 1}"})
        offset = right_offset_px if side == "R" else (0.0, 0.0)
        plans[side] = plan_capture(specs[side], lenslets, sensor_wh, offset_px=offset)
    scene = plans["L"].grid
    n = specs["L"].n_views
    h, w = scene.out_size_hw
    lfs = stereo_band_lightfields(h, w, n, rig, stereo_px, seed=seed)
    for i, side in enumerate("LR"):
        raw, white = render_capture(
            lfs[i], specs[side], plans[side], seed=seed + 10 + i, scene_grid=scene
        )
        central[side] = lfs[i][n // 2, n // 2].copy()
        paths[side] = write_capture_file(  # F01: the TOC padding imageio's reader needs
            folder / f"{side}{ext}",
            specs[side],
            plans[side],
            raw,
            toc_pad_to=11 if ext == ".lfp" else None,
        )
        paths[side + "w"] = write_white_lfp(
            folder / f"{side}_white.lfp", specs[side], plans[side], white
        )
        del raw, white
    del lfs
    edges = np.linspace(0, h, len(stereo_px) + 1).round().astype(int)
    disparity = np.empty((h, w), np.float32)
    for i, d in enumerate(stereo_px):
        disparity[edges[i] : edges[i + 1]] = d
    return StereoPair(paths, rig, tuple(stereo_px), disparity, central, specs, plans)


# ---------------------------------------------------------------------------------------------
# files

LAYOUTS = ("f01-lfp", "illum-lfr", "illum-desktop-lfp")


def thumbnail_jpeg(lf_srgb: np.ndarray) -> bytes:
    c = lf_srgb.shape[0] // 2
    img = cv2.resize(lf_srgb[c, c], (128, 96), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", np.rint(img[..., ::-1] * 255).astype(np.uint8))
    return buf.tobytes()


def write_capture_file(
    path: str | Path,
    spec: CameraSpec,
    plan: CapturePlan,
    raw: np.ndarray,
    white: np.ndarray | None = None,
    layout: str | None = None,
    toc_pad_to: int | None = None,
    hot_pixels: np.ndarray | None = None,
) -> Path:
    """Write a synthetic capture as a real file layout (default: the camera's own).

    Layouts: "f01-lfp" (TOC first, 3 chunks), "illum-lfr" (11 chunks, TOC last),
    "illum-desktop-lfp" (13 chunks incl. the white image; needs `white`). `hot_pixels`
    ((N, 2) sensor x, y) are listed where the layout lists them: the Illum's ``hotPixelRef``
    chunk, the F01's ``devices.mla.defectArray`` (as ``[x, y]`` pairs).
    """
    layout = layout or ("f01-lfp" if spec.generation == "F01" else "illum-lfr")
    info = frame_info(spec, plan)
    thumb = thumbnail_jpeg(np.zeros((1, 1, 96, 128, 3), np.float32) + 0.5)
    hot = None if hot_pixels is None else np.asarray(hot_pixels, np.int64).reshape(-1, 2)
    if layout == "f01-lfp":
        pairs = None if hot is None else hot.tolist()
        data = lytro.encode_f01_lfp(info, raw, toc_pad_to=toc_pad_to, defect_array=pairs)
    elif layout == "illum-lfr":
        data = lytro.encode_illum(info, raw, thumb, hot_pixels=hot)
    elif layout == "illum-desktop-lfp":
        if white is None:
            raise ValueError("illum-desktop-lfp needs the white image")
        white_pair = (frame_info(spec, plan, True), white)
        data = lytro.encode_illum(info, raw, thumb, white=white_pair, hot_pixels=hot)
    else:
        raise ValueError(f"unknown layout {layout!r} (known: {', '.join(LAYOUTS)})")
    return write_bytes(path, data)


def write_white_lfp(
    path: str | Path, spec: CameraSpec, plan: CapturePlan, white: np.ndarray
) -> Path:
    """A white image as its own LFP (F01-style TOC, modulationFrame true)."""
    info = frame_info(spec, plan, modulation=True)
    return write_bytes(path, lytro.encode_f01_lfp(info, white))


def white_files(
    spec: CameraSpec, plan: CapturePlan, white: np.ndarray, index: int = 0, **info_overrides
) -> dict[str, bytes]:
    """``MOD_xxxx.RAW`` and ``MOD_xxxx.TXT`` bytes of a white image."""
    info = replace(frame_info(spec, plan, modulation=True), **info_overrides)
    name = f"MOD_{index:04d}"
    return {
        f"{name}.RAW": lytro.pack_raw(white, info.raw.bits, info.raw.endianness),
        f"{name}.TXT": lytro.white_txt_json(info),
    }


def write_calibration_archive(
    folder: str | Path, files: dict[str, bytes], volumes: int = 2
) -> Path:
    """``data.C.0`` … ``data.C.<volumes−1>`` holding `files` (``C:\\CALIB\\`` names)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(files)
    per = max(1, math.ceil(len(names) / volumes))
    parts = [names[i : i + per] for i in range(0, len(names), per)]
    for i, part in enumerate(parts):
        nxt = f"data.C.{i + 1}" if i + 1 < len(parts) else None
        entries = {f"C:\\CALIB\\{n}": files[n] for n in part}
        write_bytes(folder / f"data.C.{i}", lytro.encode_calibration_archive(entries, nxt))
    return folder / "data.C.0"


def write_caldata_tar(path: str | Path, serial: str, files: dict[str, bytes]) -> Path:
    """``caldata-<serial>.tar``: ``<serial>/cal_file_manifest.json`` plus the MOD files."""
    manifest = {
        "calibrationFiles": [{"name": n, "hash": lytro.sha1_ref(b)} for n, b in files.items()]
    }
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        members = {"cal_file_manifest.json": json.dumps(manifest, indent=2).encode(), **files}
        for name, data in members.items():
            ti = tarfile.TarInfo(f"{serial}/{name}")
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
    return write_bytes(path, buf.getvalue())
