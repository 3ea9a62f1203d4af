"""The stereo guard: a learned model's output is never worse than SGBM without a reason.

A network trained on rendered scenes learns the renderer; on a real photograph it can be far
off even where OpenCV's SGBM, which it runs inside itself, is right (issue 20: Motorcycle,
SGBM 1.3 px MAE, HybridNet 3.8–14.5 px). The guard decides per pixel between SGBM and the
network on quantities that mean the same on every kind of image, not on what the training
textures looked like:

1. **Registration and exposure of the defocused image** (`align_defocus`, applied before the
   network runs). A global sub-pixel shift (phase correlation: a symmetric blur does not move
   its peak) and a gain/gamma mismatch in linear light (a log-log fit of heavily low-passed
   images, which blur does not change) are measured and undone, so the blur evidence compares
   like with like.
2. **Candidates.** SGBM at full resolution (the `baselines` parameters; its left-right check
   and uniqueness mark the pixels it is sure of), its background-filled map, and the network.
3. **Stereo evidence** per candidate: ``1 − ZNCC`` of the left image and the right image
   warped by the candidate (7×7 windows): gain, offset and texture statistics cancel.
4. **Blur evidence** per candidate, with the optics: the windowed squared difference of the
   local-mean-removed defocused image and all-focus left blurred at the candidate's radius
   ``K·|d − d_f|``, over the local texture energy (half resolution, 11×11 windows; a contrast
   measure, offset-free), relative to the best radius. Used only when the stated optics
   explain the blur: on pixels where SGBM and the network agree (else where SGBM is
   confident), the predicted blur must fit better than no blur at all on 60 % of those it
   predicts blurred by 2 px or more (`blur_agreement`). A triplet that fails this gets a
   warning; its blur is ignored, and the network runs without optics.
5. **Trust, per image** (`_network_trusted`). The network is the default when, on the pixels
   where SGBM is confident (valid and textured along the baseline), its matches are about as
   good as SGBM's, or its disparities explain the blur clearly better, or SGBM is confident
   almost nowhere. Otherwise SGBM is the default.
6. **Choice, per pixel.** ``cost = stereo + λ·blur``. With a trusted network, SGBM keeps only
   the confident pixels it matches clearly better (by `SGBM_MARGIN`); otherwise the network
   wins only the pixels whose evidence is meaningful (texture) and prefers it clearly (by
   `NETWORK_MARGIN`) over SGBM with its bonus for a valid match. A 5×5 majority vote removes
   isolated picks. (The margin for an untrusted network was chosen on Motorcycle, the
   validation photographs: its picks there were more often wrong than right; MAE over the
   three focus settings 1.380 px without the margin, 1.329 with it, SGBM 1.319.)

No weights: the same rule holds on any camera. A model with the guard is at least SGBM's
quality where SGBM is reliable, and takes the network where the evidence says SGBM is wrong
(stripes parallel to the baseline, repetitive texture) or has no match (occlusions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdfd_cli.optics import Optics

STEREO_WINDOW_PX = 7
BLUR_WINDOW_PX = 11  # at half resolution
BLUR_WEIGHT = 3.0  # λ: blur cost (error / texture energy) against stereo (1 − ZNCC)
SGBM_BONUS = 0.05  # cost bonus of a valid (left-right consistent, unique) SGBM match
TRUST_STEREO_MAX = 0.05  # median (net − SGBM) ZNCC cost on confident pixels: network trusted
TRUST_BLUR_MAX = -0.05  # mean (net − SGBM) blur cost on confident pixels: network trusted
SGBM_MARGIN = 0.25  # with a trusted network, SGBM must beat it by this much to keep a pixel
NETWORK_MARGIN = 0.25  # with an untrusted one, the network must beat SGBM by this much
AGREEMENT_MIN = 0.6  # share of checked pixels whose stated blur must beat "no blur"
MIN_CHECKED_PIXELS = 200
MAX_SHIFT_PX = 3.0
TEXTURE_MIN = 2e-4  # windowed mean squared gradient (encoded units²) that carries evidence
_LUMA = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class DefocusAlignment:
    """What `align_defocus` measured and undid.

    Attributes:
        shift_px: (dx, dy) of the defocused image against the left, px (0 when unmeasured).
        gain, gamma: defocused ≈ gain · left^gamma in linear light (1, 1 when unmeasured).
    """

    shift_px: tuple[float, float] = (0.0, 0.0)
    gain: float = 1.0
    gamma: float = 1.0

    def as_dict(self) -> dict:
        """JSON-ready."""
        return {
            "shift_px": [round(v, 3) for v in self.shift_px],
            "gain": round(self.gain, 4),
            "gamma": round(self.gamma, 4),
        }


@dataclass(frozen=True)
class GuardResult:
    """The guarded disparity and how it was chosen.

    Attributes:
        disparity_px: float32 (H, W).
        network_share: fraction of pixels taken from the network.
        sgbm_valid_share: fraction of pixels where SGBM found a valid match.
        blur_agreement: share of checked pixels whose stated blur beats no blur (NaN: no
            optics or too few pixels to check).
        blur_used: the blur evidence took part in the choice.
        network_trusted: the network was the default on this image (`_network_trusted`).
    """

    disparity_px: np.ndarray
    network_share: float
    sgbm_valid_share: float
    blur_agreement: float
    blur_used: bool
    network_trusted: bool = False

    def as_dict(self) -> dict:
        """JSON-ready summary (no maps)."""
        agreement = None if math.isnan(self.blur_agreement) else round(self.blur_agreement, 4)
        return {
            "mode": "pick",
            "network_share": round(self.network_share, 4),
            "sgbm_valid_share": round(self.sgbm_valid_share, 4),
            "blur_agreement": agreement,
            "blur_used": self.blur_used,
            "network_trusted": self.network_trusted,
        }


# ------------------------------------------------------------------ defocus alignment


def luma(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> (H, W) float32 weighted sum of the channels (encoding kept)."""
    return (np.asarray(rgb, np.float32) @ np.float32(_LUMA)).astype(np.float32)  # type: ignore[operator, arg-type]  # numpy stubs: float32(sequence) is an array


def measure_shift_px(left: np.ndarray, defocus: np.ndarray) -> tuple[float, float] | None:
    """Global (dx, dy) of ``defocus`` against ``left`` by phase correlation, px; None when
    the peak is weak or beyond `MAX_SHIFT_PX` (nothing to trust)."""
    import cv2

    a, b = (luma(x).astype(np.float64) for x in (left, defocus))
    window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), response = cv2.phaseCorrelate(a, b, window)
    if response < 0.05 or max(abs(dx), abs(dy)) > MAX_SHIFT_PX:
        return None
    return _refine_shift(a, b, (float(dx), float(dy)))


def _refine_shift(
    a: np.ndarray, b: np.ndarray, shift: tuple[float, float], steps: int = 3
) -> tuple[float, float]:
    """Gauss-Newton refinement of a translation between two gray images, low-passed so
    their different blur hardly matters and normalised so their exposure does not."""
    import cv2

    def prepare(x):
        x = cv2.GaussianBlur(x.astype(np.float32), (0, 0), 2.0)
        return (x - x.mean()) / (x.std() + 1e-6)

    a, b = prepare(a), prepare(b)
    gy, gx = np.gradient(a)
    margin = int(MAX_SHIFT_PX) + 4
    inner = (slice(margin, -margin), slice(margin, -margin))
    gx, gy = gx[inner].ravel(), gy[inner].ravel()
    normal = np.array([[gx @ gx, gx @ gy], [gx @ gy, gy @ gy]])
    if np.linalg.cond(normal) > 1e6:
        return shift
    dx, dy = shift
    for _ in range(steps):
        matrix: np.ndarray = np.float32([[1.0, 0.0, dx], [0.0, 1.0, dy]])  # type: ignore[arg-type, assignment]  # numpy stubs: float32(sequence) is an array
        moved = cv2.warpAffine(
            b,
            matrix,
            b.shape[::-1],
            borderMode=cv2.BORDER_REFLECT,
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        )
        residual = (moved - a)[inner].ravel()
        step = np.linalg.solve(normal, -np.array([gx @ residual, gy @ residual]))
        dx, dy = dx + step[0], dy + step[1]
        if max(abs(dx), abs(dy)) > MAX_SHIFT_PX:
            return shift
    return float(dx), float(dy)


def measure_exposure(left: np.ndarray, defocus: np.ndarray) -> tuple[float, float] | None:
    """(gain, gamma) with defocused ≈ gain · left^gamma in linear light, from images
    low-passed far beyond any blur radius; None when too few unsaturated pixels."""
    import cv2

    from hdfd_cli.color import srgb_to_linear

    a, b = (
        cv2.GaussianBlur(luma(srgb_to_linear(np.clip(x, 0, 1))), (0, 0), 12)
        for x in (left, defocus)
    )
    usable = (a > 0.02) & (a < 0.9) & (b > 0.02) & (b < 0.95)
    if int(usable.sum()) < 1000:
        return None
    log_a, log_b = np.log(a[usable]), np.log(b[usable])
    design = np.stack([np.ones_like(log_a), log_a], axis=1)
    (log_gain, gamma), *_ = np.linalg.lstsq(design, log_b, rcond=None)
    if not (0.5 < gamma < 2.0 and -1.0 < log_gain < 1.0):
        return None
    return float(math.exp(log_gain)), float(gamma)


def align_defocus(left: np.ndarray, defocus: np.ndarray) -> tuple[np.ndarray, DefocusAlignment]:
    """The defocused image registered and exposed like the left one.

    Args:
        left, defocus: float32 (H, W, 3) sRGB-encoded [0, 1].

    Returns:
        (aligned defocused image, float32 (H, W, 3) in [0, 1]; what was measured). A shift
        below 0.1 px and an exposure within 2 % / 0.02 are left alone.
    """
    import cv2

    from hdfd_cli.color import linear_to_srgb, srgb_to_linear

    out: np.ndarray = np.asarray(defocus, np.float32)
    shift = measure_shift_px(left, out) or (0.0, 0.0)
    if max(abs(shift[0]), abs(shift[1])) >= 0.1:
        matrix: np.ndarray = np.float32([[1.0, 0.0, -shift[0]], [0.0, 1.0, -shift[1]]])  # type: ignore[arg-type, assignment]  # numpy stubs: float32(sequence) is an array
        out = cv2.warpAffine(
            np.ascontiguousarray(out),
            matrix,
            out.shape[1::-1],
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
    else:
        shift = (0.0, 0.0)
    exposure = measure_exposure(left, out) or (1.0, 1.0)
    gain, gamma = exposure
    if abs(gain - 1.0) >= 0.02 or abs(gamma - 1.0) >= 0.02:
        linear = np.maximum(srgb_to_linear(np.clip(out, 0, 1)), 0.0)
        out = linear_to_srgb(np.clip((linear / gain) ** (1.0 / gamma), 0.0, 1.0))
    else:
        gain, gamma = 1.0, 1.0
    return np.clip(out, 0.0, 1.0).astype(np.float32), DefocusAlignment(shift, gain, gamma)


# ---------------------------------------------------------------------- the evidence
# numpy + OpenCV throughout: box and disk filters there are 10-300x faster than torch's
# pooling and single-channel convolutions on a CPU (measured at 741×500 on the EPYC).


def _box(x: np.ndarray, size: int) -> np.ndarray:
    """Windowed mean over size×size, replicated borders: (H, W) float32 -> same."""
    import cv2

    return cv2.boxFilter(x, -1, (size, size), borderType=cv2.BORDER_REPLICATE)


def majority_5x5(mask: np.ndarray) -> np.ndarray:
    """bool (H, W): where more than half of the 5×5 window around a pixel is set (isolated
    picks removed, small holes closed)."""
    return _box(mask.astype(np.float32), 5) > 0.5


def _half(x: np.ndarray) -> np.ndarray:
    """2×2 block mean (odd sizes: the last row/column is its own block): (H, W) -> (⌈H/2⌉,
    ⌈W/2⌉) float32."""
    h, w = x.shape
    padded = np.pad(x, ((0, h % 2), (0, w % 2)), mode="edge")
    return padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2).mean(axis=(1, 3))


def _ncc_cost(a: np.ndarray, b: np.ndarray, window: int) -> np.ndarray:
    """1 − normalised cross-correlation over windows: (H, W) ×2 -> (H, W) float32."""
    mean_a, mean_b = _box(a, window), _box(b, window)
    var_a = np.maximum(_box(a * a, window) - mean_a**2, 0.0)
    var_b = np.maximum(_box(b * b, window) - mean_b**2, 0.0)
    cov = _box(a * b, window) - mean_a * mean_b
    return (1.0 - cov / np.sqrt(var_a * var_b + 1e-6)).astype(np.float32)


