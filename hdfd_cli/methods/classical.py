"""A training-free hybrid: stereo matching cost and defocus evidence in one semi-global matching.

Library layer: numpy, OpenCV and the compiled volume passes of `sgm_kernels` (numba); no
torch, no files. One cost volume over integer disparities ``d = 0 … D − 1`` of the left
view::

    C(x, d) = C_stereo(x, d) + λ(x) · C_blur(x, d)      (+ β·v(x)·C_prior(x, d), optional)

* ``C_stereo``: census transform (``census_px`` × ``census_px`` window, grey sRGB) Hamming
  distance between left pixel x and right pixel x − d, divided by the number of bits: [0, 1].
  Left of the image (x − d < 0) the right view is extended by its first column.
* ``C_blur``: how well the defocused image matches the all-focus left blurred at the radius
  the optics give, ``r = K·|d − d_f|`` px. The match is ``1 − NCC`` (clipped to [0, 1], then
  stretched per pixel over the radii to [0, 1]: ``blur_floor``) over a ``ncc_px`` window
  between the defocused image and the blurred all-focus image (both grey, blurred in linear
  light, compared in log light): gain and a power-law gamma change between the two images
  become offset and scale there, and cancel. The best of the shifts ``|s| ≤ shift_px`` (per
  axis) of the defocused image is taken, so ±1 px of misregistration costs nothing. The blur
  hypothesis is a Gaussian of the *second moment* of a disk of radius r (σ = r/2), so a disk,
  Gaussian or polygonal aperture of the same second moment ranks radii alike. Costs are
  computed on a grid of radii (``radius_step_px``) and interpolated linearly in r.
* ``λ(x) = blur_weight · blur_texture(x) · (1 + baseline_gain · (1 − stereo_texture(x)))``:
  ``blur_texture`` (any-direction local contrast, 0 … 1) says whether the blur evidence can
  mean anything at x; ``stereo_texture`` (contrast *along the baseline*, i.e. x-gradients,
  0 … 1) says whether stereo can, so blur decides where stereo cannot.
* ``C_prior`` (``sgbm_prior`` > 0): ``min(|d − d_sgbm|, τ)/τ`` where OpenCV SGBM's own
  disparity is valid (its left-right check and uniqueness), 0 elsewhere.

Aggregation: SGM (Hirschmüller 2008) along 8 paths (or 4) with penalties ``P1`` (±1 px) and
``P2`` (larger jumps) on the normalised cost, ``P2`` lowered across intensity edges of the
left image (``P2 / (1 + |ΔI| / edge_px)``, never below ``P1``). Then winner-take-all,
parabola sub-pixel refinement, uniqueness (second best outside ±1 px at least
``uniqueness`` × better), a left-right check (right disparities from the same aggregated
volume, ``|d_L(x) − d_R(x − d_L)| ≤ 1``), hole filling by the background rule of
``hdfd_cli.methods.baselines`` and a ``median_px`` median.

Defaults chosen on validation data only (Motorcycle, optics given, focus 12/32/52 px, kernel
15; ``bench/world_validation.py``): λ scale 0.1 with 4× more where the baseline has no texture
gave MAE 1.16 px / 6.2 % > 3 px, against 1.57 px / 7.7 % at 0.5 / 1×, 1.32 px / 6.4 % without
the blur term, and OpenCV SGBM's 1.33 px / 7.0 %; the SGBM prior (β 0.5) did not help there.

Without optics (NaN d_f or K) ``C_blur`` is left out and the method is stereo only; its
``describe()`` says so. :func:`classical_disparity` also returns the per-pixel reliability
(left-right consistent and unique) for use as a hint.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

import cv2
import numpy as np

from hdfd_cli.color import srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.optics import OPTICS_KEY, Optics
from hdfd_cli.search_range import searched_range_px
from hdfd_cli.sgbm import fill_holes_background, run_sgbm, sgbm_num_disparities, to_uint8

_ROWS_PER_BAND = 32  # rows per band of the volume passes that work a band at a time

NAME = "classical"
"""Baseline name of the training-free hybrid (``--baseline classical``)."""


@dataclass(frozen=True)
class ClassicalConfig:
    """Parameters of the training-free hybrid (module doc). Costs are in [0, 1] per term.

    Attributes:
        census_px: census window side, px (odd, ≤ 7: 48 bits fit a uint64).
        ncc_px: window side of the blur term's NCC, px (odd).
        shift_px: misregistration searched by the blur term, px per axis.
        radius_step_px: spacing of the radii the blur term is computed at, px.
        blur_floor: per-pixel stretch of the blur cost over the radii,
            ``(c − min)/(max − min + floor)`` (0: raw 1 − NCC).
        blur_weight: λ's scale.
        baseline_gain: how much more λ weighs where the baseline direction has no texture.
        texture_contrast: grey-level std (sRGB, 0 … 1) at which a window counts as half
            textured (for ``blur_texture`` and ``stereo_texture``).
        sgbm_prior: β of the SGBM prior term (0: none).
        prior_tau_px: τ, the prior's truncation, px.
        p1: SGM penalty of a ±1 px step.
        p2: SGM penalty of a larger jump (at no intensity edge).
        edge_px: intensity step (grey 0 … 255) that halves P2.
        paths: 4 or 8 SGM paths.
        uniqueness: relative margin of the best cost over the second best (outside ±1 px).
        median_px: final median filter side (0: none; 3 or 5).
    """

    census_px: int = 7
    ncc_px: int = 7
    shift_px: int = 1
    radius_step_px: float = 0.5
    blur_floor: float = 0.02
    blur_weight: float = 0.1
    baseline_gain: float = 4.0
    texture_contrast: float = 0.01
    sgbm_prior: float = 0.0
    prior_tau_px: float = 3.0
    p1: float = 0.05
    p2: float = 0.4
    edge_px: float = 16.0
    paths: int = 8
    uniqueness: float = 0.02
    median_px: int = 5

    def __post_init__(self) -> None:
        if self.census_px % 2 == 0 or not 3 <= self.census_px <= 7:
            raise InputError(f"census window must be odd, 3..7, got {self.census_px}")
        if self.ncc_px % 2 == 0 or self.ncc_px < 3:
            raise InputError(f"NCC window must be odd and ≥ 3, got {self.ncc_px}")
        if self.paths not in (4, 8):
            raise InputError(f"SGM paths must be 4 or 8, got {self.paths}")
        if self.median_px not in (0, 3, 5):
            raise InputError(f"median must be 0, 3 or 5 px, got {self.median_px}")


@dataclass
class ClassicalResult:
    """Output of :func:`classical_disparity` for one left view.

    Attributes:
        disparity_px: float32 (H, W), px, holes filled and median filtered.
        reliable: bool (H, W): left-right consistent and unique before filling.
        raw_disparity_px: float32 (H, W), px, sub-pixel WTA before the checks (NaN nowhere).
        used_blur: the blur term was in the volume (optics known and finite).
    """

    disparity_px: np.ndarray
    reliable: np.ndarray
    raw_disparity_px: np.ndarray
    used_blur: bool


# ----------------------------------------------------------------------------- cost terms


def grey(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luma of a float (H, W, 3) image, float32 (H, W); (H, W) passes through."""
    rgb = np.asarray(rgb, np.float32)
    if rgb.ndim == 2:
        return rgb
    return (rgb @ np.asarray([0.2126, 0.7152, 0.0722], np.float32)).astype(np.float32)


