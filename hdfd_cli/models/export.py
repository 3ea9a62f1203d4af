"""ONNX export of any network: one stacked input, the final disparity, dynamic B/H/W.

The exported graph takes `images` (B, 3k, H, W) float32 in [0, 1], the k images of
`INPUTS[arch]` stacked along channels in that order, and returns `disparity` (B, 1, H, W) px.
Any H, W run (the graph carries the same size-matched pooling/upsampling as the model); pad
to `model.stride` yourself to reproduce `predict` exactly. Needs the `onnx` package (and
`onnxscript` for the dynamo exporter).
"""

from __future__ import annotations

import copy
import logging
import warnings
from pathlib import Path

import torch
from torch import nn

from hdfd_cli.errors import HdfdError
from hdfd_cli.io import atomic_path
from hdfd_cli.models.networks import ZooNetwork

logger = logging.getLogger(__name__)


class FinalDisparity(nn.Module):
    """Wrapper: stacked images (B, 3k, H, W) -> final disparity (B, 1, H, W) px."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, stacked: torch.Tensor) -> torch.Tensor:
        """The last output of the wrapped network."""
        return self.net(stacked)[-1]


def export_onnx(
    model: ZooNetwork,
    path: str | Path,
    height: int = 128,
    width: int = 128,
    opset: int = 17,
    dynamo: bool = False,
) -> Path:
    """Write an eval-mode fp32 ONNX graph of a network, atomically.

    Args:
        model: a network from `build_model` / `load_checkpoint` (not modified).
        path: destination `.onnx` file.
        height, width: size of the example input used for tracing (any size works later;
            keep it >= the network stride so no level collapses to 1 px).
        opset: ONNX opset of the TorchScript exporter.
        dynamo: use the torch.export-based exporter (needs onnxscript; slower).

    Raises:
        HdfdError: the exporter (or the onnx package) is missing or failed.
    """
    path = Path(path)
    wrapped = FinalDisparity(copy.deepcopy(model).float().cpu().eval())
    example = (torch.rand(1, 3 * len(model.input_names), height, width),)
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", (DeprecationWarning, FutureWarning, UserWarning))
        try:
            if dynamo:
                _export_dynamo(wrapped, example, tmp)
            else:
                torch.onnx.export(
                    wrapped,
                    example,
                    tmp,
                    input_names=["images"],
                    output_names=["disparity"],
                    opset_version=opset,
                    dynamo=False,
                    dynamic_axes={
                        name: {0: "batch", 2: "height", 3: "width"}
                        for name in ("images", "disparity")
                    },
                )
        except ImportError as err:
            raise HdfdError(f"{path}: ONNX export needs the onnx package ({err})") from None
    logger.info("exported %s to %s", getattr(model, "arch", "model"), path)
    return path


def _export_dynamo(wrapped: nn.Module, example: tuple[torch.Tensor], path: Path) -> None:
    """torch.export-based ONNX export with symbolic batch, height and width."""
    from torch.export import Dim

    dims = {
        0: Dim("batch", max=64),
        2: Dim("height", min=8, max=8192),
        3: Dim("width", min=8, max=8192),
    }
    torch.onnx.export(
        wrapped,
        example,
        path,
        input_names=["images"],
        output_names=["disparity"],
        dynamo=True,
        dynamic_shapes=(dims,),
    )