def _warp_right(right: np.ndarray, disparity_px: np.ndarray) -> np.ndarray:
    """The right view sampled at x − d (bilinear, replicated borders): (H, W) -> (H, W)."""
    import cv2

    h, w = disparity_px.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] - disparity_px).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    return cv2.remap(right, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def stereo_costs(left: np.ndarray, right: np.ndarray, candidates: list[np.ndarray]) -> np.ndarray:
    """(N, H, W) float32: 1 − ZNCC of left against right warped by each candidate (px).

    (Taking the best over the candidate ± 0.5 / 1 px was measured on the validation sets and
    changed nothing that mattered: Motorcycle +1 %, repetitive −1 %.)"""
    a, b = luma(left), luma(right)
    return np.stack(
        [
            _ncc_cost(a, _warp_right(b, np.nan_to_num(np.asarray(c, np.float32))), STEREO_WINDOW_PX)
            for c in candidates
        ]
    )


@dataclass
class BlurCosts:
    """Per-radius blur fit at half resolution: ``cost`` (L, h, w) float32, the normalised
    error minus its minimum over radii (0 at the best radius), and ``levels_px`` (L,) the
    radii in input px."""

    cost: np.ndarray
    levels_px: np.ndarray


def blur_costs(left: np.ndarray, defocus: np.ndarray) -> BlurCosts:
    """How well each disk radius explains the defocused image, per pixel (half resolution).

    The windowed squared difference of the *local-mean-removed* images (an offset cancels;
    the gain was undone by `align_defocus`), divided by the local texture energy of both: a
    contrast measure, so the blur of a narrow-band texture, which only lowers its contrast,
    still counts (a correlation coefficient would not see it).
    """
    import cv2

    from hdfd_cli.models.hybrid import BLUR_LEVELS_PX, disk_kernel

    def detail(x):
        return x - _box(x, BLUR_WINDOW_PX)

    a, b = _half(luma(left)), _half(luma(defocus))
    b_detail = detail(b)
    energy = _box(detail(a) ** 2, BLUR_WINDOW_PX) + _box(b_detail**2, BLUR_WINDOW_PX) + 1e-5
    costs = []
    for radius_px in BLUR_LEVELS_PX:
        kernel = disk_kernel(radius_px / 2.0).numpy()
        blurred = cv2.filter2D(a, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        costs.append(_box((detail(blurred) - b_detail) ** 2, BLUR_WINDOW_PX) / energy)
    cost = np.stack(costs).astype(np.float32)
    return BlurCosts(cost - cost.min(axis=0, keepdims=True), np.float32(BLUR_LEVELS_PX))  # type: ignore[arg-type]  # numpy stubs: float32(sequence) is an array


def _radius_px(disparity_px: np.ndarray, optics: np.ndarray) -> np.ndarray:
    return float(optics[1]) * np.abs(disparity_px - float(optics[0]))


def blur_cost_at(blur: BlurCosts, disparity_px: np.ndarray, optics: np.ndarray) -> np.ndarray:
    """(h, w) float32: the blur cost at each pixel's predicted radius K·|d − d_f| (linear in
    the radius between levels, clamped to the stack), for a full-resolution disparity map."""
    levels = blur.levels_px
    radius = np.clip(_radius_px(_half(np.nan_to_num(disparity_px)), optics), 0.0, levels[-1])
    upper = np.clip(np.searchsorted(levels, radius), 1, len(levels) - 1)
    lo, hi = levels[upper - 1], levels[upper]
    frac = ((radius - lo) / (hi - lo)).astype(np.float32)
    low = np.take_along_axis(blur.cost, (upper - 1)[None], axis=0)[0]
    high = np.take_along_axis(blur.cost, upper[None], axis=0)[0]
    return low * (1 - frac) + high * frac


def blur_agreement(
    blur: BlurCosts, disparity_px: np.ndarray, checked: np.ndarray, optics: np.ndarray
) -> float:
    """Share of ``checked`` pixels predicted to be blurred by >= 2 px whose predicted blur
    fits the defocused image better than no blur; NaN with too few such pixels."""
    mask = _half(checked.astype(np.float32)) > 0.99
    mask &= _radius_px(_half(np.nan_to_num(disparity_px)), optics) >= 2.0
    if int(mask.sum()) < MIN_CHECKED_PIXELS:
        return float("nan")
    predicted = blur_cost_at(blur, disparity_px, optics)
    return float((predicted[mask] < blur.cost[0][mask] - 0.01).mean())


# ------------------------------------------------------------------------- the guard


def texture_energy(left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Windowed mean squared gradient of the left image, (along x, any direction): (H, W)
    float32 each, encoded units² (stereo needs x-gradients; blur any)."""
    gray = luma(left)
    gx = np.zeros_like(gray)
    gy = np.zeros_like(gray)
    gx[:, 1:-1] = 0.5 * (gray[:, 2:] - gray[:, :-2])
    gy[1:-1, :] = 0.5 * (gray[2:, :] - gray[:-2, :])
    along_x = _box(gx * gx, STEREO_WINDOW_PX)
    return along_x, along_x + _box(gy * gy, STEREO_WINDOW_PX)


def sgbm_range_px(network_px: np.ndarray, range_px: float) -> float:
    """SGBM's search range: the scene's range as the network sees it (its 99th percentile
    plus 20 % and 8 px), within the requested one. A range wider than the scene only adds
    false matches (on a 320×160 procedural triplet: 5.5 px MAE at 40 px, 9.9 px at 64)."""
    scene_px = float(np.quantile(network_px, 0.99)) * 1.2 + 8.0
    return float(min(range_px, max(16.0, scene_px)))


def sgbm_candidates(left: np.ndarray, right: np.ndarray, range_px: float):
    """(raw disparity px, 0 where invalid; the background-filled map; the valid mask) at
    full resolution, each (H, W)."""
    from hdfd_cli.sgbm import fill_holes_background, run_sgbm, sgbm_num_disparities, to_uint8

    raw = run_sgbm(to_uint8(left), to_uint8(right), sgbm_num_disparities(range_px))
    valid = raw >= 0
    disparity_px = np.where(valid, raw.astype(np.float32) / 16.0, 0.0).astype(np.float32)
    return disparity_px, fill_holes_background(disparity_px, valid), valid


@dataclass
class Evidence:
    """What both guard modes measure before they combine (`measure_evidence`).

    Attributes:
        range_px: the range SGBM searched: the network's own within the requested one
            (`sgbm_range_px`).
        sgbm_px: float32 (H, W): SGBM's valid matches, background-filled elsewhere.
        valid: bool (H, W): SGBM's left-right consistent, unique matches.
        along_x, any_direction: float32 (H, W), `texture_energy` of the left view.
        confident: bool (H, W): valid and textured along the baseline.
        blur: the per-radius blur costs (None without complete optics or a defocused image).
        optics: float32 (d_f px, K) when complete, else None.
        agreement: `stated_blur_agreement` (NaN: not checked or too few pixels).
        blur_used: the stated optics explain the blur (or nothing contradicts them).
    """

    range_px: float
    sgbm_px: np.ndarray
    valid: np.ndarray
    along_x: np.ndarray
    any_direction: np.ndarray
    confident: np.ndarray
    blur: BlurCosts | None
    optics: np.ndarray | None
    agreement: float
    blur_used: bool

    def stated_blur(self) -> tuple[BlurCosts, np.ndarray] | None:
        """(blur costs, optics) when the stated optics explain the blur, else None."""
        if self.blur_used and self.blur is not None and self.optics is not None:
            return self.blur, self.optics
        return None


def measure_evidence(
    images: dict[str, np.ndarray],
    optics: np.ndarray | None,
    network_px: np.ndarray,
    range_px: float,
) -> Evidence:
    """SGBM over the network's own range (`sgbm_range_px`), the texture, and whether the
    stated optics explain the blur (`stated_blur_agreement` ≥ `AGREEMENT_MIN`).

    Args:
        images: ``left``, ``right`` and optionally ``defocus``, float32 (H, W, 3) sRGB.
        optics: (d_f px, K) or None / NaN when unknown.
        network_px: float32 (H, W), finite.
        range_px: the requested range, px.
    """
    range_px = sgbm_range_px(network_px, range_px)
    raw, filled, valid = sgbm_candidates(images["left"], images["right"], range_px)
    sgbm_px = np.where(valid, raw, filled).astype(np.float32)
    along_x, any_direction = texture_energy(images["left"])
    confident = valid & (along_x > TEXTURE_MIN)
    blur, stated, agreement, blur_used = None, None, float("nan"), False
    if Optics.from_array(optics).complete and "defocus" in images:
        stated = np.asarray(optics, np.float32)
        blur = blur_costs(images["left"], images["defocus"])
        agreement = stated_blur_agreement(blur, sgbm_px, network_px, confident, stated)
        blur_used = math.isnan(agreement) or agreement >= AGREEMENT_MIN
    return Evidence(
        range_px,
        sgbm_px,
        valid,
        along_x,
        any_direction,
        confident,
        blur,
        stated,
        agreement,
        blur_used,
    )


def guard_disparity(
    images: dict[str, np.ndarray],
    optics: np.ndarray | None,
    network_px: np.ndarray,
    range_px: float,
) -> GuardResult:
    """SGBM where it is reliable, the network where the evidence prefers it.

    The network can win a pixel only where some evidence is meaningful there: texture along
    the baseline (stereo) or, with optics that fit the blur, texture in any direction (blur).
    Elsewhere SGBM (background-filled) stays: with nothing to decide on, the guard does not
    gamble.

    Args:
        images: ``left``, ``right``, ``defocus`` float32 (H, W, 3) sRGB [0, 1] (the
            defocused image already aligned, see `align_defocus`).
        optics: (d_f px, K) or None / NaN when unknown (then stereo evidence only).
        network_px: float32 (H, W) the network's disparity.
        range_px: the search range, px (SGBM's width is the next multiple of 16).

    Returns:
        `GuardResult`.
    """
    network_px = np.nan_to_num(np.asarray(network_px, np.float32))
    found = measure_evidence(images, optics, network_px, range_px)
    sgbm_px, valid, confident = found.sgbm_px, found.valid, found.confident
    informative = found.along_x > TEXTURE_MIN
    cost = stereo_costs(images["left"], images["right"], [sgbm_px, network_px])
    blur_per = None
    if (stated := found.stated_blur()) is not None:
        blur, optics_used = stated
        blur_per = blur_per_candidate(blur, [sgbm_px, network_px], optics_used, sgbm_px.shape)
        cost = cost + BLUR_WEIGHT * blur_per
        informative = informative | (found.any_direction > TEXTURE_MIN)
    agreement, blur_used = found.agreement, found.blur_used
    trusted = _network_trusted(cost, blur_per, confident)
    if trusted:  # the network by default; SGBM only where it clearly matches better
        keep = confident & (cost[0] + SGBM_MARGIN < cost[1])
        pick = _box((~keep).astype(np.float32), 5) > 0.5
    else:  # SGBM by default; the network only where the evidence prefers it
        cost[0] -= SGBM_BONUS * valid.astype(np.float32)
        better = (cost[1] + NETWORK_MARGIN < cost[0]) & informative
        pick = majority_5x5(better)
    out = np.where(pick, network_px, sgbm_px).astype(np.float32)
    return GuardResult(out, float(pick.mean()), float(valid.mean()), agreement, blur_used, trusted)


def _network_trusted(
    stereo_cost: np.ndarray, blur_cost: np.ndarray | None, confident: np.ndarray
) -> bool:
    """Whether this image's network output is trusted over SGBM by default: on the pixels
    where SGBM is confident, the network's matches are about as good as SGBM's (median ZNCC
    cost difference <= `TRUST_STEREO_MAX`), or its disparities explain the blur clearly
    better (mean blur cost difference <= `TRUST_BLUR_MAX`). Both are measurements on this
    image, so a network that learned the renderer and not the camera loses its say here.
    Where SGBM is confident almost nowhere (no texture along the baseline: stripes parallel
    to it), it has nothing to offer and the network is the default too."""
    if int(confident.sum()) < max(MIN_CHECKED_PIXELS, 0.05 * confident.size):
        return True
    stereo = stereo_cost[1][confident] - stereo_cost[0][confident]
    if float(np.median(stereo)) <= TRUST_STEREO_MAX:
        return True
    if blur_cost is None:
        return False
    return float((blur_cost[1][confident] - blur_cost[0][confident]).mean()) <= TRUST_BLUR_MAX


def stated_blur_agreement(
    blur: BlurCosts,
    sgbm_px: np.ndarray,
    network_px: np.ndarray,
    confident: np.ndarray,
    optics: np.ndarray,
) -> float:
    """`blur_agreement` where SGBM and the network agree within 1 px; too few such pixels:
    where SGBM is confident (valid and textured along the baseline); NaN when neither."""
    agreement = blur_agreement(
        blur, sgbm_px, confident & (np.abs(sgbm_px - network_px) < 1.0), optics
    )
    if math.isnan(agreement):
        agreement = blur_agreement(blur, sgbm_px, confident, optics)
    return agreement


def blur_per_candidate(
    blur: BlurCosts, candidates: list[np.ndarray], optics: np.ndarray, size_hw: tuple[int, int]
):
    """(N, H, W) float32: each candidate's blur cost, brought to full resolution."""
    import cv2

    h, w = size_hw
    return np.stack(
        [
            cv2.resize(blur_cost_at(blur, c, optics), (w, h), interpolation=cv2.INTER_LINEAR)
            for c in candidates
        ]
    )
