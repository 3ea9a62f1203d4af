"""Networks: the paper's hourglass nets (Chen et al., ICCP 2018) and HybridNet.

Public API: `build_model`, `ARCHS`, `PRESETS`, `INPUTS`, `ARCH_SPECS`, `count_parameters`,
`count_macs`, `predict`, `predict_with_optics`, `resolve_precision`. Module layout: `names`
(torch-free tables of arch, preset and precision names, inputs and outputs per arch),
`blocks` (conv/BN/PReLU, residual module), `hourglass`, `networks` (the six paper
architectures), `hybrid` (cost volume + defocus evidence volume), `_registry`, `counting`,
`inference` (`predict`).

Attributes are loaded on first use, so `hdfd_cli.models.names` imports without torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ARCHS": "names",
    "ARCH_SPECS": "names",
    "INPUTS": "names",
    "PRESETS": "names",
    "PAPER_ARCHS": "names",
    "build_model": "_registry",
    "config_to_dict": "_registry",
    "preset_config": "_registry",
    "count_macs": "counting",
    "count_parameters": "counting",
    "NetConfig": "networks",
    "HybridConfig": "hybrid",
    "predict": "inference",
    "predict_with_optics": "inference",
    "Prediction": "inference",
    "HybridOutput": "hybrid",
    "prepare_inference_model": "inference",
    "resolve_precision": "inference",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value
