"""Parameter and multiply-accumulate (MAC) counts, with a hook-based counter of our own.

MACs count the multiplies of Conv2d, Conv3d, ConvTranspose2d and Linear layers only (BN,
PReLU, adds, pooling, resampling, correlation and the fixed blur stack are ignored, as is
usual). The count runs the paper networks on the `meta` device, so it is instant and allocates
nothing even for the paper preset at 960x540; HybridNet (whose forward looks at its data:
hypothesis ranges, optics) runs once on zeros on the CPU.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import cast

import torch
from torch import nn

from hdfd_cli.models.networks import ZooNetwork


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (all, or only those with requires_grad)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


_COUNTED = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.Linear)


def _layer_macs(module: nn.Module, in_numel_per_channel: int, out_numel_per_channel: int) -> int:
    """MACs of one call of a conv / deconv / linear layer from its per-channel element counts.

    Args:
        module: the layer (its channel counts and kernel are used).
        in_numel_per_channel: batch * spatial elements of one input channel.
        out_numel_per_channel: batch * spatial elements of one output channel.
    """
    if isinstance(module, nn.ConvTranspose2d):
        k_h, k_w = module.kernel_size
        return (
            in_numel_per_channel
            * module.in_channels
            * module.out_channels
            // module.groups
            * (k_h * k_w)
        )
    if isinstance(module, nn.Conv2d | nn.Conv3d):
        per_output = module.in_channels // module.groups * math.prod(module.kernel_size)
        return out_numel_per_channel * module.out_channels * per_output
    if isinstance(module, nn.Linear):
        return out_numel_per_channel * module.out_features * module.in_features
    return 0


def _channels(module: nn.Module) -> tuple[int, int]:
    """(input, output) channel count of a counted layer."""
    if isinstance(module, nn.Linear):
        return module.in_features, module.out_features
    conv = cast(nn.Conv2d | nn.Conv3d | nn.ConvTranspose2d, module)  # the rest of _COUNTED
    return conv.in_channels, conv.out_channels


class _ShapeOnly(nn.Module):
    """A probe conv / deconv stand-in: records sizes, returns zeros, computes nothing."""

    def __init__(self, layer: nn.Conv2d | nn.ConvTranspose2d, name: str, calls: list) -> None:
        super().__init__()
        self.layer, self.name, self.calls = layer, name, calls

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Zeros of the layer's output shape; appends (name, in numel/ch, out numel/ch)."""
        layer = self.layer
        padding = cast(tuple[int, ...], layer.padding)  # numeric: the zoo pads by size
        sizes = []
        for axis in (0, 1):
            n, k, s, p, d = (
                x.shape[2 + axis],
                layer.kernel_size[axis],
                layer.stride[axis],
                padding[axis],
                layer.dilation[axis],
            )
            if isinstance(layer, nn.ConvTranspose2d):
                sizes.append((n - 1) * s - 2 * p + d * (k - 1) + layer.output_padding[axis] + 1)
            else:
                sizes.append((n + 2 * p - d * (k - 1) - 1) // s + 1)
        batch = x.shape[0]
        self.calls.append((self.name, x.numel() // x.shape[1], batch * sizes[0] * sizes[1]))
        return x.new_zeros(batch, layer.out_channels, *sizes)


def _probe_calls(model: nn.Module, height: int, width: int, batch: int) -> list | None:
    """(name, in numel/ch, out numel/ch) per conv call, from a compute-free 1-channel probe.

    Spatial sizes do not depend on widths, so a probe with the same layer tree (1-2
    channels, convolutions replaced by shape-only stand-ins) runs the real input size in
    milliseconds. Only the `merge` residual's skip depends on widths; it is kept alike.
    Returns None for modules not built by `build_model`.
    """
    from hdfd_cli.models.networks import NetConfig

    arch, config = getattr(model, "arch", None), getattr(model, "config", None)
    if arch is None or not isinstance(config, NetConfig):
        return None
    from hdfd_cli.models._registry import build_model

    merge_is_identity = 2 * config.stem_channels[1] == config.features
    fields = {
        **dataclasses.asdict(config),
        "features": 2 if merge_is_identity else 4,
        "stem_channels": (1, 1),
        "decoder_channels": (1, 1),
    }
    probe = build_model(arch, "paper", **fields).eval()
    names = {n for n, m in model.named_modules() if isinstance(m, _COUNTED)}
    layers = {n: m for n, m in probe.named_modules() if isinstance(m, _COUNTED)}
    planar = (nn.Conv2d, nn.ConvTranspose2d)  # what _ShapeOnly stands in for
    if names != set(layers) or not all(isinstance(m, planar) for m in layers.values()):
        return None
    calls: list[tuple[str, int, int]] = []
    for name, layer in layers.items():
        parent_name, _, attr = name.rpartition(".")
        parent = probe.get_submodule(parent_name) if parent_name else probe
        setattr(parent, attr, _ShapeOnly(cast(nn.Conv2d | nn.ConvTranspose2d, layer), name, calls))
    images = {n: torch.zeros(batch, 3, height, width) for n in probe.input_names}
    with torch.no_grad():
        probe(images)
    return calls


def _meta_calls(model: ZooNetwork, height: int, width: int, batch: int) -> list:
    """(name, in numel/ch, out numel/ch) per counted call, running a meta-device copy (a CPU
    copy on zeros, with optics given, for networks that take optics)."""
    takes_optics = "optics" in getattr(model, "optional_inputs", ())
    meta = copy.deepcopy(model).to("cpu" if takes_optics else "meta").eval()
    calls: list[tuple[str, int, int]] = []

    def hook_for(name: str):
        def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor):
            c_in, c_out = _channels(module)
            calls.append((name, inputs[0].numel() // c_in, output.numel() // c_out))

        return hook

    handles = [
        m.register_forward_hook(hook_for(n))
        for n, m in meta.named_modules()
        if isinstance(m, _COUNTED)
    ]
    device = "cpu" if takes_optics else "meta"
    images = {n: torch.zeros(batch, 3, height, width, device=device) for n in meta.input_names}
    optics = {"optics": torch.tensor([[0.0, 0.1]] * batch)} if takes_optics else {}
    try:
        with torch.no_grad():
            meta(images, **optics)
    finally:
        for handle in handles:
            handle.remove()
    return calls


def count_macs(model: ZooNetwork, height: int, width: int, batch: int = 1) -> int:
    """MACs of one forward pass at exactly (height, width) (no padding applied).

    Networks from `build_model` are traced through a 1-channel probe of the same layout on the
    CPU (fast at any size); other modules (taking a dict of (B, 3, H, W) images named by their
    `input_names`) run on the meta device.

    Args:
        model: the network.
        height, width: input size in px.
        batch: batch size.

    Returns:
        multiply-accumulates of conv, transposed conv and linear layers.
    """
    calls = _probe_calls(model, height, width, batch)
    if calls is None:
        calls = _meta_calls(model, height, width, batch)
    layers = dict(model.named_modules())
    return sum(_layer_macs(layers[name], n_in, n_out) for name, n_in, n_out in calls)
