"""The network as a prior of a semi-global matching (``--guard-mode sgm``, issue 20).

The stereo guard (`guard.guard_disparity`, ``--guard-mode pick``) chooses per pixel between
two finished maps, SGBM's and the network's. Where both are wrong it can only pick the less
wrong, and its per-image trust test decides most of the result (issue 20's notes). This
mode lets the measurements decide instead, with the network as a soft prior:

1. **One cost volume** over integer disparities ``d = 0 … D − 1`` (D from the network's own
   range, `guard.sgbm_range_px`): the training-free hybrid's census + blur cost
   (`classical.census_cost`, `classical.add_image_terms`; the blur term only when the stated
   optics explain the blur, the guard's blur-agreement check, `guard.stated_blur_agreement`)
   plus the prior ``β(x) · min(|d − d_net(x)|, τ) / τ``. Where the image is textured the
   data terms differ by far more than β between hypotheses and decide; where they cannot
   (no texture along the baseline, periodic texture) the prior does. β(x) grows from β to
   11 β where the census cost is flat over the hypotheses (`prior_weight`): there the blur
   term and the SGM's smoothness would otherwise carry values along stripes parallel to
   the baseline.
2. **SGM** along 8 paths, winner-take-all with sub-pixel refinement, uniqueness and a
   left-right check (all from `classical`). Pixels that fail the checks (occlusions,
   mostly) get the **background rule** (the smaller of the nearest reliable disparities
   left and right): on Motorcycle, real photographs, the network's values there were worse
   (5.8 px against 8.7 px MAE on those pixels) because it learned occlusions from rendered
   scenes. A 5×5 median follows.
3. **Conflicts**: where the result and the network differ by more than `CONFLICT_PX`, the
   network wins the pixel if its stereo + blur evidence (`guard.stereo_costs`, the blur
   cost at its radius) is better by `CONFLICT_MARGIN`, by a 5×5 majority.
Chosen on the validation caches only (Motorcycle at three focus settings, procedural
960×540 / 480×270, stripes and repetitive validation seeds; `bench/world_validation.py`
for the report): β 0.1, τ 8 px (β 0.05 was better on Motorcycle, 1.13 px, and worse on
every procedural set; β 0.2 the reverse), conflicts at 3 px, margin 0.1 (2–3 px and
0–0.25 changed the means by < 5 %). The flat-census gain 10 with a span of 0.3 (gains 2–60,
spans 0.15–0.6 tried) left Motorcycle at 1.161 px and lowered every other validation set
(stripes 6.83 → 6.41, procedural 480×270 2.02 → 1.98, 1920×1080 4.48 → 4.41 px); gains ≥ 20
or a span of 0.6 cost Motorcycle up to 1.5 %. A weight grown where the baseline has no
x-texture instead (gradient-based) had cost Motorcycle 15 %.

Costs: the volume is (H, W, D) float32 twice (cost and aggregate): ~0.5 GiB at 960×540 with
D = 112, ~3.5 GiB at 1920×1080 with D = 212. Time at 960×540 on one EPYC core (the volume
passes compiled, `sgm_kernels`): 1.35 s, 9× SGBM's 0.15 s (`bench/sgm_speed.py`: the cost
volume 0.42 s, of it the blur term 0.3 s; the SGM 0.25 s; the evidence 0.2 s, SGBM in it;
the selection 0.11 s); on two cores 0.86 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hdfd_cli.methods.guard import (
    BLUR_WEIGHT,
    BlurCosts,
    blur_per_candidate,
    majority_5x5,
    measure_evidence,
    sgbm_range_px,
    stereo_costs,
)

PRIOR_WEIGHT = 0.1  # β, against census (0..1) + blur costs per pixel and hypothesis
PRIOR_TAU_PX = 8.0  # τ: the prior's truncation
FLAT_GAIN = 10.0  # β grows to β·(1 + FLAT_GAIN) where the census cost is flat over d ...
FLAT_SPAN = 0.3  # ... i.e. where its range over the hypotheses is 0 (none from FLAT_SPAN up)
CONFLICT_PX = 3.0  # result and network this far apart: the evidence decides the pixel
CONFLICT_MARGIN = 0.1  # the network's evidence must be better by this to win a conflict


@dataclass(frozen=True)
class PriorSGMResult:
    """The disparity of ``--guard-mode sgm`` and how it was reached.

    Attributes:
        disparity_px: float32 (H, W).
        reliable_share: fraction of pixels that passed the uniqueness and left-right checks.
        network_share: fraction of pixels whose conflict the network won.
        sgbm_valid_share: fraction of pixels where SGBM (used for the checks) was valid.
        blur_agreement: share of checked pixels whose stated blur beats no blur (NaN: no
            optics or too few pixels).
        blur_used: the blur term was in the volume.
    """

    disparity_px: np.ndarray
    reliable_share: float
    network_share: float
    sgbm_valid_share: float
    blur_agreement: float
    blur_used: bool

    def as_dict(self) -> dict:
        """JSON-ready summary (no maps), the keys of `guard.GuardResult.as_dict` and more."""

        def rounded(value: float) -> float | None:
            return None if math.isnan(value) else round(value, 4)

        return {
            "mode": "sgm",
            "network_share": round(self.network_share, 4),
            "sgbm_valid_share": round(self.sgbm_valid_share, 4),
            "reliable_share": round(self.reliable_share, 4),
            "blur_agreement": rounded(self.blur_agreement),
            "blur_used": self.blur_used,
            "network_trusted": False,
        }


def add_prior(
    cost: np.ndarray,
    network_px: np.ndarray,
    weight: float | np.ndarray = PRIOR_WEIGHT,
    tau_px: float = PRIOR_TAU_PX,
) -> None:
    """Add ``weight · min(|d − network_px|, tau) / tau`` to a float32 (H, W, D) cost over
    d = 0 … D − 1, in place (no second volume in memory); ``weight`` a number or float32
    (H, W) per pixel (compiled: `sgm_kernels.add_truncated_prior`)."""
    from hdfd_cli.methods.sgm_kernels import add_truncated_prior

    scale = np.asarray(weight, np.float32) / np.float32(tau_px)
    add_truncated_prior(cost, network_px, np.broadcast_to(scale, cost.shape[:2]), tau_px)


def prior_weight(census: np.ndarray) -> np.ndarray:
    """β per pixel, float32 (H, W), from the census cost (H, W, D): ``PRIOR_WEIGHT ·
    (1 + FLAT_GAIN · flat)``, ``flat = 1 − min(range_d census / FLAT_SPAN, 1)``. Where the
    census cannot tell the hypotheses apart (no texture along the baseline: stripes parallel
    to it, flat walls) the network's prior weighs up to 11× more against the blur term
    and the SGM's smoothness, which otherwise carry values along the stripes."""
    from hdfd_cli.methods.sgm_kernels import value_range

    span = value_range(census)
    flat = 1.0 - np.minimum(span / np.float32(FLAT_SPAN), 1.0)
    return (PRIOR_WEIGHT * (1.0 + FLAT_GAIN * flat)).astype(np.float32)


