"""HG-DfD-Net, HG-Stereo-Net and HG-Fusion-Net (with its ablations), Chen et al. ICCP 2018.

Inputs are images in [0, 1] RGB (sRGB-encoded as stored; no gamma change), shape (B, 3, H, W)
each; the model maps them to [-1, 1] itself (x * 2 - 1), so callers never normalise. Every
output is a disparity map (B, 1, H, W) in full-resolution pixels (positive, left reference).

Readings of the paper made here (each marked "Reading" where it is implemented):

* Siamese front end (shared weights over the two input images of a sub-network): 7x7 conv to
  c1 = 64, stride 2 -> 5x5 conv to c2 = 128, stride 2 -> one residual module at c2; the two
  branches are concatenated (2 * c2 = 256 channels at quarter resolution) and one residual
  module forms the hourglass input ("256 channels at quarter resolution"). Both branches run
  as one batch (so in training they share BN statistics, as shared weights suggest).
* Stacks: two hourglasses. After each, a 1x1 conv gives a quarter-resolution disparity map
  (quarter-res px); another 1x1 conv maps it back to features and is added to the hourglass
  output, which feeds the next hourglass (or the decoder after the last one). The paper says
  the remap follows "each HG", so the last hourglass has it too.
* Intermediate outputs are upsampled bilinearly x4 and multiplied by 4, so every output is in
  full-resolution pixels and the trainer can weight all MAE terms equally.
* Decoder: concat [hourglass output, quarter-res siamese features of every branch] -> 4x4
  deconv stride 2 to 256; concat [that, half-res siamese features of every branch] -> 4x4
  deconv stride 2 to 128 (full resolution); a 3x3 conv (with bias, linear) -> 1 channel.
* Fusion-Net: each sub-network keeps its own front end and hourglasses (the left all-focus
  image is encoded by both, so trained HG-DfD / HG-Stereo trunks drop in: `dfd.*`, `stereo.*`
  match `trunk.*` of the sub-networks). The two streams are concatenated after the last
  hourglass and go through one shared decoder (the No-Interconnection ablation "concatenates
  after the HG network, before the deconvolution layers", which implies that decoder).
* Interconnection pair before hourglass k: x_dfd' = x_dfd + conv1x1(x_st) and
  x_st' = x_st + conv1x1(x_dfd), both from the pre-exchange tensors. `fusion`: a pair before
  each hourglass (four 1x1 convs); `fusion-less`: only before the first; `fusion-identity`:
  the same adds without convs; `fusion-nointer`: none.
* Read-out convs (disparity heads and the final conv) run in fp32 even in a bf16 model, so
  the disparity keeps sub-pixel precision (bf16 steps are 0.5 px at 64-128 px).

Speed, not a reading: without autograd (inference) residual and skip sums are done in place,
and on the phase path of the deconvolutions (see `blocks`) each deconv writes its output
straight into the next concatenation buffer / the fp32 read-out input; the values are those
of the general path, which training, tracing and export use.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from hdfd_cli.errors import InputError
from hdfd_cli.models.blocks import (
    ConvBNAct,
    DeconvBNAct,
    Residual,
    add_,
    conv1x1,
    he_init_,
    layout_of,
)
from hdfd_cli.models.hourglass import Hourglass

Inputs = Mapping[str, torch.Tensor] | torch.Tensor


@dataclass(frozen=True)
class NetConfig:
    """Widths and depths of one network (any arch).

    Attributes:
        features: hourglass width at quarter resolution (paper: 256).
        stem_channels: siamese conv widths at 1/2 and 1/4 resolution (paper: 64, 128).
        decoder_channels: the two deconvolution widths (paper: 256, 128).
        hourglass_depth: pooling levels per hourglass (Newell: 4; stride 4 * 2**depth).
        stacks: hourglasses per sub-network (paper: 2).
    """

    features: int = 256
    stem_channels: tuple[int, int] = (64, 128)
    decoder_channels: tuple[int, int] = (256, 128)
    hourglass_depth: int = 4
    stacks: int = 2

    def __post_init__(self) -> None:
        for name in ("stem_channels", "decoder_channels"):
            value = tuple(int(v) for v in getattr(self, name))
            if len(value) != 2 or min(value) < 1:
                raise InputError(f"model config: {name} must be two positive ints, got {value}")
            object.__setattr__(self, name, value)
        if self.features < 2 or self.hourglass_depth < 1 or self.stacks < 1:
            raise InputError(
                f"model config: need features >= 2, hourglass_depth >= 1, stacks >= 1, got "
                f"{self.features}, {self.hourglass_depth}, {self.stacks}"
            )

    @property
    def stride(self) -> int:
        """Total down-sampling factor: 4 (front end) times 2 per hourglass level."""
        return 4 * 2**self.hourglass_depth


def split_inputs(inputs: Inputs, names: Sequence[str]) -> list[torch.Tensor]:
    """The images a network needs, in its order.

    Args:
        inputs: dict name -> (B, 3, H, W), or one tensor (B, 3 * len(names), H, W) stacking the
            images along channels in `names` order.
        names: image names of the network (see `INPUTS`).

    Returns:
        list of (B, 3, H, W) tensors.
    """
    if isinstance(inputs, torch.Tensor):
        if inputs.dim() != 4 or inputs.shape[1] != 3 * len(names):
            raise InputError(
                f"expected a (B, {3 * len(names)}, H, W) tensor stacking {', '.join(names)}; "
                f"got shape {tuple(inputs.shape)}"
            )
        return list(inputs.split(3, dim=1))
    missing = [n for n in names if n not in inputs]
    if missing:
        raise InputError(f"missing input image(s) {', '.join(missing)}; need {', '.join(names)}")
    images = [inputs[n] for n in names]
    shapes = {tuple(im.shape) for im in images}
    if len(shapes) != 1 or images[0].dim() != 4 or images[0].shape[1] != 3:
        raise InputError(f"input images must all be (B, 3, H, W) of one size; got {sorted(shapes)}")
    return images


def no_autocast(device_type: str) -> contextlib.AbstractContextManager:
    """A context leaving autocast for `device_type` (a no-op when autocast is not active)."""
    if device_type in ("cpu", "cuda") and torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type, enabled=False)
    return contextlib.nullcontext()


def fp32_readout(conv: nn.Conv2d | nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """Apply a read-out conv in fp32, outside any autocast region. Shape as `conv`."""
    with no_autocast(x.device.type):
        return conv(x.float())


class SiameseFrontEnd(nn.Module):
    """Two (or more) images -> hourglass input plus per-branch multi-scale features.

    Shapes: k images (B, 3, H, W) -> features (B, f, H4, W4), half-res list of k
    (B, c1, H2, W2), quarter-res list of k (B, c2, H4, W4), H2 = ceil(H/2), H4 = ceil(H2/2).
    """

    def __init__(self, config: NetConfig, n_images: int = 2) -> None:
        super().__init__()
        c1, c2 = config.stem_channels
        self.conv1 = ConvBNAct(3, c1, 7, stride=2)
        self.conv2 = ConvBNAct(c1, c2, 5, stride=2)
        self.res = Residual(c2, c2)
        self.merge = Residual(n_images * c2, config.features)

    def forward(
        self, images: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
        """Encode all images with the shared branch, then merge the quarter-res features."""
        k = len(images)
        x = torch.cat(list(images), dim=0) * 2.0 - 1.0
        half = self.conv1(x)
        quarter = self.res(self.conv2(half))
        halves = list(half.chunk(k, dim=0))
        quarters = list(quarter.chunk(k, dim=0))
        return self.merge(torch.cat(quarters, dim=1)), halves, quarters


class Stack(nn.Module):
    """One hourglass with its intermediate supervision (1x1 to disparity, 1x1 back, add).

    Shapes: (B, f, H4, W4) -> features (B, f, H4, W4), disparity (B, 1, H4, W4) in quarter-res px.
    """

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.hourglass = Hourglass(config.hourglass_depth, config.features)
        self.head = conv1x1(config.features, 1)
        self.remap = conv1x1(1, config.features)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Hourglass, read out a disparity map, add its remapped features back."""
        y = self.hourglass(x)
        disparity = fp32_readout(self.head, y)
        return add_(y, self.remap(disparity.to(y.dtype))), disparity


