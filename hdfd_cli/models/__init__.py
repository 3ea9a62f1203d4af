"""Hourglass networks for DfD, stereo and their fusion (Chen et al., ICCP 2018).

Public API: `build_model`, `ARCHS`, `PRESETS`, `INPUTS`, `count_parameters`, `count_macs`,
`predict`, `resolve_precision`. Module layout: `blocks` (conv/BN/PReLU, residual module),
`hourglass`, `networks` (the six architectures), `_registry`, `counting`, `predict`.
"""

from hdfd_cli.models._registry import (
    ARCHS,
    INPUTS,
    PRESETS,
    build_model,
    config_to_dict,
    preset_config,
)
from hdfd_cli.models.counting import count_macs, count_parameters
from hdfd_cli.models.networks import NetConfig
from hdfd_cli.models.predict import predict, prepare_inference_model, resolve_precision

__all__ = [
    "ARCHS",
    "INPUTS",
    "PRESETS",
    "NetConfig",
    "build_model",
    "config_to_dict",
    "count_macs",
    "count_parameters",
    "predict",
    "prepare_inference_model",
    "preset_config",
    "resolve_precision",
]
