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

Speed (same parameters and state_dict keys as plain torch layers, same fp32 values to ~1e-6):

* `PhaseDeconv4x4`: the 4x4 / stride-2 / padding-1 transposed convolution computed as ONE
  ordinary 2x2 convolution to 4 * C_out channels (the four output phases) from the same
  ConvTranspose2d weight, then a pixel interleave. Same multiply count; the forward conv is
  oneDNN's best-tuned primitive. Measured on a 2-core AVX2 EPYC (torch 2.13): bf16 14x
  faster than torch's bf16 conv_transpose2d (no fast bf16 deconv kernel there), fp32 3-9 %
  slower; so "auto" takes it for bf16/fp16 on CPU only. Not measured on AMX CPUs: compare
  with `bench/infer_speed.py --deconv auto native`. Which path runs: `set_deconv_impl` / env
  `HDFD_DECONV` (auto|native|phase).
* `FastPReLU`: torch's PReLU kernel without autograd (inference: one pass, 5x faster than the
  decomposition below on the EPYC), relu(x) - a*relu(-x) when a gradient is needed (training;
  train.py measured it 2-9x faster than torch's PReLU backward on the project's Xeon).
"""

from __future__ import annotations

import math
import os
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

PRELU_INIT = 0.25
DECONV_IMPLS = ("auto", "native", "phase")
_LOW_PRECISION = (torch.bfloat16, torch.float16)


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


class FastPReLU(nn.PReLU):
    """nn.PReLU (same parameter, same values) with the faster CPU formulation for each use.

    Without autograd (inference): torch's fused PReLU kernel (one pass over the tensor).
    With autograd (training): relu(x) - a * relu(-x), whose backward is made of simple
    element-wise kernels (faster than torch's PReLU backward on the project's AVX-512 CPU).
    Shapes: any (B, C, ...) -> same.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.weight.to(x.dtype)
        if not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)):
            return F.prelu(x, weight)
        if weight.numel() > 1:
            weight = weight.view(1, -1, *([1] * (x.dim() - 2)))
        return torch.relu(x) - weight * torch.relu(-x)


_deconv_impl = os.environ.get("HDFD_DECONV", "auto")


def set_deconv_impl(impl: str) -> str:
    """Choose how `PhaseDeconv4x4` layers compute; returns the previous choice.

    Args:
        impl: "phase" (2x2 conv to the four output phases + interleave), "native"
            (torch's conv_transpose2d), or "auto": phase for bf16/fp16 on CPU (oneDNN's bf16
            transposed convolution is the slow case), native elsewhere.

    Raises:
        ValueError: unknown impl.
    """
    global _deconv_impl
    if impl not in DECONV_IMPLS:
        raise ValueError(f"unknown deconv impl {impl!r}; choose from {DECONV_IMPLS}")
    previous, _deconv_impl = _deconv_impl, impl
    return previous


def phase_weight(weight: torch.Tensor) -> torch.Tensor:
    """A 4x4 stride-2 ConvTranspose2d weight as the weight of one 2x2 conv giving its phases.

    Output pixel (2m + a, 2n + b) of the transposed conv (padding 1) reads input rows
    m - 1 + a + dy (dy in {0, 1}) with kernel row 3 - a - 2 * dy, and the same for columns; so
    after flipping the kernel, tap k' = a + 2 * dy splits into (dy, a).

    Args:
        weight: (C_in, C_out, 4, 4).

    Returns:
        (4 * C_out, C_in, 2, 2); output channel (2a + b) * C_out + c is phase (a, b) of c.
    """
    c_in, c_out = weight.shape[:2]
    taps = weight.flip(2, 3).reshape(c_in, c_out, 2, 2, 2, 2)  # ci, co, dy, a, dx, b
    return taps.permute(3, 5, 1, 0, 2, 4).reshape(4 * c_out, c_in, 2, 2)


def layout_of(t: torch.Tensor) -> torch.memory_format:
    """channels_last when `t` (4-D) is stored that way (and not also contiguous), else
    contiguous."""
    if t.is_contiguous() or not t.is_contiguous(memory_format=torch.channels_last):
        return torch.contiguous_format
    return torch.channels_last


