"""Unknown optics (item 6 of :mod:`hdfd_cli.models.hybrid`): the best-fitting blur radius per
pixel, and ``(d_f, K)`` fitted to it against a stereo disparity with ``r = K·|d − d_f|``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from hdfd_cli.models.hybrid_volumes import BLUR_LEVELS_PX, BlurEvidence, outside_autocast

_FIT_TRUNCATION_PX = 2.0  # radius residual beyond which a pixel counts as an outlier


_FIT_PIXELS = 4000  # reliable pixels used by the optics fit (evenly subsampled)


@outside_autocast
@torch.no_grad()
def best_radius(evidence: BlurEvidence) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel best-fitting blur radius and its reliability at half input resolution.

    Returns:
        radius_px (B, 1, h2, w2) in input px (parabolic sub-level fit), and a boolean mask of
        pixels that are textured, not saturated at the stack's end, and have a clear minimum.
    """
    err = evidence.log_error
    index = err.argmin(dim=1, keepdim=True)
    levels = err.new_tensor(BLUR_LEVELS_PX)
    last = len(BLUR_LEVELS_PX) - 1
    lo = torch.gather(err, 1, (index - 1).clamp(min=0))
    hi = torch.gather(err, 1, (index + 1).clamp(max=last))
    curvature = (lo + hi).clamp(min=1e-6)
    offset = ((lo - hi) / (2 * curvature)).clamp(-0.5, 0.5)
    step = torch.where(
        offset < 0,
        levels[index.clamp(min=1)] - levels[(index - 1).clamp(min=0)],
        levels[(index + 1).clamp(max=last)] - levels[index],
    )
    radius = levels[index] + offset * step
    sharp = err.mean(dim=1, keepdim=True) > 0.7
    inner = (index > 0) | (hi > 0.2)
    textured = evidence.texture > evidence.texture.flatten(1).median(dim=1).values.view(-1, 1, 1, 1)
    return radius, sharp & textured & inner & (index < last)


@outside_autocast
@torch.no_grad()
def fit_optics(
    evidence: BlurEvidence,
    disparity_px: torch.Tensor,
    known: torch.Tensor | None = None,
    candidates: int = 97,
) -> torch.Tensor:
    """Fit ``r = K·|d − d_f|`` per sample from blur radii and a stereo disparity.

    Args:
        evidence: from `blur_evidence` (half input resolution).
        disparity_px: (B, 1, H, W) stereo estimate, input px.
        known: (B, 2) optics with NaN where unknown; a known K is kept fixed in the fit.
        candidates: focus disparities tried over each sample's disparity range.

    Returns:
        (B, 2) (d_f px, K); NaN where fewer than 64 reliable pixels were found.
    """
    radius, reliable = best_radius(evidence)
    d_half = F.interpolate(disparity_px.float(), size=radius.shape[-2:], mode="area")
    out = torch.full((radius.shape[0], 2), float("nan"))
    for b in range(radius.shape[0]):
        keep = reliable[b, 0] & torch.isfinite(d_half[b, 0])
        r, d = radius[b, 0][keep], d_half[b, 0][keep]
        if r.numel() < 64:
            continue
        fixed_k = None
        if known is not None and bool(torch.isfinite(known[b, 1])):
            fixed_k = float(known[b, 1])
        out[b] = _fit_focus_and_slope(r, d, candidates, fixed_k)
    return out


def _depth_balance(disparity_px: torch.Tensor, lo: float, span: float, bins: int = 24):
    """Per-pixel weights (summing to 1) of 1/sqrt(pixels in the disparity bin), so that a
    dominant plane does not fit the two-parameter model on its own (one depth fixes
    nothing) while a few stray pixels at a rare depth do not either."""
    index = ((disparity_px - lo) / span * bins).long().clamp(0, bins - 1)
    counts = torch.bincount(index, minlength=bins).float()
    weight = counts[index].rsqrt()
    return weight / weight.sum()


def _fit_focus_and_slope(
    radius_px: torch.Tensor,
    disparity_px: torch.Tensor,
    candidates: int,
    fixed_k: float | None = None,
) -> torch.Tensor:
    """A grid search over (d_f, K) of the truncated-L1 radius residual (one scale for every
    candidate, so a flat, wrong fit cannot win by being loose), then a local least-squares
    polish of K on the inliers. A known K stays fixed."""
    if radius_px.numel() > _FIT_PIXELS:
        pick = torch.linspace(0, radius_px.numel() - 1, _FIT_PIXELS).long()
        radius_px, disparity_px = radius_px[pick], disparity_px[pick]
    lo, hi = float(torch.quantile(disparity_px, 0.01)), float(torch.quantile(disparity_px, 0.99))
    span = max(hi - lo, 1.0)  # the focus plane may lie outside the scene (e.g. at infinity)
    focus = torch.linspace(max(0.0, lo - 0.5 * span), hi + 0.5 * span, candidates)
    slopes = (
        torch.tensor([fixed_k])
        if fixed_k is not None
        else torch.logspace(math.log10(0.01), math.log10(1.5), 64)
    )
    x = (disparity_px[None, :] - focus[:, None]).abs()  # (F, N)
    residual = (radius_px[None, None, :] - slopes[None, :, None] * x[:, None, :]).abs()
    weight = _depth_balance(disparity_px, lo, span)
    cost = (residual.clamp(max=_FIT_TRUNCATION_PX) * weight).sum(dim=2)  # (F, S)
    best = int(cost.argmin())
    f_best, s_best = divmod(best, len(slopes))
    slope = float(slopes[s_best])
    if fixed_k is None:
        xb = x[f_best]
        inlier = residual[f_best, s_best] < 0.5 * _FIT_TRUNCATION_PX
        if int(inlier.sum()) > 16:
            slope = float((xb[inlier] * radius_px[inlier]).sum() / (xb[inlier] ** 2).sum())
    return torch.tensor([float(focus[f_best]), max(slope, 0.0)])
