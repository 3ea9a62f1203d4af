"""HybridNet: a stereo cost volume and a defocus evidence volume, fused, with optics as input.

The paper's networks (`networks.py`) regress disparity from stacked features. They learn what
the training disparities look like, not how to measure them, and with the paper's random,
unstated optics the blur only says ``K·|d − d_f|`` with scale and zero unknown, so they learn
to ignore it. HybridNet measures both cues explicitly over one set of disparity hypotheses:

1. **Working scale.** The network matches ``work_max_disparity_px`` (96 px) of disparity:
   an input is resized by ``s = 96 / max_disparity_px`` (its requested range), at most
   ``max_upscale`` (disparities scale by ``s``; ``K`` does not). A large range is matched on
   a shrunk image, so the cost of a run is bounded whatever the image size; a small one on
   an enlarged image, so its hypotheses are finer than 4 input px. The refinement (5) runs
   at the input's full resolution, so the output keeps every pixel.
2. **Stereo cost volume** (GwcNet-style group-wise correlation, cheap on a CPU): a shared
   feature extractor to 1/4 of the working resolution, then for every hypothesis
   ``d_i = 4·i`` working px (``i = 0 … D−1``, ``D = 96/4 + 1``) the per-group mean of
   ``f_left(x) · f_right(x − i)``.
3. **Defocus evidence volume** (no learned weights). The all-focus left (linear luminance,
   half input resolution) is blurred with uniform disks of radii ``BLUR_LEVELS_PX`` (0 … 16
   px of the input); each level's windowed squared difference to the defocused image,
   normalised by the local texture energy, is how well that radius explains the blur. With
   the optics ``(d_f, K)`` each hypothesis ``d_i`` predicts the radius ``K·|d_i − d_f|``, and
   the evidence is interpolated there: one value per hypothesis and pixel, aligned with the
   stereo volume. A mask channel says whether optics (and so the evidence) are present; in
   training the evidence is withheld from 25 % of the samples, so one network serves
   triplets with and without optics.
3b. **Stereo hint** (``stereo_hint``, no learned weights). OpenCV's SGBM (the `baselines`
   parameters, at the working scale) is a strong, precise matcher wherever a scene is
   textured across the baseline, and wrong in a way the volumes can see elsewhere (stripes
   parallel to it, repetition, occlusions). Its disparities enter three times: as one
   volume channel (each valid pixel's tent vote ``max(0, 1 − |d/4 − i|)`` for hypothesis
   ``i``, averaged over the 4×4 block), as guide channels of both refinements, and through
   a gate at full resolution, ``out = r + σ(g)·valid·(hint − r)``, whose logit ``g`` the
   last refinement computes from the image, its own estimate and their discrepancy. The
   gate keeps SGBM's sub-pixel precision where it is right, which the 4-px hypothesis grid
   and the small refinements did not reach on their own (the first shipped hybrid had
   57 % of pixels > 3 px off at 960×540, SGBM 20 %). Training starts this layout from one
   trained without it (`checkpoint.warm_start`: the hint's new weights start at zero).
4. **Aggregation and soft-argmin.** A small 3D hourglass over (hypothesis, y, x) mixes the
   two volumes (its weights are shared across hypotheses, so nothing ties the output to the
   training range); ``softmax`` over hypotheses and the expected disparity give sub-pixel
   output (GC-Net's soft-argmin).
5. **Refinement.** Two residual stages guided by the left image: at 1/2 of the working
   resolution (dilated convolutions over the extractor's features) and at the full input
   resolution (edges). Padding only: inputs of any size are replicate-padded to a multiple
   of the network stride (32 working px) and cropped back.
6. **Unknown optics.** With no optics (NaN), the network first runs without evidence; where
   the images are textured, the best-fitting blur radius per pixel is then fit against that
   stereo disparity with ``r = K·|d − d_f|`` (`fit_optics`: a grid search over
   (d_f, K) of a truncated-L1 residual with depth-balanced weights), and the network runs
   again with the estimate.

Inputs: ``defocus``, ``left``, ``right`` (B, 3, H, W) sRGB in [0, 1]; and as arguments of
``forward``: ``optics`` (B, 2) = (d_f px, K px/px) with NaN rows for unknown optics, the
hypothesis range ``search_range_px``, ``estimate_optics`` and ``use_stereo_hint``. Output: a
`HybridOutput`, the list of (B, 1, H, W) disparity maps in input px (coarse, middle, final)
and the optics estimated for the rows that had none.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from hdfd_cli.color import srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.models.networks import fp32_readout, no_autocast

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
_REFINE_SCALE_PX = 32.0  # disparity feature scale of the refinement inputs
_FIT_TRUNCATION_PX = 2.0  # radius residual beyond which a pixel counts as an outlier
_FIT_PIXELS = 4000  # reliable pixels used by the optics fit (evenly subsampled)


@dataclass(frozen=True)
class HybridConfig:
    """Widths and settings of HybridNet.

    Attributes:
        features: extractor width at 1/4 working resolution (1/2: half of it).
        groups: correlation groups (stereo volume channels).
        volume_channels: 3D aggregation width at the volume's full resolution.
        refine_channels: width of the half-resolution refinement.
        full_channels: width of the full-resolution refinement.
        work_max_disparity_px: largest disparity matched at the working scale.
        evidence_dropout: fraction of training samples whose evidence is withheld.
        max_upscale: largest working scale s: a requested range below
            ``work_max_disparity_px`` is matched on images enlarged up to this factor
            (finer hypotheses in input px); 1: never enlarge.
        stereo_hint: also match with OpenCV SGBM at the working scale: its disparities vote
            in the volume (one channel) and guide both refinements, and a learned gate at
            full resolution decides per pixel how far to trust them (False: the layout of
            the first shipped hybrid, kept so its checkpoints load).
    """

    features: int = 32
    groups: int = 8
    volume_channels: int = 8
    refine_channels: int = 16
    full_channels: int = 8
    work_max_disparity_px: float = 96.0
    evidence_dropout: float = 0.25
    max_upscale: float = 1.0
    stereo_hint: bool = False

    def __post_init__(self) -> None:
        if self.features % self.groups or min(self.features, self.groups) < 1:
            raise InputError(
                f"hybrid config: features ({self.features}) must be a positive "
                f"multiple of groups ({self.groups})"
            )
        if min(self.volume_channels, self.refine_channels, self.full_channels) < 1:
            raise InputError("hybrid config: channel widths must be >= 1")
        if not 8.0 <= self.work_max_disparity_px <= 1024.0:
            raise InputError("hybrid config: work_max_disparity_px must be in 8…1024")
        if not 0.0 <= self.evidence_dropout < 1.0:
            raise InputError("hybrid config: evidence_dropout must be in [0, 1)")
        if not 1.0 <= self.max_upscale <= 4.0:
            raise InputError("hybrid config: max_upscale must be in 1…4")

    @property
    def hypotheses(self) -> int:
        """Disparity hypotheses of the volume (4 working px apart, from 0)."""
        return int(math.ceil(self.work_max_disparity_px / 4.0)) + 1


STRIDE = 32  # working-resolution pad multiple: 1/4 volume, two 3D stride-2 levels

READOUT_NAMES: tuple[str, ...] = ("score", "residual", "gate")
"""Module names of the read-out convs: kept in fp32 in a bf16 inference copy and applied
outside autocast, so scores, residuals and the gate keep fp32 precision (bf16 steps are
0.25 px at 32-64 px of disparity)."""


def _outside_autocast(func):
    """Run a measurement (no learned weights) in fp32 whatever autocast region calls it."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with no_autocast("cpu"), no_autocast("cuda"):
            return func(*args, **kwargs)

    return wrapper


