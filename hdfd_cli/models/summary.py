"""Parameter and MAC summary of architectures and presets (backs `hdfd models`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from hdfd_cli.errors import InputError
from hdfd_cli.models._registry import ARCHS, INPUTS, PRESETS, build_model, config_to_dict
from hdfd_cli.models.counting import count_macs, count_parameters
from hdfd_cli.models.names import ARCH_SPECS


@dataclass(frozen=True)
class SummaryConfig:
    """What to summarise: archs x presets at one input size (px)."""

    archs: Sequence[str] = ARCHS
    presets: Sequence[str] = PRESETS
    width: int = 960
    height: int = 540


def summarize_models(config: SummaryConfig) -> list[dict[str, object]]:
    """One row per (preset, arch): inputs, parameters, outputs and MACs at the padded size.

    MACs are those of `predict`, which pads to the network stride by edge replication.
    Presets an arch does not have are left out (hybrid: base, small, tiny).

    Raises:
        InputError: unknown arch or preset, or a non-positive size.
    """
    if config.width < 1 or config.height < 1:
        raise InputError(f"size must be positive, got {config.width}x{config.height}")
    rows = []
    for preset in config.presets:
        for arch in config.archs:
            spec = ARCH_SPECS.get(arch)
            if spec is not None and preset not in spec.presets:
                continue
            with torch.device("meta"):  # shapes only: instant, no memory
                model = build_model(arch, preset)
            if spec is not None and spec.family == "hybrid":
                model = build_model(arch, preset)  # its MAC count runs on the CPU
            stride = model.stride
            height = -(-config.height // stride) * stride
            width = -(-config.width // stride) * stride
            rows.append(
                {
                    "arch": arch,
                    "preset": preset,
                    "inputs": list(INPUTS[arch]),
                    "parameters": count_parameters(model),
                    "outputs": ARCH_SPECS[arch].output_count(getattr(model.config, "stacks", None)),
                    "size": f"{config.width}x{config.height}",
                    "padded_size": f"{width}x{height}",
                    "macs": count_macs(model, height, width),
                    "config": config_to_dict(model.config),
                }
            )
    return rows
