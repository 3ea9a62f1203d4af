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


_COUNTED = (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)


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
    if isinstance(module, nn.Conv2d):
        k_h, k_w = module.kernel_size
        per_output = module.in_channels // module.groups * k_h * k_w
        return out_numel_per_channel * module.out_channels * per_output
    if isinstance(module, nn.Linear):
        return out_numel_per_channel * module.out_features * module.in_features
    return 0


def _channels(module: nn.Module) -> tuple[int, int]:
    """(input, output) channel count of a counted layer."""
    if isinstance(module, nn.Linear):
        return module.in_features, module.out_features
    return module.in_channels, module.out_channels


def _probe_model(model: nn.Module) -> nn.Module | None:
    """A 1-2 channel network with the same layer tree (same spatial sizes), or None.

    Spatial sizes do not depend on widths, so the probe runs the real input size on the CPU in
    milliseconds; only the `merge` residual's skip depends on widths, kept alike here.
    """
    arch, config = getattr(model, "arch", None), getattr(model, "config", None)
    if arch is None or config is None:
        return None
    from hdfd_cli.models._registry import build_model

    merge_is_identity = 2 * config.stem_channels[1] == config.features
    probe = build_model(
        arch,
        "paper",
        **{
            **dataclasses.asdict(config),
            "features": 2 if merge_is_identity else 4,
            "stem_channels": (1, 1),
            "decoder_channels": (1, 1),
        },
    )
    names = {n for n, m in model.named_modules() if isinstance(m, _COUNTED)}
    probe_names = {n for n, m in probe.named_modules() if isinstance(m, _COUNTED)}
    return probe.eval() if names == probe_names else None


def _per_channel_numels(
    net: nn.Module, height: int, width: int, batch: int, device: str
) -> list[tuple[str, int, int]]:
    """(layer name, per-channel input numel, per-channel output numel) for each counted call."""
    calls: list[tuple[str, int, int]] = []

    def hook_for(name: str):
        def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor):
            c_in, c_out = _channels(module)
            calls.append((name, inputs[0].numel() // c_in, output.numel() // c_out))

        return hook

    handles = [
        m.register_forward_hook(hook_for(n))
        for n, m in net.named_modules()
        if isinstance(m, _COUNTED)
    ]
    images = {name: torch.zeros(batch, 3, height, width, device=device) for name in net.input_names}
    try:
        with torch.no_grad():
            net(images)
    finally:
        for handle in handles:
            handle.remove()
    return calls


def count_macs(model: nn.Module, height: int, width: int, batch: int = 1) -> int:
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
    probe = _probe_model(model)
    if probe is not None:
        calls = _per_channel_numels(probe, height, width, batch, "cpu")
    else:
        meta = copy.deepcopy(model).to("meta").eval()
        calls = _per_channel_numels(meta, height, width, batch, "meta")
    layers = dict(model.named_modules())
    return sum(_layer_macs(layers[name], n_in, n_out) for name, n_in, n_out in calls)
