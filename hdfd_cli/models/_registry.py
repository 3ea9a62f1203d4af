"""Registry of architectures and presets: `build_model(arch, preset, **overrides)`."""

from __future__ import annotations

import dataclasses
from typing import Any

from torch import nn

from hdfd_cli.errors import InputError
from hdfd_cli.models.networks import FusionNetwork, NetConfig, SubNetwork

ARCHS: tuple[str, ...] = (
    "dfd",
    "stereo",
    "fusion",
    "fusion-nointer",
    "fusion-less",
    "fusion-identity",
)

INPUTS: dict[str, tuple[str, ...]] = {
    "dfd": ("defocus", "left"),
    "stereo": ("left", "right"),
    **{arch: ("defocus", "left", "right") for arch in ARCHS[2:]},
}

_FUSION_MODE = {
    "fusion": "full",
    "fusion-nointer": "none",
    "fusion-less": "first",
    "fusion-identity": "identity",
}

# paper: as described; the others keep the layout and divide every width (CPU work, tests).
_PRESET_CONFIGS: dict[str, NetConfig] = {
    "paper": NetConfig(),
    "medium": NetConfig(features=128, stem_channels=(32, 64), decoder_channels=(128, 64)),
    "small": NetConfig(features=64, stem_channels=(16, 32), decoder_channels=(64, 32)),
    "tiny": NetConfig(features=16, stem_channels=(8, 8), decoder_channels=(16, 8)),
}
PRESETS: tuple[str, ...] = tuple(_PRESET_CONFIGS)


def preset_config(preset: str, **overrides: Any) -> NetConfig:
    """The NetConfig of a preset with some fields replaced.

    Raises:
        InputError: unknown preset or unknown field name.
    """
    if preset not in _PRESET_CONFIGS:
        raise InputError(f"unknown model preset {preset!r}; choose from {', '.join(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(NetConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise InputError(
            f"unknown model option(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
        )
    return dataclasses.replace(_PRESET_CONFIGS[preset], **overrides)


def build_model(arch: str, preset: str = "paper", **overrides: Any) -> nn.Module:
    """A freshly initialised network (train mode) of one architecture.

    Args:
        arch: one of `ARCHS`.
        preset: one of `PRESETS` (widths); `paper` is the network as described.
        **overrides: NetConfig fields (features, stem_channels, decoder_channels,
            hourglass_depth, stacks).

    Returns:
        nn.Module with attributes `arch`, `preset`, `config` (NetConfig), `input_names`,
        `stride` (pad multiple used by `predict`); forward(dict or stacked tensor) returns a
        list of (B, 1, H, W) disparity maps in px (intermediate..., final).

    Raises:
        InputError: unknown arch, preset or option.
    """
    if arch not in ARCHS:
        raise InputError(f"unknown model arch {arch!r}; choose from {', '.join(ARCHS)}")
    config = preset_config(preset, **overrides)
    if arch in _FUSION_MODE:
        model: nn.Module = FusionNetwork(config, _FUSION_MODE[arch])
    else:
        model = SubNetwork(config, INPUTS[arch])  # type: ignore[arg-type]
    model.arch = arch
    model.preset = preset
    model.stride = config.stride
    return model


def config_to_dict(config: NetConfig) -> dict[str, Any]:
    """A NetConfig as plain JSON-able values (tuples become lists)."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }
