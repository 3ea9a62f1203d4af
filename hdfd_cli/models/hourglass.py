"""The recursive hourglass of Newell et al. (2016) as used by Chen et al. (ICCP 2018).

Reading: depth n = 4 (the released Newell model), one residual module per box, so 13 residual
modules per hourglass at one width f. Level n: upper branch = residual at the current
resolution (the "skip layer that contains a residual module"); lower branch = 2x2 max-pool
stride 2 -> residual -> hourglass(n-1) (a residual at n = 1) -> residual -> nearest-neighbour
x2 upsampling; output = upper + lower (element-wise).

Any size runs: pooling uses ceil mode and the upsampling targets the skip tensor's size, so a
side that is not a multiple of 2^n still works (at multiples of 2^n both are exactly the
paper's 2x pool / 2x nearest upsampling). `predict` pads to the full stride anyway.
In eager inference at exact 2x sizes the upsampling is a broadcast added in place (the same
values, one pass and no extra tensor).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from hdfd_cli.models.blocks import Residual, add_, eager_inference


class Hourglass(nn.Module):
    """One hourglass of depth `depth` and width `features`.

    Shapes: (B, features, H, W) -> (B, features, H, W).
    """

    def __init__(self, depth: int, features: int) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"hourglass depth must be >= 1, got {depth}")
        self.upper = Residual(features, features)
        self.down = Residual(features, features)
        self.inner: nn.Module = (
            Hourglass(depth - 1, features) if depth > 1 else Residual(features, features)
        )
        self.up = Residual(features, features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Upper (same-resolution residual) plus the pooled, processed, upsampled branch."""
        upper = self.upper(x)
        low = F.max_pool2d(x, kernel_size=2, stride=2, ceil_mode=True)
        low = self.up(self.inner(self.down(low)))
        (h, w), (h2, w2) = low.shape[-2:], upper.shape[-2:]
        if (h2, w2) == (2 * h, 2 * w) and eager_inference(upper, low):
            # inference: nearest x2 upsampling as a broadcast, added in place (same values)
            blocks = upper.unflatten(3, (w, 2)).unflatten(2, (h, 2))
            blocks.add_(low[:, :, :, None, :, None])
            return upper
        return add_(upper, F.interpolate(low, size=x.shape[-2:], mode="nearest"))
