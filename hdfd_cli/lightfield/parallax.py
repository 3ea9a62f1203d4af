"""Parallax inside a capture and across the pair, and the defocused image's optics from them.

Two disparities describe a scene point:

* the **per-view disparity** δ (px per view step): the point appears in view (v, u) at
  ``x − (u − c)·δ, y − (v − c)·δ`` — views in the decoder's *sensor* convention
  (`hdfd_cli.lightfield.decode`: u grows with the sample's offset along the lenslet rows);
* the **stereo disparity** d (px between ``left.png`` and ``right.png``,
  ``x_right = x_left − d``).

Both are affine in inverse depth, so ``δ = a·d + b``: a is the view baseline over the stereo
baseline, b the per-view disparity at infinity (set by the main lens's focus). **The sign of
a is not fixed**: which way the views run against the stereo baseline depends on the camera
(micro-images are inverted images of the main-lens aperture), the readout and the rig, so
both signs are normal. `fit_relation` fits a and b with their signs and says how well; a
refocus at δ_f over a disk of views of radius R then blurs a point by
``R·|δ − δ_f| = R·|a|·|d − (δ_f − b)/a|``, i.e. ``K = R·|a|`` and
``focus_disparity_px = (δ_f − b)/a`` (`optics`). The far end of the scene is the smallest d:
the low end of δ when a > 0, the high end when a < 0 (`far_end_focus`).

Numpy + OpenCV (SGBM); no torch.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb
from hdfd_cli.sgbm import create_matcher

logger = logging.getLogger(__name__)

#: per-view disparity per px of stereo disparity assumed when nothing measures it (a single
#: capture, or a pair whose fit is not usable; the simulated rig of examples/lytro_demo.py)
ASSUMED_VIEW_DISPARITY_RATIO = 0.015
#: fewest pixels matched in both maps for a fit
MIN_MATCHES = 200
#: least spread (5th to 95th percentile) of the matched stereo disparities for a fit, px
MIN_STEREO_SPAN_PX = 2.0
#: the fitted slope must exceed its standard error this many times
MIN_SLOPE_SIGNIFICANCE = 4.0
#: and the line must explain at least this share of the variance of δ (R²)
MIN_R2 = 0.3
#: largest |per-view disparity| the view matcher searches, px per view
MAX_VIEW_DISPARITY_PX = 1.5
#: percentile of the scene's per-view disparities taken as its far (or near) end
END_PERCENTILE = 5.0


# ---------------------------------------------------------------------------------------------
# matching


def _gray8(linear: np.ndarray) -> np.ndarray:
    return np.rint(linear_to_srgb(np.clip(linear, 0, 1)).mean(axis=2) * 255).astype(np.uint8)


def _gray(linear: np.ndarray) -> np.ndarray:
    """Float32 (H, W) sRGB-encoded luminance in [0, 1] (what SGBM matches, unquantised)."""
    return linear_to_srgb(np.clip(linear, 0, 1)).mean(axis=2).astype(np.float32)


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
    map is referenced to view (c, c − k) (within k·|δ| px of the central view). Either sign
    of δ is searched, up to `MAX_VIEW_DISPARITY_PX`.
    """
    scale = 2
    need = 16 * max(1, math.ceil(2 * k * MAX_VIEW_DISPARITY_PX * scale / 16))
    half = max(16, min(need, 16 * (view_minus.shape[1] * scale // 64)))  # ≤ a quarter width

    def up(img):
        return cv2.resize(_gray8(img), None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)

    disp = _sgbm(up(view_minus), up(view_plus), -half, 2 * half)
    shift = refine_disparity(_gray(view_minus), _gray(view_plus), disp[::scale, ::scale] / scale)
    return shift / (2 * k)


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


# ---------------------------------------------------------------------------------------------
# the relation δ = a·d + b


@dataclass(frozen=True)
class Relation:
    """A robust line fit ``δ = a·d + b`` over the matched pixels, and its quality.

    Attributes:
        slope: a, px per view per px of stereo disparity (either sign); NaN when not fitted.
        offset: b, px per view.
        slope_stderr: standard error of a (inliers, residual scatter / spread of d).
        r2: share of the variance of δ (inliers) the line explains.
        median_abs_residual: px per view, inliers.
        pixels_matched, pixels_used: matched in both maps, kept as inliers.
        stereo_span_px: 5th to 95th percentile of the matched d.
        usable: the fit passes every check (enough pixels, depths, significance, R²).
        reason: why not, in words (None when usable).
    """

    slope: float
    offset: float
    slope_stderr: float
    r2: float
    median_abs_residual: float
    pixels_matched: int
    pixels_used: int
    stereo_span_px: float
    usable: bool
    reason: str | None

    @property
    def significance(self) -> float:
        """|a| / stderr(a) (inf for an exact fit, NaN when not fitted)."""
        if not math.isfinite(self.slope):
            return math.nan
        return abs(self.slope) / self.slope_stderr if self.slope_stderr > 0 else math.inf

    def summary(self) -> dict:
        """JSON-ready figures (numbers rounded, NaN as None)."""

        def num(x: float, nd: int):
            return None if not math.isfinite(x) else round(float(x), nd)

        out = asdict(self)
        for key, nd in (
            ("slope", 6),
            ("offset", 5),
            ("slope_stderr", 7),
            ("r2", 4),
            ("median_abs_residual", 5),
            ("stereo_span_px", 3),
        ):
            out[key] = num(out[key], nd)
        sig = self.significance
        out["slope_significance"] = None if math.isnan(sig) else min(round(sig, 2), 1e6)
        return out


def fit_relation(d: np.ndarray, delta: np.ndarray) -> Relation:
    """Fit ``δ = a·d + b`` (either sign of a) and judge it; see `Relation` for the checks."""
    n = int(len(d))
    if n < MIN_MATCHES:
        reason = f"too little texture matched between the views ({n} pixels, need {MIN_MATCHES})"
        return _no_fit(n, float(np.ptp(d)) if n else 0.0, reason)
    span = float(np.subtract(*np.percentile(d, [95, 5])))
    if span < MIN_STEREO_SPAN_PX:
        reason = (
            f"the scene spans only {span:.2f} px of stereo disparity (one depth: the slope "
            f"is not measurable; need {MIN_STEREO_SPAN_PX:g} px)"
        )
        return _no_fit(n, span, reason)
    keep = np.ones(n, bool)
    for _ in range(4):
        a, b = np.polyfit(d[keep], delta[keep], 1)
        res = np.abs(a * d + b - delta)
        keep = res <= max(3.0 * np.median(res[keep]), 1e-3)
    a, b = (float(x) for x in np.polyfit(d[keep], delta[keep], 1))
    dk, yk = d[keep], delta[keep]
    resid = yk - (a * dk + b)
    m = int(keep.sum())
    sxx = float(((dk - dk.mean()) ** 2).sum())
    sigma = math.sqrt(float((resid**2).sum()) / max(m - 2, 1))
    se = sigma / math.sqrt(sxx) if sxx > 0 else math.inf
    sst = float(((yk - yk.mean()) ** 2).sum())
    r2 = 1.0 - float((resid**2).sum()) / sst if sst > 0 else 0.0
    reason = None
    if not (abs(a) >= MIN_SLOPE_SIGNIFICANCE * se):
        reason = (
            f"the slope {a:+.5f} ± {se:.5f} px/view per px is not significant (need "
            f"|a| ≥ {MIN_SLOPE_SIGNIFICANCE:g} standard errors)"
        )
    elif r2 < MIN_R2:
        reason = f"the line explains only {100 * r2:.0f} % of the per-view disparities (R²)"
    mad = float(np.median(np.abs(resid)))
    return Relation(a, b, se, r2, mad, n, m, span, reason is None, reason)


def _no_fit(n: int, span: float, reason: str) -> Relation:
    nan = math.nan
    return Relation(nan, nan, nan, nan, nan, n, 0, span, False, reason)


def stereo_relation(d: np.ndarray, delta: np.ndarray) -> dict | None:
    """The fit of `fit_relation` as a dict when usable (either sign), else None."""
    rel = fit_relation(d, delta)
    if not rel.usable:
        return None
    return {
        "px_per_view_per_stereo_px": rel.slope,
        "offset_px_per_view": rel.offset,
        "fit_median_abs_px_per_view": rel.median_abs_residual,
        "pixels_used": rel.pixels_used,
    }


# ---------------------------------------------------------------------------------------------
# refocus target and optics


def far_end_focus(
    delta_map: np.ndarray, slope_sign: float = 1.0
) -> tuple[float, tuple[float, float] | None]:
    """The far end of the scene's per-view disparities: where the refocus puts its focus.

    The far end is the smallest stereo disparity: the `END_PERCENTILE` (low end) of δ when
    δ grows with d (``slope_sign`` > 0), the 100 − `END_PERCENTILE` (high end) when it falls.
    Blur then grows monotonically towards the camera.

    Returns:
        (in-focus disparity px per view, (low, high) percentile of δ); (0, None) when too
        little texture is matched.
    """
    good = delta_map[np.isfinite(delta_map)]
    if good.size < 100:
        logger.warning("auto refocus: too little texture matched; focusing at 0 px/view")
        return 0.0, None
    lo, hi = (float(x) for x in np.percentile(good, [END_PERCENTILE, 100 - END_PERCENTILE]))
    return (lo if slope_sign >= 0 else hi), (lo, hi)


def auto_focus(delta_map: np.ndarray) -> tuple[float, tuple[float, float] | None]:
    """`far_end_focus` for views whose per-view disparity grows with depth's inverse."""
    return far_end_focus(delta_map, 1.0)


def optics(
    d: np.ndarray,
    delta: np.ndarray,
    focus_px_per_view: float,
    blur_radius_views: float,
    ratio_given: float | None,
    relation: Relation | None = None,
    stereo: bool = True,
) -> dict:
    """The defocused image's optics in stereo px: blur radius ``K·|d − focus_disparity_px|``.

    ``K = R·|a|`` and ``focus_disparity_px = (δ_f − b)/a`` (module docstring). The slope a
    comes from, in order: the rig (`ratio_given`, either sign), the pair's fit (`relation`,
    when usable), or `ASSUMED_VIEW_DISPARITY_RATIO`; b from the fit when a is the fit's, else
    the median of δ − a·d over the matched pixels, else 0 (nothing matched). A warning names
    the real reason when a pair's optics rest on the assumed ratio, and when a given ratio's
    sign disagrees with a usable fit; a single capture (`stereo` False) only logs it.

    Returns:
        {"focus_disparity_px", "K", "source", "px_per_view_per_stereo_px",
        "offset_px_per_view", "relation"}: numbers always (relation: the fit's figures).
    """
    if relation is None and stereo:
        relation = fit_relation(d, delta)
    if ratio_given is not None:
        a, source = float(ratio_given), "given ratio"
        if relation is not None and relation.usable and relation.slope * a < 0:
            logger.warning(
                "optics: the given --view-disparity-ratio %+.5f has the opposite sign of "
                "the pair's fit %+.5f (R² %.2f): check its sign and --view-axes",
                a,
                relation.slope,
                relation.r2,
            )
    elif relation is not None and relation.usable:
        a, source = relation.slope, "fit"
    else:
        a, source = ASSUMED_VIEW_DISPARITY_RATIO, "assumed ratio"
        _say_assumed(relation, stereo, a)
    if source == "fit":
        b = relation.offset
    elif len(d) >= MIN_MATCHES:
        b = float(np.median(delta - a * d))
        source += ", measured offset"
    else:
        b = 0.0
        source += ", no stereo match: offset 0" if stereo else ", single capture: offset 0"
    return {
        "focus_disparity_px": round((focus_px_per_view - b) / a, 4),
        "K": round(blur_radius_views * abs(a), 6),
        "source": source,
        "px_per_view_per_stereo_px": round(a, 6),
        "offset_px_per_view": round(b, 5),
        "relation": None if relation is None else relation.summary(),
    }


def _say_assumed(relation: Relation | None, stereo: bool, a: float) -> None:
    if not stereo:
        logger.info(
            "optics: a single capture has no stereo disparity; K and focus_disparity_px "
            "assume %.4f px per view per stereo px (pass --view-disparity-ratio)",
            a,
        )
        return
    logger.warning(
        "optics: the pair's fit of per-view against stereo disparity is not usable: %s; "
        "K and focus_disparity_px assume %.4f (pass --view-disparity-ratio)",
        relation.reason if relation is not None else "no fit",
        a,
    )
