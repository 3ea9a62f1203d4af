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

Modules: :mod:`~hdfd_cli.models.hybrid_volumes` (the measurements: items 2, 3, 3b),
:mod:`~hdfd_cli.models.hybrid_fit` (item 6) and :mod:`~hdfd_cli.models.hybrid_layers` (the
learned stages); this module holds the config and the network and re-exports their names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F

from hdfd_cli.errors import InputError
from hdfd_cli.models.hybrid_fit import best_radius, fit_optics
from hdfd_cli.models.hybrid_layers import (
    REFINE_SCALE_PX,
    Aggregation,
    Conv3dAct,
    ConvAct,
    FeatureExtractor,
    GatedRefinement,
    Refinement,
    ResBlock,
)
from hdfd_cli.models.hybrid_volumes import (
    BLUR_LEVELS_PX,
    BlurEvidence,
    StereoHint,
    blur_evidence,
    correlation_volume,
    disk_kernel,
    evidence_volume,
    hint_volume,
    level_positions,
    linear_luminance,
    stereo_hint,
)
from hdfd_cli.models.networks import ZooNetwork

__all__ = [
    "BLUR_LEVELS_PX",
    "READOUT_NAMES",
    "STRIDE",
    "Aggregation",
    "BlurEvidence",
    "Conv3dAct",
    "ConvAct",
    "FeatureExtractor",
    "GatedRefinement",
    "HybridConfig",
    "HybridNetwork",
    "HybridOutput",
    "Refinement",
    "ResBlock",
    "StereoHint",
    "best_radius",
    "blur_evidence",
    "correlation_volume",
    "disk_kernel",
    "evidence_volume",
    "fit_optics",
    "hint_volume",
    "level_positions",
    "linear_luminance",
    "stereo_hint",
]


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


class HybridOutput(NamedTuple):
    """What `HybridNetwork.forward` returns.

    Attributes:
        disparities: (B, 1, H, W) disparity maps in input px: coarse, middle, final.
        estimated_optics: (B, 2) (d_f px, K) where a row's optics were missing and estimated
            (a given value is kept, NaN rows: not estimated), or None when nothing was.
    """

    disparities: list[torch.Tensor]
    estimated_optics: torch.Tensor | None = None


class HybridNetwork(ZooNetwork):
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
    and each learned stage casts its own input (`in_dtype_of`)."""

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
            hint = StereoHint(F.pad(found.disparity_px, pad), F.pad(found.valid, pad))
            self.hint = hint
            # independent of the optics: built once, used by every volume run
            self.hint_votes = hint_volume(hint, net.config.hypotheses).to(self.correlation)
            self.hint_half = self._hint_half(hint)
            self.hint_full = self._hint_full(hint, 1.0 / self.scale)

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
        guide = torch.cat([self.left.float(), hint_px / REFINE_SCALE_PX, valid, discrepancy], dim=1)
        return [coarse, middle, net.refine_full(middle, guide, hint_px, valid)]

    def _hint_half(self, hint: StereoHint) -> list[torch.Tensor]:
        """The hint at 1/2 working resolution: [disparity (half-res px) / 32, valid]."""
        votes = F.avg_pool2d(hint.disparity_px * hint.valid, 2)
        valid = F.avg_pool2d(hint.valid, 2)
        disparity = votes / valid.clamp(min=1e-6) / 2.0
        return [(disparity / REFINE_SCALE_PX).to(self.half), valid.to(self.half)]

    def _hint_full(self, hint: StereoHint, ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The hint at the input's resolution: (disparity in input px, valid in {0, 1})."""
        work_h, work_w = self.work_hw
        disparity = hint.disparity_px[..., :work_h, :work_w]
        valid = hint.valid[..., :work_h, :work_w]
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
