"""HybridNet's measurements, which have no learned weights and run in fp32 whatever autocast
region calls them (:func:`outside_autocast`): the stereo correlation volume, the SGBM
stereo hint and its volume, and the defocus blur evidence and its volume (items 2, 3 and
3b of :mod:`hdfd_cli.models.hybrid`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from hdfd_cli.color import srgb_to_linear
from hdfd_cli.models.networks import no_autocast

BLUR_LEVELS_PX: tuple[float, ...] = (
    0.0,
    1.0,
    2.0,
    3.0,
    4.0,
    5.0,
    6.0,
    7.0,
    8.0,
    9.0,
    10.0,
    12.0,
    14.0,
    16.0,
)
"""Disk radii (px of the input image) of the evidence stack; larger blur saturates."""


_EVIDENCE_WINDOW = 5  # window of the squared-difference sums, half-resolution px


_LUMA = (0.2126, 0.7152, 0.0722)


_NOISE_FLOOR = 1e-4  # texture energy floor (linear luminance squared)


def outside_autocast(func):
    """Run a measurement (no learned weights) in fp32 whatever autocast region calls it."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with no_autocast("cpu"), no_autocast("cuda"):
            return func(*args, **kwargs)

    return wrapper


def correlation_volume(
    left: torch.Tensor, right: torch.Tensor, hypotheses: int, groups: int
) -> torch.Tensor:
    """Group-wise correlation: (B, C, h, w) ×2 -> (B, G, D, h, w); hypothesis i shifts i px.

    Columns whose match ``x − i`` lies outside the right image get 0.
    """
    b, c, h, w = left.shape
    volume = left.new_zeros(b, groups, hypotheses, h, w)
    lg = left.view(b, groups, c // groups, h, w)
    rg = right.view(b, groups, c // groups, h, w)
    for i in range(min(hypotheses, w)):
        volume[:, :, i, :, i:] = (lg[..., i:] * rg[..., : w - i]).mean(dim=2)
    return volume


@dataclass
class StereoHint:
    """OpenCV SGBM's disparity of the working-scale left view.

    Attributes:
        disparity_px: (B, 1, h, w) in working px (0 where invalid).
        valid: (B, 1, h, w) 1 where SGBM found a unique, left-right consistent match.
    """

    disparity_px: torch.Tensor
    valid: torch.Tensor


@outside_autocast
@torch.no_grad()
def stereo_hint(left: torch.Tensor, right: torch.Tensor, max_disparity_px: float) -> StereoHint:
    """SGBM (the baseline's parameters, `hdfd_cli.sgbm`, no hole filling) on each item of a batch.

    Args:
        left, right: (B, 3, h, w) sRGB [0, 1] at the working scale.
        max_disparity_px: largest disparity searched, px of these images.
    """
    import numpy as np

    from hdfd_cli.sgbm import run_sgbm, sgbm_num_disparities, to_uint8

    num_disparities = sgbm_num_disparities(max_disparity_px)
    raws = []
    for lv, rv in zip(left.detach().float().cpu(), right.detach().float().cpu()):
        pair = (to_uint8(view.permute(1, 2, 0).numpy()) for view in (lv, rv))
        left_u8, right_u8 = (np.ascontiguousarray(x) for x in pair)
        raws.append(run_sgbm(left_u8, right_u8, num_disparities))
    raw = torch.from_numpy(np.stack(raws)[:, None].astype(np.float32)).to(left.device)
    valid = (raw >= 0).to(torch.float32)
    return StereoHint(raw.clamp(min=0.0) / 16.0 * valid, valid)


@outside_autocast
def hint_volume(hint: StereoHint, hypotheses: int) -> torch.Tensor:
    """SGBM's votes per hypothesis at 1/4 resolution: (B, 1, D, h/4, w/4) in [0, 1].

    Hypothesis i (4·i working px) gets each valid pixel's tent weight
    ``max(0, 1 − |d/4 − i|)``, averaged over the 4×4 block (h, w multiples of 4).
    """
    steps = torch.arange(hypotheses, dtype=torch.float32, device=hint.valid.device)
    tent = (1.0 - (hint.disparity_px / 4.0 - steps.view(1, -1, 1, 1)).abs()).clamp(min=0.0)
    return F.avg_pool2d(tent * hint.valid, 4)[:, None]


def linear_luminance(srgb: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) sRGB [0, 1] -> (B, 1, H, W) linear luminance."""
    lin = srgb_to_linear(srgb.float())
    weights = lin.new_tensor(_LUMA).view(1, 3, 1, 1)
    return (lin * weights).sum(dim=1, keepdim=True)


def disk_kernel(radius_px: float, oversample: int = 8) -> torch.Tensor:
    """Normalised uniform disk of a radius (px), pixel coverage by oversampling: (k, k)."""
    half = int(math.ceil(radius_px))
    size = 2 * half + 1
    if radius_px < 0.5:
        kernel = torch.zeros(size, size)
        kernel[half, half] = 1.0
        return kernel
    steps = (torch.arange(size * oversample, dtype=torch.float64) + 0.5) / oversample - half - 0.5
    yy, xx = torch.meshgrid(steps, steps, indexing="ij")
    inside = (yy**2 + xx**2 <= radius_px**2).double()
    kernel = inside.view(size, oversample, size, oversample).mean(dim=(1, 3))
    return (kernel / kernel.sum()).float()


def _box(x: torch.Tensor, size: int) -> torch.Tensor:
    """Windowed mean over size×size (replicate borders), shape kept."""
    pad = size // 2
    return F.avg_pool2d(F.pad(x, (pad, pad, pad, pad), mode="replicate"), size, stride=1)


@dataclass
class BlurEvidence:
    """Per-radius fit of the defocused image at half input resolution.

    Attributes:
        log_error: (B, L, h2, w2) log of the normalised windowed squared error per radius
            ``BLUR_LEVELS_PX[l]`` minus its minimum over radii (0 at the best radius).
        texture: (B, 1, h2, w2) log texture energy of the all-focus left (reliability).
    """

    log_error: torch.Tensor
    texture: torch.Tensor


@outside_autocast
@torch.no_grad()
def blur_evidence(left: torch.Tensor, defocus: torch.Tensor) -> BlurEvidence:
    """How well each disk radius explains the defocused image, per pixel.

    Args:
        left, defocus: (B, 3, H, W) sRGB [0, 1] (all-focus left and defocused left).
    """
    lum_left = F.avg_pool2d(linear_luminance(left), 2, ceil_mode=True)
    lum_defocus = F.avg_pool2d(linear_luminance(defocus), 2, ceil_mode=True)
    energy = _box((lum_left - _box(lum_left, _EVIDENCE_WINDOW)) ** 2, _EVIDENCE_WINDOW) + _box(
        (lum_defocus - _box(lum_defocus, _EVIDENCE_WINDOW)) ** 2, _EVIDENCE_WINDOW
    )
    errors = []
    for radius_px in BLUR_LEVELS_PX:
        kernel = disk_kernel(radius_px / 2.0).to(lum_left)
        pad = kernel.shape[-1] // 2
        blurred = F.conv2d(
            F.pad(lum_left, (pad, pad, pad, pad), mode="replicate"), kernel[None, None]
        )
        errors.append(_box((blurred - lum_defocus) ** 2, _EVIDENCE_WINDOW))
    error = torch.log(torch.cat(errors, dim=1) / (energy + _NOISE_FLOOR) + 1e-3)
    log_error = error - error.amin(dim=1, keepdim=True)
    return BlurEvidence(log_error, torch.log(energy + _NOISE_FLOOR))


def level_positions(radius_px: torch.Tensor) -> torch.Tensor:
    """Fractional index into `BLUR_LEVELS_PX` of radii (any shape), clamped to the stack."""
    levels = radius_px.new_tensor(BLUR_LEVELS_PX)
    r = radius_px.clamp(0.0, float(levels[-1]))
    upper = torch.searchsorted(levels, r.contiguous()).clamp(1, len(levels) - 1)
    lo, hi = levels[upper - 1], levels[upper]
    return (upper - 1).to(r.dtype) + (r - lo) / (hi - lo)


@outside_autocast
def evidence_volume(
    evidence: BlurEvidence,
    disparities_px: torch.Tensor,
    optics: torch.Tensor,
    size_hw: tuple[int, int],
) -> torch.Tensor:
    """The evidence at each hypothesis's predicted radius: (B, 3, D, h, w).

    Args:
        evidence: from `blur_evidence`.
        disparities_px: (D,) hypotheses in input px.
        optics: (B, 2) (d_f px, K); rows with NaN give zeros (no evidence).
        size_hw: the volume's (h, w).

    Returns:
        channels: evidence (log error ratio), predicted radius / 16 px, availability mask,
        texture (always present: says where the evidence can be trusted).
    """
    b = optics.shape[0]
    log_error = F.interpolate(evidence.log_error, size=size_hw, mode="area")
    known = torch.isfinite(optics).all(dim=1)
    safe = torch.where(known[:, None], optics, torch.zeros_like(optics))
    radius_px = safe[:, 1:2] * (disparities_px[None, :] - safe[:, 0:1]).abs()  # (B, D)
    position = level_positions(radius_px)
    lower = position.floor().long().clamp(max=len(BLUR_LEVELS_PX) - 2)
    frac = (position - lower.to(position.dtype))[..., None, None]
    pick = lambda idx: torch.gather(  # noqa: E731
        log_error, 1, idx[..., None, None].expand(-1, -1, *size_hw)
    )
    values = pick(lower) * (1 - frac) + pick(lower + 1) * frac  # (B, D, h, w)
    mask = known.to(values.dtype).view(b, 1, 1, 1).expand_as(values)
    radius = (radius_px / BLUR_LEVELS_PX[-1]).clamp(max=2.0)[..., None, None].expand_as(values)
    texture = F.interpolate((evidence.texture + 6.0) / 3.0, size=size_hw, mode="area")
    return torch.stack([values * mask, radius * mask, mask, texture.expand_as(values)], dim=1)