def interleave_phases(phases: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Phase maps -> the transposed-conv output: out[2m+a, 2n+b] = phase_ab[m+a, n+b].

    Args:
        phases: (B, 4C, h+1, w+1), channel (2a + b) * C + c = phase (a, b) of channel c.
        out: optional (B, C, H, W) destination with H <= 2h, W <= 2w (e.g. a channel slice of
            a concatenation buffer, or an fp32 buffer: the copy converts the dtype); only its
            top-left H x W part of the full output is written. Default: a new (B, C, 2h, 2w)
            tensor stored like `phases`.

    Returns:
        `out` (or the new tensor).
    """
    b, c4, h1, w1 = phases.shape
    c = c4 // 4
    if out is None:
        out = torch.empty(
            (b, c, 2 * (h1 - 1), 2 * (w1 - 1)),
            dtype=phases.dtype,
            device=phases.device,
            memory_format=layout_of(phases),
        )
    for a in (0, 1):
        for bx in (0, 1):
            dst = out[:, :, a::2, bx::2]
            rows, cols = dst.shape[-2:]
            k = 2 * a + bx
            dst.copy_(phases[:, k * c : (k + 1) * c, a : a + rows, bx : bx + cols])
    return out


def deinterleave_phases(grad: torch.Tensor, memory_format: torch.memory_format) -> torch.Tensor:
    """Adjoint of `interleave_phases`: (B, C, 2h, 2w) -> (B, 4C, h+1, w+1), unused cells 0."""
    b, c, h2, w2 = grad.shape
    h, w = h2 // 2, w2 // 2
    out = torch.empty(
        (b, 4 * c, h + 1, w + 1), dtype=grad.dtype, device=grad.device, memory_format=memory_format
    )
    for a in (0, 1):
        for bx in (0, 1):
            k = 2 * a + bx
            phase = out[:, k * c : (k + 1) * c]
            phase[:, :, a : a + h, bx : bx + w].copy_(grad[:, :, a::2, bx::2])
            phase[:, :, h * (1 - a)].zero_()  # the row this phase never writes
            phase[:, :, :, w * (1 - bx)].zero_()
    return out


class _InterleavePhases(torch.autograd.Function):
    """`interleave_phases` with its exact adjoint as backward (strided copies both ways)."""

    @staticmethod
    def forward(ctx, phases: torch.Tensor) -> torch.Tensor:
        ctx.memory_format = layout_of(phases)
        return interleave_phases(phases)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return deinterleave_phases(grad, ctx.memory_format)


def phase_maps(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """The four output phases of a 4x4 / stride-2 / padding-1 transposed conv of x.

    Args:
        x: (B, C_in, h, w).
        weight: (C_in, C_out, 4, 4), a ConvTranspose2d weight.
        bias: (C_out,) or None.

    Returns:
        (B, 4 * C_out, h + 1, w + 1), see `interleave_phases`.
    """
    phase_bias = None if bias is None else bias.repeat(4)
    return F.conv2d(x, phase_weight(weight), phase_bias, padding=1)


def phase_conv_transpose4x4(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """conv_transpose2d(x, weight, bias, stride=2, padding=1) for a 4x4 kernel, via phases.

    One 2x2 convolution (padding 1) of x to the four phase maps, then the interleave; the
    same multiply count as the transposed conv (+ one border row/column per phase).

    Args:
        x: (B, C_in, h, w).
        weight: (C_in, C_out, 4, 4), a ConvTranspose2d weight.
        bias: (C_out,) or None.

    Returns:
        (B, C_out, 2h, 2w), stored like x (channels_last or contiguous).
    """
    return _InterleavePhases.apply(phase_maps(x, weight, bias))


def _uses_phases(x: torch.Tensor) -> bool:
    """Whether a PhaseDeconv4x4 call on `x` takes the phase path (see `set_deconv_impl`)."""
    if _deconv_impl != "auto":
        return _deconv_impl == "phase"
    if x.device.type != "cpu":
        return False
    low = x.dtype in _LOW_PRECISION
    if torch.is_autocast_enabled("cpu"):
        low = low or torch.get_autocast_dtype("cpu") in _LOW_PRECISION
    return low


class PhaseDeconv4x4(nn.ConvTranspose2d):
    """ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1): same parameters, phase path.

    Shapes: (B, c_in, h, w) -> (B, c_out, 2h, 2w).
    """

    def __init__(self, c_in: int, c_out: int, bias: bool = False) -> None:
        super().__init__(c_in, c_out, 4, stride=2, padding=1, bias=bias)

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        """The transposed conv, through `phase_conv_transpose4x4` when `_uses_phases(x)`."""
        if output_size is not None or not _uses_phases(x):
            return super().forward(x, output_size)
        return phase_conv_transpose4x4(x, self.weight, self.bias)


def eager_inference(*tensors: torch.Tensor) -> bool:
    """True when ops on `tensors` record no autograd graph (so in-place ops are safe) and no
    tracer or compiler is capturing a graph (ONNX export, torch.export, torch.compile keep the
    general, size-matched ops).
    """
    if torch.jit.is_tracing() or torch.compiler.is_compiling():
        return False
    return not torch.is_grad_enabled() or not any(t.requires_grad for t in tensors)


def add_(out: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """out + other, written into `out` (a fresh intermediate) when no gradient is recorded.

    In place saves one allocation (and its page faults) per residual sum in inference; the
    values are identical either way.
    """
    return out.add_(other) if eager_inference(out, other) else out + other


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
            layers.append(FastPReLU(c_out, init=PRELU_INIT))
        super().__init__(*layers)


class DeconvBNAct(nn.Sequential):
    """ConvTranspose2d 4x4 stride 2 (padding 1, no bias) -> BatchNorm2d -> PReLU.

    Shapes: (B, c_in, h, w) -> (B, c_out, 2h, 2w).
    """

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            PhaseDeconv4x4(c_in, c_out),
            nn.BatchNorm2d(c_out),
            FastPReLU(c_out, init=PRELU_INIT),
        )

    @property
    def out_channels(self) -> int:
        """Channels of the output (the deconvolution's)."""
        return cast(nn.ConvTranspose2d, self[0]).out_channels

    def can_write_into(self, x: torch.Tensor) -> bool:
        """Whether `forward_into` applies: phase path, no autograd, BN folded or in eval."""
        bn = self[1]
        return (
            isinstance(self[0], PhaseDeconv4x4)
            and _uses_phases(x)
            and eager_inference(x, *self.parameters())
            and not (isinstance(bn, nn.BatchNorm2d) and bn.training)
        )

    def forward_into(self, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """This block's output, cropped to `out`'s size, written into `out` (see
        `interleave_phases`): BN and PReLU act on the phase maps (per-channel, so they
        commute with the interleave), which then go straight to their destination.

        Only where `can_write_into(x)`. Shapes: x (B, c_in, h, w), out (B, c_out, H, W) with
        H <= 2h, W <= 2w, any dtype/layout. Returns `out`.
        """
        deconv, bn, act = self
        # The layers `__init__` built (a BN folded away by `fold_batchnorm` is an Identity).
        deconv, act = cast(nn.ConvTranspose2d, deconv), cast(nn.PReLU, act)
        phases = phase_maps(x, deconv.weight, deconv.bias)
        if isinstance(bn, nn.BatchNorm2d):
            # nn.BatchNorm2d(c_out) tracks running statistics: neither buffer is None.
            mean, var = cast(torch.Tensor, bn.running_mean), cast(torch.Tensor, bn.running_var)
            phases = F.batch_norm(
                phases,
                mean.repeat(4),
                var.repeat(4),
                bn.weight.repeat(4),
                bn.bias.repeat(4),
                False,
                0.0,
                bn.eps,
            )
        phases = F.prelu(phases, act.weight.to(phases.dtype).repeat(4))
        return interleave_phases(phases, out)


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
        return add_(self.body(x), self.skip(x))


def conv1x1(c_in: int, c_out: int) -> nn.Conv2d:
    """A 1x1 convolution with bias (read-out / remap / interconnection layer)."""
    return nn.Conv2d(c_in, c_out, 1, bias=True)
