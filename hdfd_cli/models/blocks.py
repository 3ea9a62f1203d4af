"""Building blocks of the hourglass networks: conv+BN+PReLU, the residual module, He init.

Readings of the paper (Chen et al., ICCP 2018, Sec. 3-4) made here:

* "batch normalization after each convolution layer, PReLU": every feature convolution is
  conv (no bias) -> BatchNorm -> PReLU (per-channel slope, initial 0.25). Convolutions whose
  output is a disparity map or that map one branch into another (prediction heads, their
  remapping, the fusion interconnections) keep a bias and have no BN/PReLU, since they are
  linear read-outs rather than feature layers.
* "Each residual module contains three convolution layers": the bottleneck of Newell et al.
  (1x1 to f/2, 3x3 at f/2, 1x1 to f), each followed by BN; PReLU after the first two; the skip
  is the identity when the widths match, else a 1x1 conv + BN; the sum is not activated
  (closest to Newell's pre-activation module, whose output is an un-activated sum).
* "the technique from [He et al. 2015] to initialise the weights": Kaiming-normal with the
  PReLU slope a = 0.25 (MXNet's MSRAPrelu), fan-in computed per output pixel (for a
  transposed convolution: C_in * k * k / stride^2). BN starts at weight 1, bias 0.
"""

from __future__ import annotations

import math

import torch
from torch import nn

PRELU_INIT = 0.25


def he_init_(module: nn.Module) -> None:
    """Initialise one conv / transposed-conv / linear layer in place (He et al. 2015, PReLU).

    Args:
        module: any module; layers other than Conv2d, ConvTranspose2d, Linear are left alone.
    """
    weight = getattr(module, "weight", None)
    if isinstance(weight, torch.Tensor) and weight.is_meta:
        return  # shape-only copies (MAC counting) need no values
    if isinstance(module, nn.ConvTranspose2d):
        c_in = module.in_channels // module.groups
        k_h, k_w = module.kernel_size
        s_h, s_w = module.stride
        fan_in = c_in * k_h * k_w / (s_h * s_w)
    elif isinstance(module, nn.Conv2d):
        fan_in = module.in_channels // module.groups * module.kernel_size[0] * module.kernel_size[1]
    elif isinstance(module, nn.Linear):
        fan_in = module.in_features
    else:
        return
    gain = math.sqrt(2.0 / (1.0 + PRELU_INIT**2))
    nn.init.normal_(module.weight, 0.0, gain / math.sqrt(fan_in))
    if module.bias is not None:
        nn.init.zeros_(module.bias)


class ConvBNAct(nn.Sequential):
    """Conv2d (no bias) -> BatchNorm2d -> optional PReLU; 'same' padding, optional stride.

    Shapes: (B, c_in, H, W) -> (B, c_out, ceil(H / stride), ceil(W / stride)) for odd kernels.
    """

    def __init__(
        self, c_in: int, c_out: int, kernel: int, stride: int = 1, act: bool = True
    ) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(c_out),
        ]
        if act:
            layers.append(nn.PReLU(c_out, init=PRELU_INIT))
        super().__init__(*layers)


class DeconvBNAct(nn.Sequential):
    """ConvTranspose2d 4x4 stride 2 (padding 1, no bias) -> BatchNorm2d -> PReLU.

    Shapes: (B, c_in, h, w) -> (B, c_out, 2h, 2w).
    """

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.PReLU(c_out, init=PRELU_INIT),
        )


class Residual(nn.Module):
    """Bottleneck residual module: 1x1 -> 3x3 -> 1x1 (each + BN, PReLU after the first two).

    Shapes: (B, c_in, H, W) -> (B, c_out, H, W); the inner width is max(c_out // 2, 1).
    """

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        mid = max(c_out // 2, 1)
        self.body = nn.Sequential(
            ConvBNAct(c_in, mid, 1),
            ConvBNAct(mid, mid, 3),
            ConvBNAct(mid, c_out, 1, act=False),
        )
        self.skip: nn.Module = (
            nn.Identity() if c_in == c_out else ConvBNAct(c_in, c_out, 1, act=False)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Sum of the bottleneck and the skip path (no activation after the sum)."""
        return self.body(x) + self.skip(x)


def conv1x1(c_in: int, c_out: int) -> nn.Conv2d:
    """A 1x1 convolution with bias (read-out / remap / interconnection layer)."""
    return nn.Conv2d(c_in, c_out, 1, bias=True)
