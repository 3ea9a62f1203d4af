"""Parameter and multiply-accumulate (MAC) counts, with a hook-based counter of our own.

MACs count the multiplies of Conv2d, ConvTranspose2d and Linear layers only (BN, PReLU, adds,
pooling and resampling are ignored, as is usual). The count runs the network on the `meta`
device, so it is instant and allocates nothing even for the paper preset at 960x540.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
from torch import nn


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (all, or only those with requires_grad)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def _layer_macs(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> int:
    """MACs of one call of a conv / deconv / linear layer (0 for anything else)."""
    if isinstance(module, nn.ConvTranspose2d):
        k_h, k_w = module.kernel_size
        per_input = module.out_channels // module.groups * k_h * k_w
        return inputs[0].numel() * per_input
    if isinstance(module, nn.Conv2d):
        k_h, k_w = module.kernel_size
        per_output = module.in_channels // module.groups * k_h * k_w
        return output.numel() * per_output
    if isinstance(module, nn.Linear):
        return output.numel() * module.in_features
    return 0


def _meta_copy(model: nn.Module) -> nn.Module:
    """The same architecture on the meta device (rebuilt from its config when possible)."""
    arch = getattr(model, "arch", None)
    config = getattr(model, "config", None)
    if arch is not None and config is not None:
        from hdfd_cli.models._registry import build_model

        with torch.device("meta"):
            return build_model(
                arch, getattr(model, "preset", "paper"), **dataclasses.asdict(config)
            )
    return copy.deepcopy(model).to("meta")


def count_macs(model: nn.Module, height: int, width: int, batch: int = 1) -> int:
    """MACs of one forward pass at exactly (height, width) (no padding applied).

    Args:
        model: a network from `build_model` (or any module taking a dict of (B, 3, H, W)
            images named by its `input_names`).
        height, width: input size in px.
        batch: batch size.

    Returns:
        multiply-accumulates of conv, transposed conv and linear layers.
    """
    meta = _meta_copy(model).eval()
    total = 0

    def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        nonlocal total
        total += _layer_macs(module, inputs, output)

    handles = [
        m.register_forward_hook(hook)
        for m in meta.modules()
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d | nn.Linear)
    ]
    images = {
        name: torch.zeros(batch, 3, height, width, device="meta") for name in meta.input_names
    }
    try:
        with torch.no_grad():
            meta(images)
    finally:
        for handle in handles:
            handle.remove()
    return total