class Trunk(nn.Module):
    """Siamese front end plus the stacked hourglasses of one sub-network."""

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.front = SiameseFrontEnd(config)
        self.stacks = nn.ModuleList(Stack(config) for _ in range(config.stacks))


class Decoder(nn.Module):
    """Two 4x4 stride-2 deconvolutions fed with siamese skips, then a 3x3 conv to disparity.

    Shapes: x (B, c_x, H4, W4), quarters/halves lists as from the front ends ->
    (B, 1, H, W) full-resolution px (fp32).
    """

    def __init__(self, config: NetConfig, c_x: int, n_branches: int) -> None:
        super().__init__()
        c1, c2 = config.stem_channels
        d1, d2 = config.decoder_channels
        self.deconv1 = DeconvBNAct(c_x + n_branches * c2, d1)
        self.deconv2 = DeconvBNAct(d1 + n_branches * c1, d2)
        self.out = nn.Conv2d(d2, 1, 3, padding=1, bias=True)

    def forward(
        self,
        x: torch.Tensor,
        quarters: Sequence[torch.Tensor],
        halves: Sequence[torch.Tensor],
        size: tuple[int, int],
    ) -> torch.Tensor:
        """Upsample with skip concatenation; crop each deconv output to the skip size."""
        x = torch.cat([x, *quarters], dim=1)
        if self.deconv1.can_write_into(x) and self.deconv2.can_write_into(x):
            return self._forward_into_buffers(x, halves, size)
        h2, w2 = halves[0].shape[-2:]
        y = self.deconv1(x)[..., :h2, :w2]
        y = self.deconv2(torch.cat([y, *halves], dim=1))[..., : size[0], : size[1]]
        return fp32_readout(self.out, y)

    def _forward_into_buffers(
        self, x: torch.Tensor, halves: Sequence[torch.Tensor], size: tuple[int, int]
    ) -> torch.Tensor:
        """Inference with the phase path: deconv1 writes straight into the second
        concatenation buffer, deconv2 straight into the fp32 read-out input (no crop copies,
        no separate up-cast). Same values as `forward`'s general path.
        """
        d1, d2 = self.deconv1.out_channels, self.deconv2.out_channels
        h2, w2 = halves[0].shape[-2:]
        fmt = layout_of(x)
        skip_channels = sum(h.shape[1] for h in halves)
        cat = torch.empty(
            (x.shape[0], d1 + skip_channels, h2, w2),
            dtype=x.dtype,
            device=x.device,
            memory_format=fmt,
        )
        self.deconv1.forward_into(x, cat[:, :d1])
        offset = d1
        for half in halves:
            cat[:, offset : offset + half.shape[1]].copy_(half)
            offset += half.shape[1]
        y = torch.empty(
            (x.shape[0], d2, *size), dtype=torch.float32, device=x.device, memory_format=fmt
        )
        self.deconv2.forward_into(cat, y)
        return fp32_readout(self.out, y)