def _in_dtype_of(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`x` in the dtype of the module's first weight (bf16 copy or fp32), else unchanged.

    Under autocast the weights stay fp32 and autocast casts per op, so nothing is changed.
    """
    if torch.is_autocast_enabled(x.device.type):
        return x
    weight = next(module.parameters())
    return x if x.dtype == weight.dtype else x.to(weight.dtype)


# ------------------------------------------------------------------------------ layers


def _act() -> nn.Module:
    return nn.LeakyReLU(0.1, inplace=True)


class ConvAct(nn.Sequential):
    """Conv2d (bias) -> LeakyReLU; 'same' padding for odd kernels (dilation aware)."""

    def __init__(
        self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1, dilation: int = 1
    ) -> None:
        pad = dilation * (kernel // 2)
        super().__init__(nn.Conv2d(c_in, c_out, kernel, stride, pad, dilation), _act())


class ResBlock(nn.Module):
    """Two 3×3 convs with a skip: (B, C, H, W) -> (B, C, H, W)."""

    def __init__(self, channels: int, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = ConvAct(channels, channels, 3, dilation=dilation)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.act = _act()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.conv2(self.conv1(x)))


class Conv3dAct(nn.Sequential):
    """Conv3d 3×3×3 (bias) -> LeakyReLU over (B, C, D, H, W)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__(nn.Conv3d(c_in, c_out, 3, stride, 1), _act())


class FeatureExtractor(nn.Module):
    """Shared matching features: (B, 3, H, W) -> 1/2-res (B, F/2) and 1/4-res (B, F) maps."""

    def __init__(self, features: int) -> None:
        super().__init__()
        half = features // 2
        self.stem = nn.Sequential(ConvAct(3, half, 5, stride=2), ResBlock(half))
        self.down = nn.Sequential(
            ConvAct(half, features, 3, stride=2), ResBlock(features), ResBlock(features)
        )
        self.match = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        half = self.stem(_in_dtype_of(self, image))
        return half, self.match(self.down(half))


class Aggregation(nn.Module):
    """3D hourglass over the fused volume: (B, C_in, D, h, w) -> (B, D, h, w) scores.

    Only two 3×3×3 convs run at the volume's full resolution (entry and score); the context
    comes from two stride-2 levels. channels_last_3d throughout (oneDNN's fast path on CPU).
    """

    def __init__(self, c_in: int, channels: int) -> None:
        super().__init__()
        c = channels
        self.enter = Conv3dAct(c_in, c)
        self.down1 = nn.Sequential(Conv3dAct(c, 2 * c, stride=2), Conv3dAct(2 * c, 2 * c))
        self.down2 = nn.Sequential(Conv3dAct(2 * c, 2 * c, stride=2), Conv3dAct(2 * c, 2 * c))
        self.up2 = Conv3dAct(2 * c, 2 * c)
        self.up1 = nn.Conv3d(2 * c, c, 1)
        self.score = nn.Conv3d(c, 1, 3, padding=1)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        volume = _in_dtype_of(self.enter, volume)
        x0 = self.enter(volume.contiguous(memory_format=torch.channels_last_3d))
        x1 = self.down1(x0)
        x2 = self.down2(x1)
        x1 = x1 + self.up2(F.interpolate(x2, size=x1.shape[-3:], mode="trilinear"))
        x0 = F.leaky_relu(
            x0 + self.up1(F.interpolate(x1, size=x0.shape[-3:], mode="trilinear")), 0.1
        )
        return fp32_readout(self.score, x0)[:, 0]


class Refinement(nn.Module):
    """Residual disparity from (disparity, guide) maps: (B, 1+C, H, W) -> (B, 1, H, W) px."""

    def __init__(self, c_guide: int, channels: int, dilations: tuple[int, ...]) -> None:
        super().__init__()
        self.enter = ConvAct(1 + c_guide, channels, 3)
        self.blocks = nn.Sequential(*(ResBlock(channels, d) for d in dilations))
        self.residual = nn.Conv2d(channels, 1, 3, padding=1)
        nn.init.zeros_(self.residual.weight)
        nn.init.zeros_(self.residual.bias)

    def forward(self, disparity_px: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        return self._refine(disparity_px, guide)[0]

    def _refine(
        self, disparity_px: torch.Tensor, guide: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(refined disparity px, the features it was computed from)."""
        x = torch.cat([disparity_px.float() / _REFINE_SCALE_PX, guide.float()], dim=1)
        features = self.blocks(self.enter(_in_dtype_of(self.enter, x)))
        residual = fp32_readout(self.residual, features)
        return disparity_px.float() + _REFINE_SCALE_PX * residual, features


class GatedRefinement(Refinement):
    """Refinement that may also take a hint disparity where a learned gate trusts it.

    ``out = r + σ(g)·valid·(hint − r)`` with ``r`` the refined disparity and ``g`` a 3×3 conv
    of the refinement's features (zero weights, bias −2 at initialisation: the hint is
    nearly ignored until training says otherwise).
    """

    def __init__(self, c_guide: int, channels: int, dilations: tuple[int, ...]) -> None:
        super().__init__(c_guide, channels, dilations)
        self.gate = nn.Conv2d(channels, 1, 3, padding=1)
        nn.init.zeros_(self.gate.weight)
        nn.init.constant_(self.gate.bias, -2.0)

    def forward(
        self,
        disparity_px: torch.Tensor,
        guide: torch.Tensor,
        hint_px: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        refined, features = self._refine(disparity_px, guide)
        if hint_px is None:
            return refined
        trust = torch.sigmoid(fp32_readout(self.gate, features)) * valid.float()
        return refined + trust * (hint_px - refined)


# ------------------------------------------------------------------ the two volumes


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


@_outside_autocast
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
        raws.append(run_sgbm(*(np.ascontiguousarray(x) for x in pair), num_disparities))
    raw = torch.from_numpy(np.stack(raws)[:, None].astype(np.float32)).to(left.device)
    valid = (raw >= 0).to(torch.float32)
    return StereoHint(raw.clamp(min=0.0) / 16.0 * valid, valid)


@_outside_autocast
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


@_outside_autocast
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


@_outside_autocast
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


# ----------------------------------------------------------------------- optics fit


@_outside_autocast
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


@_outside_autocast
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


# ------------------------------------------------------------------------ the network


class HybridOutput(NamedTuple):
    """What `HybridNetwork.forward` returns.

    Attributes:
        disparities: (B, 1, H, W) disparity maps in input px: coarse, middle, final.
        estimated_optics: (B, 2) (d_f px, K) where a row's optics were missing and estimated
            (a given value is kept, NaN rows: not estimated), or None when nothing was.
    """

    disparities: list[torch.Tensor]
    estimated_optics: torch.Tensor | None = None


class HybridNetwork(nn.Module):
    """Stereo + defocus evidence volumes, 3D aggregation, soft-argmin, guided refinement.

    Attributes set by the registry: ``arch``, ``preset``, ``config``, ``stride``;
    ``input_names`` are the images and ``optional_inputs`` = ("optics",), the per-sample
    values `forward` takes as arguments.
    """

    input_names = ("defocus", "left", "right")
    optional_inputs = ("optics",)
    readout_names = READOUT_NAMES
    fp32_inputs = True
    """Images stay fp32 in a bf16 copy: the blur evidence and SGBM measure them in fp32,
    and each learned stage casts its own input (`_in_dtype_of`)."""

    def __init__(self, config: HybridConfig) -> None:
        super().__init__()
        self.config = config
        self.extractor = FeatureExtractor(config.features)
        hint = 1 if config.stereo_hint else 0
        self.aggregation = Aggregation(config.groups + 4 + hint, config.volume_channels)
        half = config.features // 2
        self.refine_half = Refinement(half + 1 + 2 * hint, config.refine_channels, (1, 4))
        if config.stereo_hint:
            self.refine_full: Refinement = GatedRefinement(3 + 3, config.full_channels, (1,))
        else:
            self.refine_full = Refinement(3, config.full_channels, (1,))

    # -- helpers ---------------------------------------------------------------------

    def working_scale(self, max_disparity_px: float) -> float:
        """Resize factor s (≤ max_upscale) that brings a disparity range to the matched one."""
        return min(
            self.config.max_upscale,
            self.config.work_max_disparity_px / max(float(max_disparity_px), 1.0),
        )

    def _draw_evidence_mask(self, optics: torch.Tensor) -> torch.Tensor:
        """Training only: withhold the optics of a random fraction of the samples."""
        if not self.training or self.config.evidence_dropout <= 0:
            return optics
        drop = torch.rand(optics.shape[0]) < self.config.evidence_dropout
        return torch.where(drop.to(optics.device)[:, None], torch.nan, optics)

    # -- forward ---------------------------------------------------------------------

    def forward(
        self,
        inputs: dict[str, torch.Tensor],
        optics: torch.Tensor | None = None,
        search_range_px: float | None = None,
        estimate_optics: bool = True,
        use_stereo_hint: bool = True,
    ) -> HybridOutput:
        """Disparity maps (coarse, middle, final), each (B, 1, H, W) in input px.

        Args:
            inputs: ``defocus``, ``left``, ``right`` (B, 3, H, W) sRGB in [0, 1].
            optics: (B, 2) (d_f px, K); NaN entries (or None: all) are unknown.
            search_range_px: the hypothesis range in input px, which sets the working scale
                (None: ``config.work_max_disparity_px``, matched at scale 1).
            estimate_optics: in eval mode, fit missing optics from the triplet and run
                again with them (False: rows without optics run without evidence).
            use_stereo_hint: False runs a network built with the hint with an empty one
                (ablations only).
        """
        defocus, left, right = (inputs[name] for name in self.input_names)
        b = left.shape[0]
        if optics is None:
            optics = left.new_full((b, 2), float("nan"))
        optics = self._draw_evidence_mask(optics.float().view(b, 2))
        if search_range_px is None:
            search_range_px = self.config.work_max_disparity_px
        evidence = blur_evidence(left, defocus)
        stages = _Stages(self, left, right, float(search_range_px), use_stereo_hint)
        outputs = stages.run(evidence, optics)
        estimated = None
        missing = ~torch.isfinite(optics).all(dim=1)
        if not self.training and estimate_optics and bool(missing.any()):
            estimate = fit_optics(evidence, outputs[-1].detach(), optics.cpu()).to(optics)
            filled = torch.where(torch.isfinite(optics), optics, estimate)
            estimated = torch.where(missing[:, None], filled, torch.nan)
            if bool(torch.isfinite(filled[missing]).all(dim=1).any()):
                outputs = stages.run(evidence, filled)
        return HybridOutput(outputs, estimated)


class _Stages:
    """One forward pass's shared work (working-scale images, features) and its volume runs."""

    def __init__(
        self,
        net: HybridNetwork,
        left: torch.Tensor,
        right: torch.Tensor,
        search_range_px: float,
        use_stereo_hint: bool,
    ) -> None:
        self.net = net
        self.size_hw = tuple(left.shape[-2:])
        self.scale = net.working_scale(search_range_px)
        work_left, work_right = (self._to_working(x) for x in (left, right))
        pad_h, pad_w = -work_left.shape[-2] % STRIDE, -work_left.shape[-1] % STRIDE
        pad = (0, pad_w, 0, pad_h)
        self.left = left
        self.half, features_left = net.extractor(F.pad(work_left, pad, mode="replicate"))
        _, features_right = net.extractor(F.pad(work_right, pad, mode="replicate"))
        self.correlation = correlation_volume(
            features_left, features_right, net.config.hypotheses, net.config.groups
        )
        self.work_hw = work_left.shape[-2:]
        hypotheses = torch.arange(net.config.hypotheses, dtype=torch.float32, device=left.device)
        self.disparities_px = hypotheses * 4.0 / self.scale
        self.hint: StereoHint | None = None
        if net.config.stereo_hint:
            if use_stereo_hint:
                found = stereo_hint(work_left, work_right, net.config.work_max_disparity_px)
            else:
                empty = work_left.new_zeros(work_left.shape[0], 1, *work_left.shape[-2:])
                found = StereoHint(empty, empty)
            self.hint = StereoHint(F.pad(found.disparity_px, pad), F.pad(found.valid, pad))
            # independent of the optics: built once, used by every volume run
            self.hint_votes = hint_volume(self.hint, net.config.hypotheses).to(self.correlation)
            self.hint_half = self._hint_half()
            self.hint_full = self._hint_full(1.0 / self.scale)

    def _to_working(self, image: torch.Tensor) -> torch.Tensor:
        if self.scale == 1.0:
            return image
        h, w = (max(1, round(n * self.scale)) for n in image.shape[-2:])
        if self.scale < 1.0:
            return F.interpolate(image, size=(h, w), mode="area")
        return F.interpolate(image, size=(h, w), mode="bilinear", align_corners=False)

    def run(self, evidence: BlurEvidence, optics: torch.Tensor) -> list[torch.Tensor]:
        net = self.net
        qh, qw = self.correlation.shape[-2:]
        parts = [
            self.correlation,
            evidence_volume(evidence, self.disparities_px, optics, (qh, qw)).to(self.correlation),
        ]
        if self.hint is not None:
            parts.append(self.hint_votes)
        volume = torch.cat(parts, dim=1)
        probability = torch.softmax(net.aggregation(volume), dim=1)
        steps = torch.arange(
            probability.shape[1], device=probability.device, dtype=probability.dtype
        ).view(1, -1, 1, 1)
        coarse_work = (probability * steps).sum(dim=1, keepdim=True) * 4.0  # working px
        half_hw = self.half.shape[-2:]
        up = F.interpolate(coarse_work, size=half_hw, mode="bilinear", align_corners=False)
        confidence = F.interpolate(
            probability.amax(dim=1, keepdim=True),
            size=half_hw,
            mode="bilinear",
            align_corners=False,
        )
        guide_half = [self.half, confidence]
        if self.hint is not None:
            guide_half += self.hint_half
        middle_half = net.refine_half(up / 2.0, torch.cat(guide_half, dim=1))
        work_h, work_w = self.work_hw
        ratio = 1.0 / self.scale
        coarse = self._to_input(coarse_work[..., : (work_h + 3) // 4, : (work_w + 3) // 4], ratio)
        middle = self._to_input(
            middle_half[..., : (work_h + 1) // 2, : (work_w + 1) // 2] * 2.0, ratio
        )
        if self.hint is None:
            return [coarse, middle, net.refine_full(middle, self.left.float())]
        hint_px, valid = self.hint_full
        discrepancy = ((hint_px - middle).abs() / 4.0).clamp(max=4.0) * valid
        guide = torch.cat(
            [self.left.float(), hint_px / _REFINE_SCALE_PX, valid, discrepancy], dim=1
        )
        return [coarse, middle, net.refine_full(middle, guide, hint_px, valid)]

    def _hint_half(self) -> list[torch.Tensor]:
        """The hint at 1/2 working resolution: [disparity (half-res px) / 32, valid]."""
        votes = F.avg_pool2d(self.hint.disparity_px * self.hint.valid, 2)
        valid = F.avg_pool2d(self.hint.valid, 2)
        disparity = votes / valid.clamp(min=1e-6) / 2.0
        return [(disparity / _REFINE_SCALE_PX).to(self.half), valid.to(self.half)]

    def _hint_full(self, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The hint at the input's resolution: (disparity in input px, valid in {0, 1})."""
        work_h, work_w = self.work_hw
        disparity = self.hint.disparity_px[..., :work_h, :work_w]
        valid = self.hint.valid[..., :work_h, :work_w]
        if self.scale == 1.0:
            return disparity, valid
        up = F.interpolate(disparity, size=self.size_hw, mode="nearest") * ratio
        return up, F.interpolate(valid, size=self.size_hw, mode="nearest")

    def _to_input(self, disparity_work_px: torch.Tensor, ratio: float) -> torch.Tensor:
        """Working-scale disparity map -> (B, 1, H, W) in input px (bilinear)."""
        up = F.interpolate(
            disparity_work_px, size=self.size_hw, mode="bilinear", align_corners=False
        )
        return up * ratio
