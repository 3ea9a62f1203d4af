"""Inference: precision choice, an inference copy of a model (BN folded, bf16, channels_last),
and `predict` (pad to the network stride by edge replication, forward, crop back).

Images are never resized: the blur size in pixels is the depth cue of the DfD stream.
"""

from __future__ import annotations

import copy
import functools
import logging
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple, TypeVar, cast

import torch
import torch.nn.functional as F
from torch import nn

from hdfd_cli.errors import InputError
from hdfd_cli.models.names import PRECISIONS as PRECISIONS
from hdfd_cli.models.names import bf16_verified_archs
from hdfd_cli.models.networks import ZooNetwork, split_inputs
from hdfd_cli.optics import OPTICS_KEY

logger = logging.getLogger(__name__)

OPTICS_INPUT = OPTICS_KEY
"""The optional per-sample input (d_f px, K) of a network that uses optics (HybridNet)."""

_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
_READOUT_NAMES = ("head", "out")  # read-out convs kept in fp32 (see networks.py)
"""Default read-out module names; a network may name its own (``readout_names``)."""


@functools.cache
def cpu_has_fast_bf16() -> bool:
    """True when /proc/cpuinfo lists AMX-BF16 or AVX512-BF16 (native bf16 matmul on CPU)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[-1].split())
            return any(flag in flags for flag in _BF16_CPU_FLAGS)
    return False


def device_has_fast_bf16(device: torch.device | str = "cpu") -> bool:
    """CUDA, or a CPU with AMX-BF16 / AVX512-BF16: where bf16 can be faster than fp32."""
    kind = torch.device(device).type
    return kind == "cuda" or (kind == "cpu" and cpu_has_fast_bf16())


def resolve_precision(
    precision: str = "auto", device: torch.device | str = "cpu", arch: str | None = None
) -> str:
    """'fp32' or 'bf16' for a requested precision on a device (see `precision_choice`).

    Raises:
        InputError: precision is not one of auto, fp32, bf16.
    """
    return precision_choice(precision, device, arch)[0]


def precision_choice(
    precision: str = "auto", device: torch.device | str = "cpu", arch: str | None = None
) -> tuple[str, str]:
    """('fp32' or 'bf16', why) for a requested precision on a device.

    auto: bf16 where the device has fast bf16 (`device_has_fast_bf16`) *and* the arch's
    bf16 output was measured to agree with fp32 (`names.bf16_verified_archs`, recorded in
    ``models.json``); fp32 otherwise, and always for an unnamed arch. The reason is empty
    for an explicit precision.

    Raises:
        InputError: precision is not one of auto, fp32, bf16.
    """
    if precision not in PRECISIONS:
        raise InputError(f"unknown precision {precision!r}; choose from {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision, ""
    if not device_has_fast_bf16(device):
        return "fp32", "auto: no fast bf16 on this device"
    if arch is None or arch not in bf16_verified_archs():
        return "fp32", f"auto: {arch}'s bf16 output is not verified against fp32"
    return "bf16", f"auto: {arch}'s bf16 output verified against fp32, fast bf16 here"


def _fold_bn(conv: nn.Conv2d | nn.ConvTranspose2d, bn: nn.BatchNorm2d) -> None:
    """Fold eval-mode BN statistics into the preceding conv's weight and bias, in place.

    ``bn`` is affine and tracks running statistics (`fold_batchnorm` checks the latter; every
    BN of the zoo is affine), so none of its four tensors is None.
    """
    weight, bias_bn = cast(torch.Tensor, bn.weight), cast(torch.Tensor, bn.bias)
    mean, var = cast(torch.Tensor, bn.running_mean), cast(torch.Tensor, bn.running_var)
    scale = weight / torch.sqrt(var + bn.eps)
    shift = bias_bn - mean * scale
    with torch.no_grad():
        if isinstance(conv, nn.ConvTranspose2d):
            conv.weight.mul_(scale.view(1, -1, 1, 1))
        else:
            conv.weight.mul_(scale.view(-1, 1, 1, 1))
        bias = shift if conv.bias is None else conv.bias * scale + shift
        conv.bias = nn.Parameter(bias.detach().clone())


ModuleT = TypeVar("ModuleT", bound=nn.Module)


def fold_batchnorm(model: ModuleT) -> ModuleT:
    """Replace every (conv, BN) pair inside an nn.Sequential by the folded conv (eval only)."""
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        children = list(seq.named_children())
        for (_, first), (name, second) in zip(children, children[1:]):
            if (
                isinstance(first, nn.Conv2d | nn.ConvTranspose2d)
                and first.groups == 1
                and isinstance(second, nn.BatchNorm2d)
                and second.track_running_stats
            ):
                _fold_bn(first, second)
                setattr(seq, name, nn.Identity())
    return model


def to_channels_last(model: ModuleT) -> ModuleT:
    """4D weights to channels_last and 5D (Conv3d) weights to channels_last_3d, in place."""
    with torch.no_grad():
        for param in model.parameters():
            if param.dim() == 4:
                param.data = param.data.contiguous(memory_format=torch.channels_last)
            elif param.dim() == 5:
                param.data = param.data.contiguous(memory_format=torch.channels_last_3d)
    return model


def prepare_inference_model(
    model: ZooNetwork, precision: str = "auto", device: torch.device | str | None = None
) -> ZooNetwork:
    """An eval-mode copy for fast inference; the original model is left untouched.

    BN is folded into the convs, weights and activations use channels_last (oneDNN/AMX on
    CPU, tensor cores on CUDA; faster here for fp32 too), and bf16 casts everything but the
    read-out convs.

    Args:
        model: a network from `build_model` (any mode, any device).
        precision: auto, fp32 or bf16 (see `resolve_precision`).
        device: target device; default: where the model's parameters are.
    """
    device = torch.device(device) if device is not None else next(model.parameters()).device
    resolved = resolve_precision(precision, device, getattr(model, "arch", None))
    prepared = fold_batchnorm(copy.deepcopy(model).eval()).to(device)
    prepared = to_channels_last(prepared)
    if resolved == "bf16":
        prepared = prepared.to(dtype=torch.bfloat16)
        readouts = getattr(model, "readout_names", _READOUT_NAMES)
        for name, module in prepared.named_modules():
            if name.rsplit(".", 1)[-1] in readouts:
                module.float()
    prepared.precision = resolved
    for p in prepared.parameters():
        p.requires_grad_(False)
    return prepared


_CACHE: weakref.WeakKeyDictionary[nn.Module, tuple[tuple, ZooNetwork]] = weakref.WeakKeyDictionary()


def _cached_inference_model(model: ZooNetwork, precision: str, device: torch.device) -> ZooNetwork:
    """`prepare_inference_model`, reused while no parameter or buffer of `model` changed."""
    tensors = [*model.parameters(), *model.buffers()]
    key = (precision, str(device), tuple((id(t), t._version) for t in tensors))
    hit = _CACHE.get(model)
    if hit is not None and hit[0] == key:
        return hit[1]
    prepared = prepare_inference_model(model, precision, device)
    _CACHE[model] = (key, prepared)
    return prepared


def forget_inference_model(model: nn.Module) -> None:
    """Drop the cached inference copy of a model.

    The cache notices in-place updates through tensor versions, but fused optimizers (Adam
    with ``fused=True``) update parameters without bumping them; call this after such steps.
    """
    _CACHE.pop(model, None)


def pad_to_multiple(image: torch.Tensor, multiple: int) -> torch.Tensor:
    """Replicate-pad (B, C, H, W) at the bottom and right to multiples of `multiple`."""
    pad_h = -image.shape[-2] % multiple
    pad_w = -image.shape[-1] % multiple
    if pad_h == 0 and pad_w == 0:
        return image
    return F.pad(image, (0, pad_w, 0, pad_h), mode="replicate")


class Prediction(NamedTuple):
    """What `predict_with_optics` returns.

    Attributes:
        disparity: (B, 1, H, W) float32 disparity in px, on the input images' device.
        estimated_optics: (B, 2) (d_f px, K) of the rows whose optics were missing and
            were estimated (NaN rows: not estimated), on the CPU; None when nothing was (or
            the network takes no optics).
    """

    disparity: torch.Tensor
    estimated_optics: torch.Tensor | None = None


def takes_optics(model: nn.Module) -> bool:
    """The network reads (d_f, K) besides its images (HybridNet)."""
    return OPTICS_INPUT in getattr(model, "optional_inputs", ())


def disparity_maps(output: Any) -> list[torch.Tensor]:
    """The (B, 1, H, W) disparity maps of a network's forward output, coarse to final
    (a HybridNet returns them with its estimated optics, the paper's networks alone)."""
    return list(getattr(output, "disparities", output))


def predict(
    model: ZooNetwork,
    images: Mapping[str, torch.Tensor],
    precision: str = "auto",
    **kwargs: Any,
) -> torch.Tensor:
    """Final disparity of a network for a batch of images, in eval mode: the disparity of
    `predict_with_optics` (same arguments), (B, 1, H, W) float32 px."""
    return predict_with_optics(model, images, precision, **kwargs).disparity


def predict_with_optics(
    model: ZooNetwork,
    images: Mapping[str, torch.Tensor],
    precision: str = "auto",
    *,
    optics: torch.Tensor | None = None,
    search_range_px: float | None = None,
    estimate_optics: bool = True,
    use_stereo_hint: bool = True,
    pad_multiple: int | None = None,
    device: torch.device | str | None = None,
) -> Prediction:
    """Final disparity of a network for a batch of images, in eval mode, and the optics it
    estimated.

    Args:
        model: a network from `build_model` / `load_checkpoint` (its training mode is kept).
        images: name -> (B, 3, H, W) float in [0, 1] RGB, the names in `INPUTS[arch]`
            (extra names are ignored, but not ``optics``: it is an argument); any H, W.
        precision: auto, fp32 or bf16 (see `resolve_precision`).
        optics: for a network that takes optics (HybridNet, `takes_optics`): (B, 2)
            (d_f px, K); NaN entries (None: all) are unknown. Ignored by the others, as are
            the three run-time settings below.
        search_range_px: HybridNet's hypothesis range in input px (None: the network's
            matched range, ``config.work_max_disparity_px``).
        estimate_optics: HybridNet estimates missing optics from the triplet (False: it
            runs without the defocus evidence for those rows).
        use_stereo_hint: False runs a HybridNet built with the SGBM hint with an empty one.
        pad_multiple: pad to this multiple (replicated edges); default the network stride
            (64 for the 4-level hourglass, as in training). Any value >= 1 runs.
        device: where to run; default where the model is.

    Raises:
        InputError: missing or mis-shaped images, optics among the images, bad precision.
    """
    if isinstance(images, Mapping) and OPTICS_INPUT in images:
        raise InputError("predict: pass the optics as optics=..., not among the images")
    names = model.input_names
    tensors = split_inputs(images, names)
    out_device = tensors[0].device
    run_device = torch.device(device) if device is not None else next(model.parameters()).device
    resolved = resolve_precision(precision, run_device, getattr(model, "arch", None))
    prepared = _cached_inference_model(model, resolved, run_device)
    multiple = int(pad_multiple or getattr(model, "stride", 1))
    if multiple < 1:
        raise InputError(f"pad_multiple must be >= 1, got {pad_multiple}")
    height, width = tensors[0].shape[-2:]
    low = resolved == "bf16" and not getattr(model, "fp32_inputs", False)
    dtype = torch.bfloat16 if low else torch.float32
    batch = {
        name: pad_to_multiple(t.to(run_device, torch.float32), multiple).to(
            dtype=dtype, memory_format=torch.channels_last
        )
        for name, t in zip(names, tensors)
    }
    settings: dict[str, Any] = {}
    if takes_optics(model):
        settings = {
            "optics": None if optics is None else optics.to(run_device, torch.float32),
            "search_range_px": search_range_px,
            "estimate_optics": estimate_optics,
            "use_stereo_hint": use_stereo_hint,
        }
    with torch.inference_mode():
        output = prepared(batch, **settings)
    disparity = disparity_maps(output)[-1][..., :height, :width]
    estimated = getattr(output, "estimated_optics", None)
    return Prediction(
        disparity.float().contiguous().to(out_device),
        None if estimated is None else estimated.cpu(),
    )
