"""Registry of architectures and presets: `build_model(arch, preset, **overrides)`."""

from __future__ import annotations

import dataclasses
from typing import Any

from hdfd_cli.errors import InputError
from hdfd_cli.models.hybrid import STRIDE as HYBRID_STRIDE
from hdfd_cli.models.hybrid import HybridConfig, HybridNetwork
from hdfd_cli.models.names import ARCH_SPECS, ARCHS, INPUTS, PRESETS, default_preset
from hdfd_cli.models.networks import FusionNetwork, NetConfig, SubNetwork, ZooNetwork

__all__ = [
    "ARCHS",
    "INPUTS",
    "PRESETS",
    "build_model",
    "config_to_dict",
    "config_type",
    "preset_config",
]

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
# HybridNet widths: base is the shipped model; tiny is for tests.
_HYBRID_CONFIGS: dict[str, HybridConfig] = {
    "base": HybridConfig(stereo_hint=True, max_upscale=2.0),
    "small": HybridConfig(
        features=24,
        volume_channels=8,
        refine_channels=12,
        full_channels=8,
        stereo_hint=True,
        max_upscale=2.0,
    ),
    "tiny": HybridConfig(
        features=16,
        volume_channels=4,
        refine_channels=8,
        full_channels=4,
        stereo_hint=True,
        max_upscale=2.0,
    ),
}


def config_type(arch: str) -> type:
    """The config dataclass of an arch's family (NetConfig or HybridConfig)."""
    return HybridConfig if ARCH_SPECS[arch].family == "hybrid" else NetConfig


def preset_config(preset: str, arch: str = "fusion", **overrides: Any) -> Any:
    """The config (NetConfig, or HybridConfig for hybrid) of a preset with fields replaced.

    Raises:
        InputError: unknown arch, unknown preset for the arch, or unknown field name.
    """
    if arch not in ARCH_SPECS:
        raise InputError(f"unknown model arch {arch!r}; choose from {', '.join(ARCHS)}")
    spec = ARCH_SPECS[arch]
    table = _HYBRID_CONFIGS if spec.family == "hybrid" else _PRESET_CONFIGS
    if preset not in spec.presets:
        raise InputError(
            f"unknown model preset {preset!r} for {arch}; choose from {', '.join(spec.presets)}"
        )
    base = table[preset]
    fields = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise InputError(
            f"unknown model option(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
        )
    for name, value in overrides.items():
        _check_option_type(name, value, getattr(base, name))
    return dataclasses.replace(base, **overrides)


def _check_option_type(name: str, value: Any, default: Any) -> None:
    """An override must have its field's type (an int for a float field is fine).

    Raises:
        InputError: e.g. ``stereo_hint="yes"`` or ``features=2.5``.
    """
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(default, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float))
    elif isinstance(default, tuple):
        ok = isinstance(value, (tuple, list))
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise InputError(
            f"model option {name}={value!r}: expected a {type(default).__name__} like {default!r}"
        )


def build_model(arch: str, preset: str | None = None, **overrides: Any) -> ZooNetwork:
    """A freshly initialised network (train mode) of one architecture.

    Args:
        arch: one of `ARCHS`.
        preset: one of the arch's presets (`names.ARCH_SPECS`; None: its default). For the
            paper nets `paper` is the network as described.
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
    preset = preset or default_preset(arch)
    config = preset_config(preset, arch, **overrides)
    if ARCH_SPECS[arch].family == "hybrid":
        model: ZooNetwork = HybridNetwork(config)
        model.arch, model.preset, model.stride = arch, preset, HYBRID_STRIDE
        return model
    if arch in _FUSION_MODE:
        model = FusionNetwork(config, _FUSION_MODE[arch])
    else:
        model = SubNetwork(config, INPUTS[arch])  # type: ignore[arg-type]
    model.arch = arch
    model.preset = preset
    model.stride = config.stride
    return model


def config_to_dict(config: Any) -> dict[str, Any]:
    """A NetConfig or HybridConfig as plain JSON-able values (tuples become lists)."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }
