"""`hdfd lf-extract`: two Lytro captures → an all-focus stereo pair plus a refocused left image.

The paper's real-scene rig: two captures from a translation stage. Each capture is calibrated
(white image → lenslet grid, checked against the capture's own micro-images; or metadata
lattice refined on the picture), its listed hot pixels are corrected, it is decoded to a 4D
light field, and the triplet is

* ``left.png`` / ``right.png``: the central sub-aperture views (pinhole aperture: all in focus),
  cropped to the same sensor window (`pair_window`),
* ``defocus.png``: shift-and-add refocus of the left light field over its valid views, focused
  at the far end of the scene (`hdfd_cli.lightfield.parallax.far_end_focus`, with the sign of
  the pair's parallax relation) unless told otherwise,
* ``meta.json`` (written last): the optics ``focus_disparity_px`` (stereo px between left.png
  and right.png of the points in focus in defocus.png) and ``K`` (blur radius px per px of
  that disparity), always numbers (`parallax.optics`), the fit they come from and its
  quality, calibration figures (measured on the capture) and coverage, the window, refocus
  parameters, view axes, colour encoding, cameras' serials.

No ``disparity.pfm`` (real captures have no ground truth). ``save_lightfield`` also writes
``views.png`` and ``lightfield.npy``, ``eslf`` the ESLF mosaic (`hdfd_cli.lightfield.output`);
these never change the triplet (the same views, refocused in the same order). A single capture
writes ``left.png``, ``defocus.png``, ``views.png`` and ``lightfield.npy``.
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
from hdfd_cli.errors import InputError
from hdfd_cli.io import write_json
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import decode as lightfield
from hdfd_cli.lightfield import defects as lfdefects
from hdfd_cli.lightfield import output, parallax
from hdfd_cli.lightfield import white as lfwhite
from hdfd_cli.lightfield.calibrate import CaptureCheck
from hdfd_cli.lightfield.decode import LensletGrid, Prepared, RefocusAccumulator
from hdfd_cli.lightfield.output import LINEAR_PNG_RANGE as LINEAR_PNG_RANGE
from hdfd_cli.lightfield.parallax import (
    ASSUMED_VIEW_DISPARITY_RATIO as ASSUMED_VIEW_DISPARITY_RATIO,
)
from hdfd_cli.lightfield.parallax import auto_focus as auto_focus
from hdfd_cli.lightfield.parallax import refine_disparity as refine_disparity
from hdfd_cli.lightfield.parallax import stereo_matches as stereo_matches
from hdfd_cli.lightfield.parallax import stereo_relation as stereo_relation
from hdfd_cli.lightfield.parallax import view_disparity_map as view_disparity_map

logger = logging.getLogger(__name__)

#: threads of the shift-and-add refocus (OpenCV releases the GIL); the split is fixed, so the
#: sum is the same whatever the number of cores
REFOCUS_PARTS = 2


@dataclass(frozen=True)
class LfConfig:
    """Options of `extract`.

    Attributes:
        white_left, white_right: white-image source per capture (see `hdfd_cli.lightfield.white`).
        calibration: calibration folders/archives/tars (one per camera, or a folder of them)
            used for captures without a white image.
        refocus_disparity_px_per_view: in-focus per-view disparity of the refocused image (in
            the `view_axes` convention); None = auto (the far end of the scene).
        aperture_views: radius of the disk of views averaged (views); None = every valid view.
            Invalid views (see `LensletGrid.view_valid`) are never averaged.
        view_disparity_ratio: per-view disparity per px of stereo disparity of the rig (view
            baseline / stereo baseline, either sign, `view_axes` convention); None = fitted on
            the pair (see `parallax.optics`).
        color: "srgb" (clipped, sRGB-encoded PNGs) or "linear" (linear, not clipped, scaled by
            1 / `LINEAR_PNG_RANGE`, gAMA 1.0).
        n_views: views per axis (None: 11 on the F01, 15 on the Illum).
        save_lightfield: also write views.png and lightfield.npy.
        eslf: also write lightfield.eslf.png (ESLF mosaic).
        view_axes: "sensor" (LF Toolbox's order) or "flipped" (`hdfd_cli.lightfield.output`).
        force: use a white image whose lattice disagrees with the capture (warn instead).
        max_input_bytes: largest Lytro file or calibration member read.
        overwrite: redo a complete output folder.
        bits: PNG bits per channel (8 or 16; linear PNGs are always 16).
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
    eslf: bool = False
    view_axes: str = "sensor"
    force: bool = False
    max_input_bytes: int = lytro.MAX_FILE_BYTES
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


@dataclass
class Side:
    """One capture, calibrated: its white image, lattice, check against the capture."""

    cap: lytro.Capture
    white: lfwhite.WhiteImage | None
    grid: LensletGrid
    check: CaptureCheck | None
    defects_corrected: int


def expected_files(stereo: bool, save_lightfield: bool, eslf: bool = False) -> list[str]:
    names = ["left.png", "defocus.png"] + (["right.png"] if stereo else [])
    if save_lightfield or not stereo:
        names += ["views.png", "lightfield.npy"]
    if eslf:
        names.append("lightfield.eslf.png")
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
    names = expected_files(right is not None, config.save_lightfield, config.eslf)
    if not config.overwrite and all((out / n).exists() for n in names):
        logger.info("%s: complete, skipped (use --overwrite to redo)", out)
        return ExtractResult(out, True, [out / n for n in names])
    limit = config.max_input_bytes
    with ThreadPoolExecutor(max_workers=1) as pool:  # the right capture runs beside the left
        right_read = pool.submit(lytro.read_capture, right, True, limit) if right else None
        caps = [lytro.read_capture(left, max_bytes=limit)]
        caps += [right_read.result()] if right_read else []
        _check_pair(caps)
        n_views = config.n_views or lytro.DEFAULT_VIEWS[caps[0].info.generation]
        right_job = pool.submit(_right_job, caps[1], config, n_views) if right else None
        left_side = _calibrated(caps[0], config.white_left, config)
        prep = _prepare(left_side)
        del caps[0].raw  # free memory: the prepared image replaces it
        views = _left_views(prep, n_views, config, stereo=right is not None)
        sides, right_view = [left_side], None
        if right_job is not None:
            right_side, right_view = right_job.result()
            sides.append(right_side)
    pair = _pair(views, sides, right_view, config)
    focus_sensor, auto_range = _focus(config, views, pair)
    views.defocus = _refocus(prep, views, n_views, focus_sensor, config)
    del prep
    return _write(out, config, sides, n_views, views, pair, focus_sensor, auto_range)


def _right_job(cap: lytro.Capture, config: LfConfig, n_views: int):
    """Calibration and central view of the right capture."""
    side = _calibrated(cap, config.white_right, config)
    view = _central_direct(side, n_views)
    del cap.raw
    return side, view


def _check_pair(caps: list[lytro.Capture]) -> None:
    for cap in caps:
        if cap.info.modulation:
            raise InputError(
                f"{cap.path}: is a white image (modulation frame), not a picture: give it "
                "with --white-left / --white-right"
            )
    if len(caps) == 2 and caps[0].info.model != caps[1].info.model:
        raise InputError(
            f"{caps[0].path} is from a {caps[0].info.model} camera but "
            f"{caps[1].path} is from a {caps[1].info.model}: use one camera model"
        )


def _calibrated(cap: lytro.Capture, white_path: Path | None, config: LfConfig) -> Side:
    """White image, hot-pixel correction, lattice, and the white checked on the capture."""
    cap.raw, fixed = lfdefects.correct_pixels(cap.raw, cap.defects)
    if fixed:
        logger.info("%s: %d listed hot/defective pixels corrected", cap.path, fixed)
    white = _resolve_white(cap, white_path, config)
    if white is None:
        grid = lightfield.calibrate_from_raw(cap.raw, cap.info)
        check = None
    else:
        white.dn, _ = lfdefects.correct_pixels(white.dn, cap.defects)
        grid = lightfield.calibrate_from_white(white.dn, white.info, cap.info.mla)
        check = lfwhite.check_white_on_capture(white, cap, grid, force=config.force)
    logger.info("%s: lenslet grid %s", cap.path, grid.summary())
    return Side(cap, white, grid, check, fixed)


def _resolve_white(
    cap: lytro.Capture, white: Path | None, config: LfConfig
) -> lfwhite.WhiteImage | None:
    limit = config.max_input_bytes
    if white is not None:
        w = lfwhite.load_white(white, cap, limit)
    elif config.calibration:
        cands = [
            c for path in config.calibration for c in lfwhite.calibration_candidates(path, limit)
        ]
        w = lfwhite.select_white(cands, cap, ", ".join(map(str, config.calibration)))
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


def _white_dn(side: Side) -> tuple[np.ndarray, lytro.FrameInfo]:
    if side.white is None:
        return lightfield.synthetic_white(side.grid, side.cap.info.raw), side.cap.info
    return side.white.dn, side.white.info


def _prepare(side: Side) -> Prepared:
    dn, winfo = _white_dn(side)
    cap = side.cap
    synthetic = side.white is None
    return lightfield.prepare(cap.raw, cap.info, dn, winfo, side.grid, synthetic)


def _central_direct(side: Side, n_views: int) -> np.ndarray:
    """The central view alone (no full-image devignetting: cheaper for the right capture)."""
    c = n_views // 2
    dn, winfo = _white_dn(side)
    cap = side.cap
    views = lightfield.sample_views_direct(
        cap.raw, cap.info, dn, winfo, side.grid, n_views, [(c, c)]
    )
    return views[(c, c)]


# ---------------------------------------------------------------------------------------------
# left light field: central view, per-view disparity, refocus


@dataclass
class LeftViews:
    """What the left capture gives: central view, per-view disparity map, views to average."""

    central: np.ndarray
    delta_map: np.ndarray
    refocus: list[tuple[int, int]]
    aperture_views: float
    lightfield: lightfield.LightField | None
    defocus: np.ndarray | None = None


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


def _left_views(prep: Prepared, n_views: int, config: LfConfig, stereo: bool) -> LeftViews:
    c = n_views // 2
    chosen, aperture = refocus_views(prep.grid, n_views, config.aperture_views)
    need_all = config.save_lightfield or config.eslf or not stereo
    lf = lightfield.decode_lightfield(prep, n_views, clip=False) if need_all else None
    # the outermost valid views are the least accurate (near the micro-image rim)
    k = max(1, min(round(0.7 * aperture), c))

    def view(u: int) -> np.ndarray:
        if lf is not None:
            return lf.views[c, u]
        return lightfield.sample_view(prep, n_views, c, u)

    delta_map = view_disparity_map(view(c - k), view(c + k), k)
    return LeftViews(view(c), delta_map, chosen, aperture, lf)


def _refocus(
    prep: Prepared, views: LeftViews, n_views: int, focus: float, config: LfConfig
) -> np.ndarray:
    """Shift-and-add of the chosen views at per-view disparity `focus` (sensor convention).

    The views are split into `REFOCUS_PARTS` fixed runs summed in threads, then added in
    order, so the result does not depend on whether the views were decoded beforehand.
    """
    parts = [views.refocus[i::REFOCUS_PARTS] for i in range(REFOCUS_PARTS)]
    bar = tqdm(
        total=len(views.refocus), desc="refocus", leave=False, disable=config.progress_disable
    )

    def run(part: list[tuple[int, int]]) -> RefocusAccumulator:
        acc = RefocusAccumulator(n_views, focus)
        for v, u in part:
            if views.lightfield is not None:
                img = views.lightfield.views[v, u]
            else:
                img = lightfield.sample_view(prep, n_views, v, u)
            acc.add(v, u, img)
            bar.update(1)
        return acc

    with ThreadPoolExecutor(max_workers=REFOCUS_PARTS) as pool:
        accs = list(pool.map(run, parts))
    bar.close()
    total = accs[0].total
    for acc in accs[1:]:
        if acc.total is not None:
            total = acc.total if total is None else total + acc.total
    if total is None:
        raise InputError("refocus: no views inside the aperture")
    return (total / sum(a.count for a in accs)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# the pair: window, matches, relation; the refocus target


@dataclass
class Pair:
    """The cropped pair and what it measures (all per-view values in the sensor convention)."""

    left: np.ndarray
    right: np.ndarray | None
    delta_map: np.ndarray
    window: PairWindow | None
    d: np.ndarray
    delta: np.ndarray
    relation: parallax.Relation | None


def _pair(views: LeftViews, sides: list[Side], right_view, config: LfConfig) -> Pair:
    left, delta_map = views.central, views.delta_map
    if right_view is None:
        empty = np.empty(0)
        return Pair(left, None, delta_map, None, empty, empty, None)
    grids = [s.grid for s in sides]
    window = pair_window(grids[0], grids[1], left.shape[:2], right_view.shape[:2])
    right = _crop(
        _shift_subpixel(right_view, window.right_shift_xy), window.right_yx, window.size_hw
    )
    left, delta_map = (_crop(a, window.left_yx, window.size_hw) for a in (left, delta_map))
    d, delta = stereo_matches(left, right, delta_map)
    relation = parallax.fit_relation(d, delta)
    return Pair(left, right, delta_map, window, d, delta, relation)


def _focus(config: LfConfig, views: LeftViews, pair: Pair) -> tuple[float, tuple | None]:
    """The refocus's per-view disparity (sensor convention) and, when auto, the δ range.

    Auto: the far end of the scene (smallest stereo disparity), whose side of the δ range
    follows the sign of the relation: the given ratio's, else the pair's usable fit's, else
    positive (a single capture cannot tell; `--view-disparity-ratio` or a pair can).
    """
    sign = output.view_axis_sign(config.view_axes)
    if config.refocus_disparity_px_per_view is not None:
        return sign * config.refocus_disparity_px_per_view, None
    if config.view_disparity_ratio is not None:
        slope = sign * config.view_disparity_ratio
    elif pair.relation is not None and pair.relation.usable:
        slope = pair.relation.slope
    else:
        slope = 1.0
    return parallax.far_end_focus(views.delta_map, slope)


# ---------------------------------------------------------------------------------------------
# output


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


def _write(
    out: Path,
    config: LfConfig,
    sides: list[Side],
    n_views: int,
    views: LeftViews,
    pair: Pair,
    focus: float,
    auto_range: tuple | None,
) -> ExtractResult:
    defocus = views.defocus
    if pair.window is not None:
        defocus = _crop(defocus, pair.window.left_yx, pair.window.size_hw)
    sign = output.view_axis_sign(config.view_axes)
    ratio = None if config.view_disparity_ratio is None else sign * config.view_disparity_ratio
    radius = blur_radius_views(len(views.refocus))
    opt = parallax.optics(
        pair.d, pair.delta, focus, radius, ratio, pair.relation, stereo=pair.right is not None
    )
    meta = _meta(config, sides, n_views, views, pair, opt, focus, auto_range)
    out.mkdir(parents=True, exist_ok=True)
    (out / "meta.json").unlink(missing_ok=True)  # the folder is incomplete until it is back
    files = []
    if views.lightfield is not None:
        files += output.write_lightfield(
            out,
            views.lightfield.views,
            views.lightfield.valid,
            config.color,
            config.bits,
            config.view_axes,
            tiles=config.save_lightfield or pair.right is None,
            eslf=config.eslf,
        )
    images = {"left": pair.left, "right": pair.right, "defocus": defocus}
    for name, img in images.items():
        if img is not None:
            files.append(output.write_image(out / f"{name}.png", img, config.color, config.bits))
    files.append(write_json(out / "meta.json", meta))
    return ExtractResult(out, False, files, meta)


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
        "only negatives and values above the range clipped; gAMA 1.0 and cHRM (sRGB "
        "primaries, D65) chunks; lightfield.npy float16 linear, not clipped"
        if color == "linear"
        else "sRGB-encoded, clipped to [0, 1]; lightfield.npy float16 sRGB"
    )
    return {
        "mode": color,
        "encoding": encoding,
        "linear_png_range": LINEAR_PNG_RANGE if color == "linear" else None,
        "pipeline": "(raw - black) / (white - black) per demosaiced channel, times the white "
        "image's channel response (r, b relative to g), then ccm @ diag(white-balance gains)",
        "left_clipped": clip_fractions(left),
    }


def _camera_meta(side: Side, n_views: int) -> dict:
    cap, grid, info = side.cap, side.grid, side.cap.info
    calibration = grid.summary()
    if side.check is not None:
        calibration["white_fit_residual_px"] = calibration["fit_residual_px"]
        calibration.update(side.check.summary())
        calibration["fit_residual_meaning"] = (
            "median distance between the white image's lattice and the lattice fitted to the "
            "micro-image centres measured on this capture"
        )
    return {
        "file": str(cap.path),
        "camera_model": info.model,
        "camera_serial": info.serial,
        "sensor_serial": info.sensor_serial,
        "raw_size_wh": [info.raw.width, info.raw.height],
        "bayer": info.raw.bayer,
        "zoom_step": info.zoom_step,
        "focus_step": info.focus_step,
        "white_image": side.white.source if side.white else None,
        "calibration": calibration,
        "defective_pixels_listed": int(len(cap.defects)),
        "defective_pixels_corrected": side.defects_corrected,
        "views_valid": int(
            sum(grid.view_valid(n_views, v, u) for v in range(n_views) for u in range(n_views))
        ),
        "view_step_px": round(lightfield.view_step_px(grid, n_views), 5),
    }


def _relation_meta(relation: dict | None, sign: float) -> dict | None:
    """The fit's figures in the output's view-axis convention."""
    if relation is None:
        return None
    out = dict(relation)
    for key in ("slope", "offset"):
        if out[key] is not None:
            out[key] = round(sign * out[key], 6)
    out["meaning"] = (
        "per-view disparity = slope * stereo disparity + offset (px per view, matched pixels)"
    )
    return out


def _meta(config, sides, n_views, views: LeftViews, pair: Pair, opt, focus, auto_range) -> dict:
    sign = output.view_axis_sign(config.view_axes)
    cams = [_camera_meta(s, n_views) for s in sides]
    left = pair.left
    auto = None if auto_range is None else sorted(round(sign * x, 4) for x in auto_range)
    radius = blur_radius_views(len(views.refocus))
    return {
        "focus_disparity_px": opt["focus_disparity_px"],
        "K": opt["K"],
        "optics": {
            "source": opt["source"],
            "px_per_view_per_stereo_px": round(sign * opt["px_per_view_per_stereo_px"], 6),
            "offset_px_per_view": round(sign * opt["offset_px_per_view"], 5),
            "blur_radius_px": "K * |d - focus_disparity_px|, d = stereo disparity in px "
            "between left.png and right.png (x_right = x_left - d)",
        },
        "stereo_relation": _relation_meta(opt["relation"], sign),
        "source": "lf-extract",
        "hdfd_version": __version__,
        "generation": sides[0].cap.info.generation,
        "cameras": {"left": cams[0], **({"right": cams[1]} if len(cams) > 1 else {})},
        "size_hw": [int(left.shape[0]), int(left.shape[1])],
        "window": _window_meta(pair.window),
        "n_views": n_views,
        "view_axes": {
            "convention": config.view_axes,
            "meaning": "view (v, u) samples each lenslet at ((u - c) a + (v - c) n) * step from "
            "its centre (a along the lenslet rows, n down across them; LF Toolbox's order)"
            if config.view_axes == "sensor"
            else "both view axes reversed from the sensor convention: view (v, u) is sensor "
            "view (N-1-v, N-1-u); per-view disparities change sign",
        },
        "refocus": {
            "disparity_px_per_view": round(sign * focus, 5),
            "auto": auto_range is not None,
            "auto_end": None if auto_range is None else "far",
            "auto_range_px_per_view": auto,
            "aperture_views": views.aperture_views,
            "views_averaged": len(views.refocus),
            "blur_radius_views": round(radius, 4),
            "blur_radius_px": "blur_radius_views * |disparity_px_per_view(point) - "
            "refocus.disparity_px_per_view| = K * |d - focus_disparity_px| (d: stereo px)",
        },
        "images": {
            "left": "central view of left capture",
            "right": "central view of right capture",
            "defocus": "shift-and-add refocus of the left light field",
        },
        "color": _color_meta(config.color, left),
    }
