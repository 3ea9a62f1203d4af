"""HybridNet's learned stages: the shared feature extractor, the 3D hourglass aggregation and
the two refinements (the last one gated by the stereo hint); see
:mod:`hdfd_cli.models.hybrid`. Each stage casts its input to its weights' dtype
(:func:`in_dtype_of`), so a bf16 inference copy runs without autocast.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from hdfd_cli.models.networks import fp32_readout

REFINE_SCALE_PX = 32.0  # disparity feature scale of the refinement inputs


def in_dtype_of(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`x` in the dtype of the module's first weight (bf16 copy or fp32), else unchanged.

    Under autocast the weights stay fp32 and autocast casts per op, so nothing is changed.
    """
    if torch.is_autocast_enabled(x.device.type):
        return x
    weight = next(module.parameters())
    return x if x.dtype == weight.dtype else x.to(weight.dtype)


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
        half = self.stem(in_dtype_of(self, image))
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
        volume = in_dtype_of(self.enter, volume)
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
        nn.init.zeros_(cast(torch.Tensor, self.residual.bias))  # built with a bias

    def forward(self, disparity_px: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        return self._refine(disparity_px, guide)[0]

    def _refine(
        self, disparity_px: torch.Tensor, guide: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(refined disparity px, the features it was computed from)."""
        x = torch.cat([disparity_px.float() / REFINE_SCALE_PX, guide.float()], dim=1)
        features = self.blocks(self.enter(in_dtype_of(self.enter, x)))
        residual = fp32_readout(self.residual, features)
        return disparity_px.float() + REFINE_SCALE_PX * residual, features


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
        nn.init.constant_(cast(torch.Tensor, self.gate.bias), -2.0)  # built with a bias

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
        if valid is None:
            raise ValueError("GatedRefinement: a hint needs its valid mask")
        trust = torch.sigmoid(fp32_readout(self.gate, features)) * valid.float()
        return refined + trust * (hint_px - refined)
