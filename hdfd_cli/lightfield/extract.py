"""`hdfd lf-extract`: two Lytro captures → an all-focus stereo pair plus a refocused left image.

The paper's real-scene rig: two captures from a translation stage. Each capture is calibrated
(white image → lenslet grid; or metadata lattice refined on the picture), decoded to a 4D light
field, and the triplet is

* ``left.png`` / ``right.png``: the central sub-aperture views (pinhole aperture: all in focus),
  cropped to the same sensor window (`pair_window`),
* ``defocus.png``: shift-and-add refocus of the left light field over its valid views,
* ``meta.json`` (written last): the optics ``focus_disparity_px`` (stereo px between left.png
  and right.png of the points in focus in defocus.png) and ``K`` (blur radius px per px of
  that disparity), always numbers (`optics`), calibration figures and coverage, the window,
  refocus parameters, colour encoding, cameras' serials.

No ``disparity.pfm`` (real captures have no ground truth). ``save_lightfield`` also writes
``views.png`` (all views tiled, row v, column u) and ``lightfield.npy`` (float16 sRGB
(V, U, H, W, 3)); a single capture writes ``left.png``, ``defocus.png`` and those two.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from hdfd_cli import __version__
from hdfd_cli.choices import COLOR_MODES as COLOR_MODES
from hdfd_cli.color import linear_to_srgb
from hdfd_cli.errors import InputError
from hdfd_cli.io import Triplet, atomic_path, write_png, write_triplet
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import decode as lightfield
from hdfd_cli.lightfield import white as lfwhite
from hdfd_cli.lightfield.decode import LensletGrid, Prepared, RefocusAccumulator
from hdfd_cli.sgbm import create_matcher

logger = logging.getLogger(__name__)

#: --color linear: PNG value 65535 is this linear level (1 = the white image's level)
LINEAR_PNG_RANGE = 4.0
#: per-view disparity per px of stereo disparity assumed when the pair cannot measure it
#: (the simulated rig of examples/lytro_demo.py; pass --view-disparity-ratio for a real rig)
ASSUMED_VIEW_DISPARITY_RATIO = 0.015


@dataclass(frozen=True)
class LfConfig:
    """Options of `extract`.

    Attributes:
        white_left, white_right: white-image source per capture (see `hdfd_cli.lightfield.white`).
        calibration: calibration folders/archives/tars (one per camera, or a folder of them)
            used for captures without a white image.
        refocus_disparity_px_per_view: in-focus per-view disparity of the refocused image;
            None = auto (5th percentile of the scene's per-view disparities: the far end).
        aperture_views: radius of the disk of views averaged (views); None = every valid view.
            Invalid views (see `LensletGrid.view_valid`) are never averaged.
        view_disparity_ratio: per-view disparity per px of stereo disparity of the rig (view
            baseline / stereo baseline); None = fitted on the pair (see `optics`).
        color: "srgb" (clipped, sRGB-encoded PNGs) or "linear" (linear, not clipped, scaled by
            1 / `LINEAR_PNG_RANGE`).
        n_views: views per axis (None: 11 on the F01, 15 on the Illum).
        save_lightfield: also write views.png and lightfield.npy.
        overwrite: redo a complete output folder.
        bits: PNG bits per channel (8 or 16).
        progress_disable: tqdm's `disable` (None = only on a terminal, True = never).
    """

    white_left: Path | None = None
    white_right: Path | None = None
    calibration: tuple[Path, ...] = ()
    refocus_disparity_px_per_view: float | None = None
    aperture_views: float | None = None
    view_disparity_ratio: float | None = None
    color: str = "srgb"
    n_views: int | None = None
    save_lightfield: bool = False
    overwrite: bool = False
    bits: int = 16
    progress_disable: bool | None = None


@dataclass
class ExtractResult:
    """What `extract` did: output folder, whether it was skipped, files written, meta."""

    out_dir: Path
    skipped: bool
    files: list[Path] = field(default_factory=list)
    meta: dict = field(default_factory=dict)


def expected_files(stereo: bool, save_lightfield: bool) -> list[str]:
    names = ["left.png", "defocus.png"] + (["right.png"] if stereo else [])
    if save_lightfield or not stereo:
        names += ["views.png", "lightfield.npy"]
    return names + ["meta.json"]


def extract(
    left: str | Path, right: str | Path | None, out: str | Path, config: LfConfig = LfConfig()
) -> ExtractResult:
    """Decode one or two Lytro captures and write the triplet (see module docstring).

    Every input is read and checked before anything is written.

    Raises:
        FormatError, InputError: bad files (named in the message); nothing is written.
    """
    out = Path(out)
    names = expected_files(right is not None, config.save_lightfield)
    if not config.overwrite and all((out / n).exists() for n in names):
        logger.info("%s: complete, skipped (use --overwrite to redo)", out)
        return ExtractResult(out, True, [out / n for n in names])
    with ThreadPoolExecutor(max_workers=1) as pool:  # the right capture runs beside the left
        right_read = pool.submit(lytro.read_capture, right) if right is not None else None
        caps = [lytro.read_capture(left)] + ([right_read.result()] if right_read else [])
        _check_pair(caps)
        n_views = config.n_views or lytro.DEFAULT_VIEWS[caps[0].info.generation]
        right_job = None
        if right_read is not None:
            right_job = pool.submit(_right_job, caps[1], config, n_views)
        white = _resolve_white(caps[0], config.white_left, config.calibration)
        grid = _calibrate(caps[0], white)
        prep = _prepare(caps[0], white, grid)
        del caps[0].raw  # free memory: the prepared image replaces it
        result = _decode_left(prep, n_views, config, stereo=right is not None)
        del prep
        whites, grids, right_view = [white], [grid], None
        if right_job is not None:
            r_white, r_grid, right_view = right_job.result()
            whites.append(r_white)
            grids.append(r_grid)
    return _write(out, config, caps, whites, grids, n_views, result, right_view)


def _right_job(cap: lytro.Capture, config: LfConfig, n_views: int):
    """White image, calibration and central view of the right capture."""
    white = _resolve_white(cap, config.white_right, config.calibration)
    grid = _calibrate(cap, white)
    view = _central_direct(cap, white, grid, n_views)
    del cap.raw
    return white, grid, view


def _check_pair(caps: list[lytro.Capture]) -> None:
    if len(caps) == 2 and caps[0].info.model != caps[1].info.model:
        raise InputError(
            f"{caps[0].path} is from a {caps[0].info.model} camera but "
            f"{caps[1].path} is from a {caps[1].info.model}: use one camera model"
        )


def _resolve_white(
    cap: lytro.Capture, white: Path | None, calibration: tuple[Path, ...]
) -> lfwhite.WhiteImage | None:
    if white is not None:
        w = lfwhite.load_white(white, cap)
    elif calibration:
        cands = [c for path in calibration for c in lfwhite.calibration_candidates(path)]
        w = lfwhite.select_white(cands, cap, ", ".join(map(str, calibration)))
    elif cap.white is not None:
        w = lfwhite.WhiteImage(cap.white, cap.white_info, f"{cap.path} (modulationDataRef)")
    else:
        logger.warning(
            "%s: no white image; lenslet grid from metadata refined on the picture, "
            "no devignetting",
            cap.path,
        )
        return None
    lfwhite.check_white(w, cap)
    return w


def _calibrate(cap: lytro.Capture, white: lfwhite.WhiteImage | None) -> LensletGrid:
    if white is None:
        grid = lightfield.calibrate_from_raw(cap.raw, cap.info)
    else:
        grid = lightfield.calibrate_from_white(white.dn, white.info, cap.info.mla)
    logger.info("%s: lenslet grid %s", cap.path, grid.summary())
    return grid


def _prepare(cap: lytro.Capture, white: lfwhite.WhiteImage | None, grid: LensletGrid) -> Prepared:
    if white is None:
        dn = lightfield.synthetic_white(grid, cap.info.raw)
        return lightfield.prepare(cap.raw, cap.info, dn, cap.info, grid, white_is_synthetic=True)
    return lightfield.prepare(cap.raw, cap.info, white.dn, white.info, grid)


def _central_direct(
    cap: lytro.Capture, white: lfwhite.WhiteImage | None, grid: LensletGrid, n_views: int
) -> np.ndarray:
    """The central view alone (no full-image devignetting: cheaper for the right capture)."""
    c = n_views // 2
    if white is None:
        dn, winfo = lightfield.synthetic_white(grid, cap.info.raw), cap.info
    else:
        dn, winfo = white.dn, white.info
    views = lightfield.sample_views_direct(cap.raw, cap.info, dn, winfo, grid, n_views, [(c, c)])
    return views[(c, c)]


# ---------------------------------------------------------------------------------------------
# left light field: central view, refocus, optional full light field


@dataclass
class LeftResult:
    central: np.ndarray
    defocus: np.ndarray
    disparity_px_per_view: float
    auto_range: tuple[float, float] | None
    aperture_views: float
    views_used: int
    lightfield: lightfield.LightField | None
    delta_map: np.ndarray | None = None


def refocus_views(
    grid: LensletGrid, n_views: int, aperture_views: float | None
) -> tuple[list[tuple[int, int]], float]:
    """The views to average: every valid view inside the disk of radius `aperture_views`.

    None takes every valid view (the valid views form a disk: validity depends only on the
    sample's distance from the lenslet centre).

    Returns:
        (views (v, u), radius in views of the disk actually used: its farthest view).

    Raises:
        InputError: no valid view inside the requested disk.
    """
    radius = float(n_views) if aperture_views is None else float(aperture_views)
    disk = lightfield.aperture_views(n_views, radius)
    views = [(v, u) for v, u in disk if grid.view_valid(n_views, v, u)]
    if not views:
        raise InputError(f"no valid view within an aperture of {radius} views")
    if aperture_views is not None and len(views) < len(disk):
        logger.warning(
            "aperture %.2f views: %d of its %d views are invalid (outside the lit "
            "micro-image) and are left out",
            radius,
            len(disk) - len(views),
            len(disk),
        )
    c = (n_views - 1) / 2
    used = max(math.hypot(u - c, v - c) for v, u in views)
    return views, round(used, 4)


def blur_radius_views(n_views_averaged: int) -> float:
    """Radius (view steps) of the continuous disk equivalent to a disk of averaged views.

    The views sit on a unit grid, so N of them cover an area of N: radius √(N/π) (6.00 for
    the 113 views within radius 6). A point of per-view disparity δ in a refocus at δ_f is
    blurred over a disk of radius ``blur_radius_views · |δ − δ_f|`` px.
    """
    return math.sqrt(n_views_averaged / math.pi)


def _decode_left(prep: Prepared, n_views: int, config: LfConfig, stereo: bool) -> LeftResult:
    c = n_views // 2
    views, aperture = refocus_views(prep.grid, n_views, config.aperture_views)
    need_all = config.save_lightfield or not stereo
    lf = lightfield.decode_lightfield(prep, n_views) if need_all else None
    # the outermost valid views are the least accurate (near the micro-image rim)
    k = max(1, min(round(0.7 * aperture), c))

    def view(u: int) -> np.ndarray:
        if lf is not None:
            return lf.views[c, u]
        return lightfield.sample_view(prep, n_views, c, u)

    central = view(c)
    delta_map = view_disparity_map(view(c - k), view(c + k), k)
    delta, auto_range = config.refocus_disparity_px_per_view, None
    if delta is None:
        delta, auto_range = auto_focus(delta_map)
    acc = RefocusAccumulator(n_views, delta)
    if lf is not None:
        for v, u in tqdm(views, desc="refocus", disable=config.progress_disable, leave=False):
            acc.add(v, u, lf.views[v, u])
    else:
        stream = lightfield.iter_views(prep, n_views, views)
        for v, u, img in tqdm(
            stream, total=len(views), desc="views", leave=False, disable=config.progress_disable
        ):
            acc.add(v, u, img)
    return LeftResult(
        central, acc.result(), float(delta), auto_range, aperture, len(views), lf, delta_map
    )


def _gray8(linear: np.ndarray) -> np.ndarray:
    return np.rint(linear_to_srgb(np.clip(linear, 0, 1)).mean(axis=2) * 255).astype(np.uint8)


def _sgbm(left8: np.ndarray, right8: np.ndarray, min_disp: int, num_disp: int) -> np.ndarray:
    """SGBM disparity (left reference, x_right = x_left − d), NaN where unmatched."""
    matcher = create_matcher(
        num_disp,
        5,
        channels=1,
        min_disparity=min_disp,
        uniqueness_ratio=5,
        disp12_max_diff=0,
        pre_filter_cap=0,
        speckle_window=0,
        speckle_range=0,
        three_way=False,
    )
    disp = matcher.compute(left8, right8).astype(np.float32) / 16.0
    disp[disp < min_disp - 0.5] = np.nan
    disp[:4], disp[-4:], disp[:, :4], disp[:, -4:] = np.nan, np.nan, np.nan, np.nan
    return disp


def view_disparity_map(view_minus: np.ndarray, view_plus: np.ndarray, k: int) -> np.ndarray:
    """Per-view disparity δ (px per view, NaN unmatched), (H, W), from views (c, c∓k).

    A point of per-view disparity δ lies 2k·δ px further left in view (c, c + k) than in view
    (c, c − k); both are upsampled 2× first so that sub-pixel disparities are resolved. The
    map is referenced to view (c, c − k) (within k·|δ| px of the central view).
    """
    scale = 2
    need = 16 * max(1, math.ceil(2 * k * 1.5 * scale / 16))  # |δ| ≤ 1.5 px/view
    half = max(16, min(need, 16 * (view_minus.shape[1] * scale // 64)))  # ≤ a quarter width

    def up(img):
        return cv2.resize(_gray8(img), None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)

    disp = _sgbm(up(view_minus), up(view_plus), -half, 2 * half)
    shift = refine_disparity(_gray(view_minus), _gray(view_plus), disp[::scale, ::scale] / scale)
    return shift / (2 * k)


def _gray(linear: np.ndarray) -> np.ndarray:
    """Float32 (H, W) sRGB-encoded luminance in [0, 1] (what SGBM matches, unquantised)."""
    return linear_to_srgb(np.clip(linear, 0, 1)).mean(axis=2).astype(np.float32)


def refine_disparity(
    ref: np.ndarray, other: np.ndarray, disp_px: np.ndarray, window_px: int = 9, iters: int = 3
) -> np.ndarray:
    """Sub-pixel refinement of a disparity map (``other(x − d) = ref(x)``) by 1-D Lucas–Kanade.

    SGBM's sub-pixel estimates lock towards whole pixels (a 10–20 % bias at the fractions of a
    pixel that views of one capture see). Each iteration warps `other` by the current map and
    solves for the remaining shift by windowed least squares on the horizontal gradient.

    Args:
        ref, other: float32 (H, W) grey images.
        disp_px: float32 (H, W) initial disparities, NaN where unmatched (kept NaN).

    Returns:
        float32 (H, W) refined disparities, NaN where unmatched or not converged.
    """
    known = np.isfinite(disp_px)
    d = np.where(known, disp_px, 0.0).astype(np.float32)
    box = (window_px, window_px)
    for _ in range(iters):
        warped = _shift_rows_cubic(other, -d)
        g = cv2.Sobel(warped, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        num = cv2.boxFilter((warped - ref) * g, -1, box)
        den = cv2.boxFilter(g * g, -1, box)
        step = np.where(den > 1e-6, num / np.maximum(den, 1e-6), 0.0)
        d += np.clip(step, -0.5, 0.5).astype(np.float32)
    start = np.where(known, disp_px, 0.0)
    moved = np.abs(d - start)
    # keep refinements that stayed near SGBM's answer and converged (last step small); the
    # others would fall back to SGBM's pixel-locked values, which bias the optics fit
    ok = known & (moved <= 0.75) & (np.abs(step) < 0.05) & (den > 1e-6)
    return np.where(ok, d, np.nan).astype(np.float32)


def _shift_rows_cubic(img: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    """img(x + shift(x), y) by Catmull–Rom interpolation along x, in float (edges clamped).

    OpenCV's remap quantises positions to 1/32 px, which biases sub-pixel refinement.
    """
    h, w = img.shape
    x = np.arange(w, dtype=np.float32)[None, :] + shift_px
    x0 = np.floor(x)
    t = x - x0
    x0 = x0.astype(np.int64)
    rows = np.arange(h)[:, None]
    taps = (
        (-1, ((-0.5 * t + 1.0) * t - 0.5) * t),
        (0, (1.5 * t - 2.5) * t * t + 1.0),
        (1, ((-1.5 * t + 2.0) * t + 0.5) * t),
        (2, (0.5 * t - 0.5) * t * t),
    )
    out = np.zeros_like(img, dtype=np.float32)
    for off, wgt in taps:
        out += wgt * img[rows, np.clip(x0 + off, 0, w - 1)]
    return out


def auto_focus(delta_map: np.ndarray) -> tuple[float, tuple[float, float] | None]:
    """The far end (5th percentile) of the scene's per-view disparities.

    Returns:
        (in-focus disparity px per view, (5th, 95th) percentile); (0, None) when too little
        texture is matched.
    """
    good = delta_map[np.isfinite(delta_map)]
    if good.size < 100:
        logger.warning("auto refocus: too little texture matched; focusing at 0 px/view")
        return 0.0, None
    lo, hi = (float(x) for x in np.percentile(good, [5, 95]))
    return lo, (lo, hi)


def stereo_matches(
    left: np.ndarray, right: np.ndarray, delta_map: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Stereo disparity d (px, x_right = x_left − d) and per-view disparity δ where both match.

    Returns:
        (d, δ): float64 (N,) arrays over the pixels matched in both maps.
    """
    w = left.shape[1]
    num = int(min(256, max(16, 16 * math.ceil(w / 4 / 16))))
    d = refine_disparity(_gray(left), _gray(right), _sgbm(_gray8(left), _gray8(right), 0, num))
    ok = np.isfinite(d) & np.isfinite(delta_map) & (d > 0.5)
    return d[ok].astype(np.float64), delta_map[ok].astype(np.float64)


def stereo_relation(d: np.ndarray, delta: np.ndarray) -> dict | None:
    """Robust line fit δ = a·d + b of per-view against stereo disparity (matched pixels).

    None when fewer than 200 pixels match, the stereo disparities span less than 2 px (one
    depth: the slope is not measurable) or the slope is not positive.
    """
    if len(d) < 200 or np.ptp(d) < 2.0:
        return None
    keep = np.ones(len(d), bool)
    for _ in range(4):
        a, b = np.polyfit(d[keep], delta[keep], 1)
        res = np.abs(a * d + b - delta)
        keep = res <= max(3.0 * np.median(res[keep]), 1e-3)
    if a <= 0:
        return None
    return {
        "px_per_view_per_stereo_px": float(a),
        "offset_px_per_view": float(b),
        "fit_median_abs_px_per_view": float(np.median(res[keep])),
        "pixels_used": int(keep.sum()),
    }


def optics(
    d: np.ndarray,
    delta: np.ndarray,
    focus_px_per_view: float,
    blur_radius_views: float,
    ratio_given: float | None,
) -> dict:
    """The defocused image's optics in stereo px: blur radius ``K·|d − focus_disparity_px|``.

    With δ = a·d + b (per-view disparity δ of a point of stereo disparity d), a refocus at δ_f
    over a disk of views of radius A blurs by ``A·|δ − δ_f| = A·a·|d − (δ_f − b)/a|``, so
    ``K = A·a`` and ``focus_disparity_px = (δ_f − b)/a``. The slope a comes from, in order:
    the rig (`ratio_given`), a line fit over the pair (several depths), or
    `ASSUMED_VIEW_DISPARITY_RATIO` (a single depth: then any slope gives that depth's blur
    right); b from the fit, else the median of δ − a·d, else 0 (nothing matched).

    Returns:
        {"focus_disparity_px", "K", "source", "relation"}: always numbers.
    """
    relation = stereo_relation(d, delta) if ratio_given is None else None
    if relation is not None:
        a, b, source = relation["px_per_view_per_stereo_px"], relation["offset_px_per_view"], "fit"
    else:
        a = ASSUMED_VIEW_DISPARITY_RATIO if ratio_given is None else float(ratio_given)
        source = "given ratio" if ratio_given is not None else "assumed ratio"
        if len(d) >= 200:
            b = float(np.median(delta - a * d))
            source += ", measured offset"
        else:
            b = 0.0
            source += ", no stereo match: offset 0"
        if ratio_given is None:
            logger.warning(
                "optics: the pair cannot measure the ratio of per-view to stereo disparity "
                "(%s); K assumes %.4f (pass --view-disparity-ratio)",
                "one depth only" if len(d) >= 200 else "too little texture",
                a,
            )
    return {
        "focus_disparity_px": round((focus_px_per_view - b) / a, 4),
        "K": round(blur_radius_views * a, 6),
        "source": source,
        "px_per_view_per_stereo_px": round(a, 6),
        "offset_px_per_view": round(b, 5),
        "relation": relation,
    }


# ---------------------------------------------------------------------------------------------
# output


def _display(linear: np.ndarray) -> np.ndarray:
    return linear_to_srgb(np.clip(linear, 0.0, 1.0)).astype(np.float32)


def _encode(linear: np.ndarray, color: str) -> np.ndarray:
    """Float image for `write_triplet`: sRGB-encoded and clipped, or linear / range."""
    if color == "linear":
        return np.clip(linear / LINEAR_PNG_RANGE, 0.0, 1.0).astype(np.float32)
    return _display(linear)


def clip_fractions(linear: np.ndarray) -> dict:
    """Fractions of values below 0, above 1 (sRGB clip) and above `LINEAR_PNG_RANGE`."""
    n = max(linear.size, 1)
    return {
        "below_0": round(float((linear < 0).sum()) / n, 6),
        "above_1": round(float((linear > 1).sum()) / n, 6),
        "above_linear_range": round(float((linear > LINEAR_PNG_RANGE).sum()) / n, 6),
    }


@dataclass(frozen=True)
class PairWindow:
    """The common scene window of two cameras' views (view pixels, (y, x) order).

    Attributes:
        left_yx, right_yx: top-left of the window in each camera's views.
        size_hw: window size.
        right_shift_xy: sub-pixel shift applied to the right view first (px).
    """

    left_yx: tuple[int, int]
    right_yx: tuple[int, int]
    size_hw: tuple[int, int]
    right_shift_xy: tuple[float, float]


def pair_window(
    left: LensletGrid, right: LensletGrid, left_hw: tuple[int, int], right_hw: tuple[int, int]
) -> PairWindow:
    """Crop both cameras' views to the same sensor window (so the same scene window).

    The right camera's view pixel (0, 0) lies at left view pixel (dx, dy) (same sensor
    position, `lightfield.view_offset_between`); its integer part moves the crops, its
    fraction is removed by resampling the right view.
    """
    dx, dy = lightfield.view_offset_between(left, right)
    nx, ny = round(dx), round(dy)
    ly, lx = max(0, ny), max(0, nx)
    ry, rx = max(0, -ny), max(0, -nx)
    h = min(left_hw[0] - ly, right_hw[0] - ry)
    w = min(left_hw[1] - lx, right_hw[1] - rx)
    if h < 8 or w < 8:
        raise InputError(
            f"the two cameras' lenslet grids overlap on only {max(h, 0)}x{max(w, 0)} px"
        )
    return PairWindow((ly, lx), (ry, rx), (h, w), (round(dx - nx, 4), round(dy - ny, 4)))


def _shift_subpixel(img: np.ndarray, shift_xy: tuple[float, float]) -> np.ndarray:
    """img(x − fx, y − fy) (bilinear, edges replicated); the identity for a zero shift."""
    if shift_xy == (0.0, 0.0):
        return img
    m = np.array([[1, 0, -shift_xy[0]], [0, 1, -shift_xy[1]]], np.float32)
    h, w = img.shape[:2]
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    return cv2.warpAffine(img, m, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)


def _crop(img: np.ndarray, yx: tuple[int, int], hw: tuple[int, int]) -> np.ndarray:
    return img[yx[0] : yx[0] + hw[0], yx[1] : yx[1] + hw[1]]


def _camera_meta(
    cap: lytro.Capture, white: lfwhite.WhiteImage | None, grid: LensletGrid, n_views: int
) -> dict:
    info = cap.info
    return {
        "file": str(cap.path),
        "camera_model": info.model,
        "camera_serial": info.serial,
        "sensor_serial": info.sensor_serial,
        "raw_size_wh": [info.raw.width, info.raw.height],
        "bayer": info.raw.bayer,
        "zoom_step": info.zoom_step,
        "focus_step": info.focus_step,
        "white_image": white.source if white else None,
        "calibration": grid.summary(),
        "views_valid": int(
            sum(grid.view_valid(n_views, v, u) for v in range(n_views) for u in range(n_views))
        ),
        "view_step_px": round(lightfield.view_step_px(grid, n_views), 5),
    }


def _write(
    out: Path,
    config: LfConfig,
    caps,
    whites,
    grids,
    n_views: int,
    res: LeftResult,
    right_view: np.ndarray | None,
) -> ExtractResult:
    left, defocus, delta_map = res.central, res.defocus, res.delta_map
    right, window = None, None
    if right_view is not None:
        window = pair_window(grids[0], grids[1], left.shape[:2], right_view.shape[:2])
        right = _crop(
            _shift_subpixel(right_view, window.right_shift_xy), window.right_yx, window.size_hw
        )
        left, defocus, delta_map = (
            _crop(a, window.left_yx, window.size_hw) for a in (left, defocus, delta_map)
        )
    d, delta = (np.empty(0), np.empty(0))
    if right is not None:
        d, delta = stereo_matches(left, right, delta_map)
    opt = optics(
        d,
        delta,
        res.disparity_px_per_view,
        blur_radius_views(res.views_used),
        config.view_disparity_ratio,
    )
    meta = _meta(caps, whites, grids, n_views, res, left, opt, window, config.color)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    if res.lightfield is not None:
        files += _write_lightfield(out, res.lightfield, config.bits)
    triplet = Triplet(
        left=_encode(left, config.color),
        right=None if right is None else _encode(right, config.color),
        defocus=_encode(defocus, config.color),
        meta=meta,
    )
    write_triplet(out, triplet, bits=16 if config.color == "linear" else config.bits)
    names = ["left.png", "defocus.png"] + (["right.png"] if right is not None else [])
    return ExtractResult(out, False, files + [out / n for n in names] + [out / "meta.json"], meta)


def _window_meta(window: PairWindow | None) -> dict | None:
    if window is None:
        return None
    return {
        "left_origin_yx": list(window.left_yx),
        "right_origin_yx": list(window.right_yx),
        "size_hw": list(window.size_hw),
        "right_subpixel_shift_xy": list(window.right_shift_xy),
        "meaning": "both views cropped to the same sensor window: the only offset between "
        "left.png and right.png is the stereo disparity",
    }


def _color_meta(color: str, left: np.ndarray) -> dict:
    encoding = (
        f"16-bit linear: value = PNG / 65535 * {LINEAR_PNG_RANGE} (1 = white-image level), "
        "only negatives and values above the range clipped"
        if color == "linear"
        else "sRGB-encoded, clipped to [0, 1]"
    )
    return {
        "mode": color,
        "encoding": encoding,
        "linear_png_range": LINEAR_PNG_RANGE if color == "linear" else None,
        "pipeline": "(raw - black) / (white - black) per demosaiced channel, times the white "
        "image's channel response (r, b relative to g), then ccm @ diag(white-balance gains)",
        "left_clipped": clip_fractions(left),
    }


def _meta(caps, whites, grids, n_views, res: LeftResult, left, opt, window, color) -> dict:
    cams = [_camera_meta(c, w, g, n_views) for c, w, g in zip(caps, whites, grids, strict=True)]
    return {
        "focus_disparity_px": opt["focus_disparity_px"],
        "K": opt["K"],
        "optics": {
            "source": opt["source"],
            "px_per_view_per_stereo_px": opt["px_per_view_per_stereo_px"],
            "offset_px_per_view": opt["offset_px_per_view"],
            "blur_radius_px": "K * |d - focus_disparity_px|, d = stereo disparity in px "
            "between left.png and right.png (x_right = x_left - d)",
        },
        "stereo_relation": opt["relation"],
        "source": "lf-extract",
        "hdfd_version": __version__,
        "generation": caps[0].info.generation,
        "cameras": {"left": cams[0], **({"right": cams[1]} if len(cams) > 1 else {})},
        "size_hw": [int(left.shape[0]), int(left.shape[1])],
        "window": _window_meta(window),
        "n_views": n_views,
        "refocus": {
            "disparity_px_per_view": round(res.disparity_px_per_view, 5),
            "auto": res.auto_range is not None,
            "auto_range_px_per_view": None
            if res.auto_range is None
            else [round(x, 4) for x in res.auto_range],
            "aperture_views": res.aperture_views,
            "views_averaged": res.views_used,
            "blur_radius_views": round(blur_radius_views(res.views_used), 4),
            "blur_radius_px": "blur_radius_views * |disparity_px_per_view(point) - "
            "refocus.disparity_px_per_view| = K * |d - focus_disparity_px| (d: stereo px)",
        },
        "images": {
            "left": "central view of left capture",
            "right": "central view of right capture",
            "defocus": "shift-and-add refocus of the left light field",
        },
        "color": _color_meta(color, left),
    }


def _write_lightfield(out: Path, lf: lightfield.LightField, bits: int) -> list[Path]:
    """lightfield.npy (float16 sRGB (V, U, H, W, 3)) and views.png (tiled; 8-bit when large)."""
    n_v, n_u, h, w, _ = lf.views.shape
    srgb = np.empty(lf.views.shape, np.float16)
    big = n_v * n_u * h * w * 3 > 5e7
    dtype, top = (np.uint8, 255.0) if bits == 8 or big else (np.uint16, 65535.0)
    tiles = np.empty((n_v * h, n_u * w, 3), dtype)
    for v in range(n_v):
        for u in range(n_u):
            view = _display(lf.views[v, u])
            srgb[v, u] = view
            tiles[v * h : (v + 1) * h, u * w : (u + 1) * w] = np.rint(view * top)
    with atomic_path(out / "lightfield.npy") as tmp:
        np.save(tmp, srgb)
    write_png(out / "views.png", tiles)
    return [out / "lightfield.npy", out / "views.png"]