def census_cost(
    left_grey: np.ndarray, right_grey: np.ndarray, num_disp: int, window_px: int
) -> np.ndarray:
    """Census Hamming cost, float32 (H, W, D) in [0, 1] (module doc; compiled:
    `sgm_kernels.census_hamming`)."""
    from hdfd_cli.methods.sgm_kernels import census_bits, census_hamming

    bits = census_bits(left_grey, window_px), census_bits(right_grey, window_px)
    return census_hamming(*bits, num_disp, window_px * window_px - 1)


def _box(x: np.ndarray, window_px: int) -> np.ndarray:
    return cv2.boxFilter(x, cv2.CV_32F, (window_px, window_px), borderType=cv2.BORDER_REFLECT)


def _shifted(x: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """x moved by (dy, dx) px with replicated borders: out[y, x] = x[y − dy, x − dx]."""
    if dy == 0 and dx == 0:
        return x
    h, w = x.shape
    m: np.ndarray = np.float32([[1, 0, dx], [0, 1, dy]])  # type: ignore[arg-type, assignment]  # numpy stubs: float32(sequence) is an array
    return cv2.warpAffine(x, m, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def blur_radii(max_radius_px: float, step_px: float) -> np.ndarray:
    """Radii the blur term is computed at: 0, step, … up to ≥ max_radius_px, float32."""
    count = int(math.ceil(max(max_radius_px, 0.0) / step_px)) + 1
    return (np.arange(count, dtype=np.float32) * np.float32(step_px)).astype(np.float32)


def moment_blur(image: np.ndarray, radius_px: float) -> np.ndarray:
    """Gaussian blur with the second moment of a disk of ``radius_px`` (σ = r/2), (H, W)."""
    if radius_px <= 0.0:
        return image
    sigma = radius_px / 2.0
    ksize = 2 * int(math.ceil(3.0 * sigma)) + 1
    return cv2.GaussianBlur(image, (ksize, ksize), sigma, borderType=cv2.BORDER_REFLECT)


def log_light(linear: np.ndarray) -> np.ndarray:
    """log(linear + 1e-3): gain and gamma (a power law) become an offset and a scale, which
    NCC cancels."""
    return np.log(np.maximum(linear, 0) + np.float32(1e-3)).astype(np.float32)


def blur_cost_levels(
    left_linear: np.ndarray,
    defocus_linear: np.ndarray,
    radii_px: np.ndarray,
    window_px: int,
    shift_px: int,
) -> np.ndarray:
    """1 − NCC between the defocused image and the all-focus one blurred at each radius
    (blurred in linear light, compared in log light: :func:`log_light`).

    Args:
        left_linear: all-focus left, grey linear light, float32 (H, W).
        defocus_linear: the defocused left, grey linear light, float32 (H, W).
        radii_px: blur radii, px, (L,).
        window_px: NCC window side.
        shift_px: the best of the shifts |s| ≤ shift_px per axis is kept.

    Returns:
        float32 (H, W, L) in [0, 1].
    """
    eps = np.float32(1e-3)  # std product floor (log light): flat windows score ~0
    defocus_linear = log_light(defocus_linear)
    shifts = [
        (dy, dx) for dy in range(-shift_px, shift_px + 1) for dx in range(-shift_px, shift_px + 1)
    ]
    b_mean = _box(defocus_linear, window_px)
    b_std = np.sqrt(np.maximum(_box(defocus_linear * defocus_linear, window_px) - b_mean**2, 0))
    moved = [
        (_shifted(defocus_linear, dy, dx), _shifted(b_mean, dy, dx), _shifted(b_std, dy, dx))
        for dy, dx in shifts
    ]
    out = np.empty(defocus_linear.shape + (len(radii_px),), np.float32)
    for index, radius in enumerate(radii_px):
        a = log_light(moment_blur(left_linear, float(radius)))
        a_mean = _box(a, window_px)
        a_std = np.sqrt(np.maximum(_box(a * a, window_px) - a_mean**2, 0))
        best = np.full(a.shape, -1.0, np.float32)
        for b, bm, bs in moved:
            ncc = (_box(a * b, window_px) - a_mean * bm) / (a_std * bs + eps)
            np.maximum(best, ncc, out=best)
        out[:, :, index] = np.clip(1.0 - best, 0.0, 1.0)
    return out


def normalise_levels(levels: np.ndarray, floor: float) -> np.ndarray:
    """Stretch each pixel's blur cost over its radii to [0, 1]: (c − min)/(max − min + floor).

    1 − NCC between smooth signals varies by a few hundredths across radii, too little against
    the SGM penalties; ``floor`` keeps windows whose curve is flat (no evidence) flat."""
    low = levels.min(axis=-1, keepdims=True)
    span = levels.max(axis=-1, keepdims=True) - low
    return ((levels - low) / (span + np.float32(floor))).astype(np.float32)


def add_blur_cost(
    cost: np.ndarray,
    left_rgb: np.ndarray,
    defocus_rgb: np.ndarray,
    weight: np.ndarray,
    focus_disparity_px: float,
    aperture_k: float,
    config: ClassicalConfig,
) -> None:
    """Add ``weight(x) · C_blur(x, d)`` to a float32 (H, W, D) cost, in place.

    ``C_blur`` (in [0, 1]) is computed on the grid of radii, weighted there ((H, W, L), L
    radii, a few times fewer than D hypotheses) and interpolated linearly in r onto the
    hypotheses a band of rows at a time (one BLAS product per band with an (L, D) matrix):
    no (H, W, D) blur volume is held."""
    num_disp = cost.shape[-1]
    left_lin = grey(srgb_to_linear(np.clip(left_rgb, 0, 1)))
    defocus_lin = grey(srgb_to_linear(np.clip(defocus_rgb, 0, 1)))
    radius_of_d = aperture_k * np.abs(np.arange(num_disp, dtype=np.float32) - focus_disparity_px)
    radii = blur_radii(float(radius_of_d.max()), config.radius_step_px)
    levels = blur_cost_levels(left_lin, defocus_lin, radii, config.ncc_px, config.shift_px)
    if config.blur_floor > 0:
        levels = normalise_levels(levels, config.blur_floor)
    levels *= weight[..., None]
    pos = np.clip(radius_of_d / config.radius_step_px, 0, len(radii) - 1)
    interpolate = np.clip(1 - np.abs(pos[None, :] - np.arange(len(radii))[:, None]), 0, 1)
    interpolate = interpolate.astype(np.float32)
    h, w, count = levels.shape
    for y0 in range(0, h, _ROWS_PER_BAND):
        rows = slice(y0, y0 + _ROWS_PER_BAND)
        band = levels[rows].reshape(-1, count) @ interpolate
        cost[rows] += band.reshape(-1, w, num_disp)


def texture_weights(left_rgb: np.ndarray, config: ClassicalConfig) -> tuple[np.ndarray, np.ndarray]:
    """(blur_texture, stereo_texture), float32 (H, W) in [0, 1]: local contrast of the left
    view in any direction, and along the baseline (x-gradients), over the NCC window."""
    g = grey(left_rgb)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    ex = _box(gx * gx, config.ncc_px)
    ey = _box(gy * gy, config.ncc_px)
    c2 = np.float32(config.texture_contrast**2)
    return (ex + ey) / (ex + ey + c2), ex / (ex + c2)


def sgbm_prior_cost(
    left_rgb: np.ndarray, right_rgb: np.ndarray, num_disp: int, tau_px: float
) -> np.ndarray:
    """SGBM prior term, float32 (H, W, D) in [0, 1] (0 where SGBM is invalid)."""
    raw = run_sgbm(to_uint8(left_rgb), to_uint8(right_rgb), sgbm_num_disparities(num_disp - 1))
    valid = raw >= 0
    hint = raw.astype(np.float32) / 16.0
    d = np.arange(num_disp, dtype=np.float32)
    cost = np.minimum(np.abs(d[None, None, :] - hint[:, :, None]), tau_px) / tau_px
    cost[~valid] = 0.0
    return cost.astype(np.float32)


# ----------------------------------------------------------------------------- aggregation


def _edge_p2(grey255: np.ndarray, dy: int, dx: int, config: ClassicalConfig) -> np.ndarray:
    """P2 at each pixel for the step from (y − dy, x − dx), float32 (H, W)."""
    step = np.abs(grey255 - _shifted(grey255, dy, dx))
    return np.maximum(config.p2 / (1.0 + step / config.edge_px), config.p1).astype(np.float32)


def aggregate(cost: np.ndarray, left_rgb: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """SGM aggregation of a float32 (H, W, D) cost over 4 or 8 paths; same shape.

    Each path's recursion ``L(x, d) = C(x, d) + min(L(x − r, d), L(x − r, d ± 1) + P1,
    min L(x − r) + P2) − min L(x − r)`` starts at the image border with ``L = C``; P2 is
    lowered across intensity edges (`_edge_p2`). Compiled: `sgm_kernels.aggregate_paths`."""
    from hdfd_cli.methods.sgm_kernels import aggregate_paths

    grey255 = grey(left_rgb) * np.float32(255.0)
    dxs = (-1, 0, 1) if config.paths == 8 else (0,)
    return aggregate_paths(
        cost,
        _edge_p2(grey255, 0, 1, config),
        _edge_p2(grey255, 0, -1, config),
        np.stack([_edge_p2(grey255, 1, dx, config) for dx in dxs]),
        np.stack([_edge_p2(grey255, -1, dx, config) for dx in dxs]),
        np.asarray(dxs, np.int64),
        config.p1,
    )


# ----------------------------------------------------------------------------- selection


def left_right_consistent(
    left_px: np.ndarray, right_int: np.ndarray, tolerance_px: float = 1.0
) -> np.ndarray:
    """|d_L(x) − d_R(x − round d_L(x))| ≤ tolerance, bool (H, W)."""
    h, w = left_px.shape
    xr = np.arange(w)[None, :] - np.rint(left_px).astype(np.int64)
    inside = xr >= 0
    matched = right_int[np.arange(h)[:, None], np.clip(xr, 0, w - 1)]
    return inside & (np.abs(left_px - matched) <= tolerance_px)


# ----------------------------------------------------------------------------- entry points


def optics_known(optics: Any) -> bool:
    """(d_f, K) given and finite, K > 0 (an `Optics`, a (d_f, K) pair, or None)."""
    if optics is not None and not isinstance(optics, Optics) and np.size(optics) != 2:
        return False
    known = Optics.from_array(optics)
    return known.complete and known.k > 0  # type: ignore[operator]  # Optics.complete: neither value is None (annotations only here)


def cost_volume(
    images: dict[str, np.ndarray], num_disp: int, config: ClassicalConfig
) -> tuple[np.ndarray, bool]:
    """C(x, d) of the module doc, float32 (H, W, D), and whether the blur term is in it."""
    cost = census_cost(grey(images["left"]), grey(images["right"]), num_disp, config.census_px)
    return cost, add_image_terms(cost, images, config)


def add_image_terms(
    cost: np.ndarray, images: dict[str, np.ndarray], config: ClassicalConfig
) -> bool:
    """Add the blur term (where ``images`` has a defocused image and known optics) and the
    optional SGBM prior to a (H, W, D) stereo cost, in place; returns whether blur was added."""
    left, right = images["left"], images["right"]
    optics = images.get(OPTICS_KEY)
    used_blur = images.get("defocus") is not None and optics_known(optics)
    if used_blur:
        blur_tex, stereo_tex = texture_weights(left, config)
        lam = config.blur_weight * blur_tex * (1 + config.baseline_gain * (1 - stereo_tex))
        known = Optics.from_array(optics)
        focus_px, k = known.focus_disparity_px, known.k
        add_blur_cost(cost, left, images["defocus"], lam, focus_px, k, config)  # type: ignore[arg-type]  # Optics.complete: neither value is None (annotations only here)
    if config.sgbm_prior > 0:
        cost += np.float32(config.sgbm_prior) * sgbm_prior_cost(
            left, right, num_disp=cost.shape[-1], tau_px=config.prior_tau_px
        )
    return used_blur


def match(
    cost: np.ndarray, left_rgb: np.ndarray, config: ClassicalConfig
) -> tuple[np.ndarray, np.ndarray]:
    """SGM over a float32 (H, W, D) cost, then sub-pixel winner-take-all and the checks:
    (disparity px float32 (H, W), reliable bool (H, W): unique and left-right consistent)."""
    from hdfd_cli.methods.sgm_kernels import select

    volume = aggregate(cost, left_rgb, config)
    disparity_px, _, unique, right = select(volume, config.uniqueness)
    return disparity_px, unique & left_right_consistent(disparity_px, right)


def classical_disparity(
    images: dict[str, np.ndarray],
    max_disparity_px: float,
    config: ClassicalConfig = ClassicalConfig(),
) -> ClassicalResult:
    """Disparity of the left view and its reliability (module doc).

    Args:
        images: ``left``, ``right`` (float32 (H, W, 3) sRGB in [0, 1]); optional
            ``defocus`` (same) and ``optics`` ((d_f px, K), NaN when unknown).
        max_disparity_px: largest disparity searched, px (D = ⌊max⌋ + 2 hypotheses).
        config: parameters.

    Raises:
        InputError: left or right missing, or sizes that differ.
    """
    _check_images(images)
    num_disp = int(math.floor(max_disparity_px)) + 2
    cost, used_blur = cost_volume(images, num_disp, config)
    raw, reliable = match(cost, images["left"], config)
    del cost
    filled = fill_holes_background(raw, reliable)
    if config.median_px:
        filled = cv2.medianBlur(filled, config.median_px)
    return ClassicalResult(filled.astype(np.float32), reliable, raw, used_blur)


def _check_images(images: dict[str, np.ndarray]) -> None:
    missing = [n for n in ("left", "right") if images.get(n) is None]
    if missing:
        raise InputError(f"{NAME}: needs the left and right images; missing {', '.join(missing)}")
    shapes = {n: images[n].shape for n in ("left", "right", "defocus") if images.get(n) is not None}
    if len(set(shapes.values())) > 1:
        raise InputError(f"{NAME}: image sizes differ: {shapes}")


@dataclass
class ClassicalHybrid:
    """The training-free hybrid behind the method interface of ``hdfd_cli.methods.baselines``.

    Attributes:
        max_disparity_px: largest disparity searched, px; None = from the data
            (``hdfd evaluate``), else the models' rule (20 % of the width, at least 32 px:
            ``methods.default_max_disparity_px``).
        config: parameters (:class:`ClassicalConfig`).
        last_used_blur: whether the last prediction had optics (None before any).
        last_reliable_fraction: share of reliable pixels of the last prediction.
    """

    max_disparity_px: float | None = None
    config: ClassicalConfig = field(default_factory=ClassicalConfig)
    name: str = NAME
    inputs: tuple[str, ...] = ("defocus", "left", "right")
    uses_optics: bool = True
    range_from_data: ClassVar[bool] = True  # hdfd evaluate gives it the data's range
    last_used_blur: bool | None = field(default=None, compare=False)
    last_reliable_fraction: float = field(default=float("nan"), compare=False)

    def describe(self) -> dict[str, Any]:
        """Parameters as run, for reports; ``cues`` says whether the blur term was used."""
        cues = {
            None: "stereo + defocus (defocus only where optics are known)",
            True: "stereo + defocus (optics given)",
            False: "stereo only (no optics given: blur term left out)",
        }[self.last_used_blur]
        return {
            "kind": "baseline",
            "algorithm": "training-free hybrid: census + 1-NCC blur cost, SGM "
            f"({self.config.paths} paths), LR check, background fill, median",
            "cues": cues,
            "max_disparity_px": self.max_disparity_px,
            **asdict(self.config),
        }

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """Disparity of the left view, float32 (H, W) px (see :func:`classical_disparity`)."""
        return self.predict_with_reliability(images).disparity_px

    def predict_with_optics(
        self, batch: list[dict[str, Any]], optics: list[Optics | None]
    ) -> list[tuple[np.ndarray, Optics | None]]:
        """One disparity per triplet with its optics, and the optics used (the given ones
        when the blur term ran; ``off`` when it could not)."""
        out: list[tuple[np.ndarray, Optics | None]] = []
        for images, given in zip(batch, optics):
            given = given or Optics()
            disparity_px = self.predict({**images, OPTICS_KEY: given.as_array()})
            out.append((disparity_px, given if self.last_used_blur else Optics(source="off")))
        return out

    def predict_with_reliability(self, images: dict[str, np.ndarray]) -> ClassicalResult:
        """Disparity and per-pixel reliability (left-right consistent, unique)."""
        top = searched_range_px(self.max_disparity_px, images["left"].shape[1])
        result = classical_disparity(images, top, self.config)
        self.last_used_blur = result.used_blur
        self.last_reliable_fraction = float(result.reliable.mean())
        return result