def upsample_disparity(disparity_q: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Quarter-res disparity (B, 1, h, w) in quarter-res px -> (B, 1, H, W) full-res px."""
    with no_autocast(disparity_q.device.type):
        up = F.interpolate(
            disparity_q.float(), scale_factor=4.0, mode="bilinear", align_corners=False
        )
    return up[..., : size[0], : size[1]] * 4.0


class ZooNetwork(nn.Module):
    """What a network of the zoo carries besides its weights, declared for type checkers.

    ``input_names`` (the images it reads) and ``config`` are set by the network itself;
    ``arch``, ``preset`` and ``stride`` (the pad multiple of `predict`) by `build_model`;
    ``precision`` on an inference copy. The class stores nothing itself: an attribute not set
    yet is absent, as on any module (``getattr(model, "arch", None)``).
    """

    input_names: tuple[str, ...]
    config: Any
    arch: str
    preset: str
    stride: int
    precision: str


class SubNetwork(ZooNetwork):
    """HG-DfD-Net or HG-Stereo-Net: forward(inputs) -> [stack outputs..., final], px."""

    def __init__(self, config: NetConfig, input_names: tuple[str, str]) -> None:
        super().__init__()
        self.config = config
        self.input_names = input_names
        self.trunk = Trunk(config)
        self.decoder = Decoder(config, config.features, n_branches=2)
        self.apply(he_init_)

    def forward(self, inputs: Inputs) -> list[torch.Tensor]:
        """Inputs: dict or stacked tensor (see `split_inputs`); list of (B, 1, H, W) maps."""
        images = split_inputs(inputs, self.input_names)
        size = (images[0].shape[-2], images[0].shape[-1])
        x, halves, quarters = self.trunk.front(images)
        outputs = []
        for stack in self.trunk.stacks:
            x, disparity_q = stack(x)
            outputs.append(upsample_disparity(disparity_q, size))
        outputs.append(self.decoder(x, quarters, halves, size))
        return outputs


FUSION_MODES = ("full", "first", "identity", "none")


class FusionNetwork(ZooNetwork):
    """HG-Fusion-Net and its ablations (see module docstring for `mode`).

    forward(inputs) -> [dfd_1, stereo_1, ..., dfd_n, stereo_n, final], each (B, 1, H, W) px.
    """

    def __init__(self, config: NetConfig, mode: str = "full") -> None:
        super().__init__()
        if mode not in FUSION_MODES:
            raise InputError(f"unknown fusion mode {mode!r}; choose from {FUSION_MODES}")
        self.config = config
        self.mode = mode
        self.input_names = ("defocus", "left", "right")
        self.dfd = Trunk(config)
        self.stereo = Trunk(config)
        n_pairs = {"full": config.stacks, "first": 1}.get(mode, 0)
        f = config.features
        self.to_dfd = nn.ModuleList(conv1x1(f, f) for _ in range(n_pairs))
        self.to_stereo = nn.ModuleList(conv1x1(f, f) for _ in range(n_pairs))
        self.decoder = Decoder(config, 2 * f, n_branches=4)
        self.apply(he_init_)

    def exchange(
        self, k: int, x_dfd: torch.Tensor, x_st: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The interconnection pair before hourglass k (identity: plain cross-addition)."""
        if self.mode == "identity":
            return x_dfd + x_st, x_st + x_dfd
        if k < len(self.to_dfd):
            return add_(self.to_dfd[k](x_st), x_dfd), add_(self.to_stereo[k](x_dfd), x_st)
        return x_dfd, x_st

    def forward(self, inputs: Inputs) -> list[torch.Tensor]:
        """Inputs: dict or stacked tensor (see `split_inputs`); list of (B, 1, H, W) maps."""
        defocus, left, right = split_inputs(inputs, self.input_names)
        size = (left.shape[-2], left.shape[-1])
        x_d, halves_d, quarters_d = self.dfd.front([defocus, left])
        x_s, halves_s, quarters_s = self.stereo.front([left, right])
        outputs = []
        for k, (stack_d, stack_s) in enumerate(zip(self.dfd.stacks, self.stereo.stacks)):
            x_d, x_s = self.exchange(k, x_d, x_s)
            x_d, disparity_d = stack_d(x_d)
            x_s, disparity_s = stack_s(x_s)
            outputs += [
                upsample_disparity(disparity_d, size),
                upsample_disparity(disparity_s, size),
            ]
        x = torch.cat([x_d, x_s], dim=1)
        final = self.decoder(x, quarters_d + quarters_s, halves_d + halves_s, size)
        return [*outputs, final]