def volume_gib(size_hw: tuple[int, int], network_px: np.ndarray, range_px: float) -> float:
    """Memory of `prior_sgm_disparity`'s volumes for an image, GiB, an upper bound: 9 bytes
    per pixel and hypothesis, for the cost and its aggregate (float32) and the census
    (uint8); D from the network's own range (`guard.sgbm_range_px`)."""
    h, w = size_hw
    num_disp = int(math.floor(sgbm_range_px(np.nan_to_num(network_px), range_px))) + 2
    return h * w * num_disp * (4 + 4 + 1) / 2**30


def prior_sgm_disparity(
    images: dict[str, np.ndarray],
    optics: np.ndarray | None,
    network_px: np.ndarray,
    range_px: float,
) -> PriorSGMResult:
    """The semi-global matching with the network as its prior (module doc).

    Args:
        images: ``left``, ``right`` and optionally ``defocus``, float32 (H, W, 3) sRGB in
            [0, 1] (the defocused image aligned, `guard.align_defocus`).
        optics: (d_f px, K) or None / NaN when unknown (then stereo only).
        network_px: float32 (H, W), the network's disparity, px.
        range_px: the requested search range, px (the volume spans the network's own
            range within it, `guard.sgbm_range_px`).

    Returns:
        `PriorSGMResult`.
    """
    from hdfd_cli.methods.classical import (
        ClassicalConfig,
        add_image_terms,
        census_cost,
        grey,
        match,
    )
    from hdfd_cli.optics import OPTICS_KEY
    from hdfd_cli.sgbm import fill_holes_background

    network_px = np.nan_to_num(np.asarray(network_px, np.float32))
    found = measure_evidence(images, optics, network_px, range_px)
    stated = found.stated_blur()
    config = ClassicalConfig()
    volume_optics = stated[1] if stated is not None else np.full(2, np.nan, np.float32)
    num_disp = int(math.floor(found.range_px)) + 2
    cost = census_cost(grey(images["left"]), grey(images["right"]), num_disp, config.census_px)
    weight = prior_weight(cost)
    add_image_terms(cost, {**images, OPTICS_KEY: volume_optics}, config)
    add_prior(cost, network_px, weight)
    matched, reliable = match(cost, images["left"], config)
    del cost
    out = _median(fill_holes_background(matched, reliable))
    out, picked = _resolve_conflicts(images, out, network_px, stated)
    return PriorSGMResult(
        out,
        float(reliable.mean()),
        float(picked.mean()),
        float(found.valid.mean()),
        found.agreement,
        found.blur_used,
    )


def _median(disparity_px: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.medianBlur(np.ascontiguousarray(disparity_px, np.float32), 5)


def _resolve_conflicts(
    images: dict[str, np.ndarray],
    matched_px: np.ndarray,
    network_px: np.ndarray,
    stated: tuple[BlurCosts, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Where the matched map and the network differ by more than `CONFLICT_PX`, the one
    whose stereo (+ blur, with ``stated`` = `guard.Evidence.stated_blur`) evidence is better
    by `CONFLICT_MARGIN` (the network must win clearly; 5×5 majority). Returns (disparity
    px, the pixels the network won)."""
    candidates = [matched_px, network_px]
    cost = stereo_costs(images["left"], images["right"], candidates)
    if stated is not None:
        blur, optics = stated
        cost = cost + BLUR_WEIGHT * blur_per_candidate(blur, candidates, optics, matched_px.shape)
    better = (np.abs(matched_px - network_px) > CONFLICT_PX) & (cost[1] + CONFLICT_MARGIN < cost[0])
    picked = majority_5x5(better)
    return np.where(picked, network_px, matched_px).astype(np.float32), picked
