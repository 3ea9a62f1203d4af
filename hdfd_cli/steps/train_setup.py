"""What a run starts with: its processes (:func:`setup_distributed`), precision, seeds, the
network's read-out initialisation and BatchNorm mode, the optimizer and its schedule, and
the :class:`~hdfd_cli.steps.train_state.TrainRun` that holds them (:func:`new_run`).
"""

from __future__ import annotations

import math
import os
import random
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from hdfd_cli.errors import InputError
from hdfd_cli.methods.model import resolve_device
from hdfd_cli.models import resolve_precision
from hdfd_cli.models.inference import disparity_maps, to_channels_last
from hdfd_cli.models.names import bf16_verified_archs
from hdfd_cli.steps.patches import EpochSampler, PatchDataset
from hdfd_cli.steps.train_config import DistContext, TrainConfig
from hdfd_cli.steps.train_state import TrainRun


def setup_distributed(device: str = "auto") -> DistContext:
    """Join the torchrun process group when ``WORLD_SIZE`` > 1, else a one-process context.

    The backend is NCCL for CUDA and gloo for CPU; each process uses ``cuda:LOCAL_RANK``.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    resolved = resolve_device(device, local_rank)
    if resolved.type == "cuda":
        torch.cuda.set_device(resolved)
        torch.backends.cudnn.benchmark = True  # fixed patch sizes: pick the fastest kernels
    owns = world_size > 1 and not dist.is_initialized()
    if owns:
        dist.init_process_group("nccl" if resolved.type == "cuda" else "gloo")
    return DistContext(rank, world_size, local_rank, resolved, owns)


def resolve_train_precision(precision: str, device: torch.device, arch: str | None = None) -> str:
    """``fp32``, ``bf16`` or ``fp16`` for a device (auto: see module docstring; an arch whose
    bf16 output is not verified against fp32 trains in fp32 under ``auto``).

    Raises:
        InputError: fp16 on CPU, or bf16 on a CUDA device without bf16 support.
    """
    if precision == "fp16":
        if device.type != "cuda":
            raise InputError("fp16 training needs CUDA; use --precision bf16 or fp32 on CPU")
        return "fp16"
    if precision == "auto" and arch not in bf16_verified_archs():
        return "fp32"
    if device.type == "cuda" and precision in ("auto", "bf16"):
        if torch.cuda.is_bf16_supported():
            return "bf16"
        if precision == "bf16":
            raise InputError(f"{torch.cuda.get_device_name(device)} has no bf16 support")
        return "fp16"
    return resolve_precision(precision, device, arch)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (legacy global RNG, for third-party code)
    torch.manual_seed(seed)


def make_schedule(config: TrainConfig, total_steps: int):
    """lr multiplier of step s (0-based): linear warm-up, then constant or cosine to 0."""
    warmup = config.warmup_steps

    def factor(step: int) -> float:
        if warmup and step < warmup:
            return (step + 1) / warmup
        if config.lr_schedule == "cosine":
            progress = (step - warmup) / max(total_steps - warmup, 1)
            return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
        return 1.0

    return factor


def make_optimizer(
    model: nn.Module, config: TrainConfig, total_steps: int
) -> tuple[torch.optim.Adam, torch.optim.lr_scheduler.LambdaLR]:
    """Adam with coupled L2 weight decay (MXNet's wd) on every parameter, and its schedule.

    The fused Adam kernel is used on CPU and CUDA (6× faster than the per-tensor loop on
    CPU for these networks' ~700 parameter tensors; same update rule).
    """
    fused = all(
        p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in model.parameters()
    )
    optimizer = torch.optim.Adam(
        model.parameters(),
        lr=config.lr,
        betas=tuple(config.betas),
        weight_decay=config.weight_decay,
        fused=fused,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, make_schedule(config, total_steps))
    return optimizer, scheduler


READOUT_NAMES = ("head", "out")
"""Names of the 1-channel read-out convs of the networks (stack heads, final conv)."""


def _readout_convs(model: nn.Module) -> list[tuple[str, nn.Conv2d]]:
    return [
        (name, m)
        for name, m in model.named_modules()
        if name.rsplit(".", 1)[-1] in READOUT_NAMES
        and isinstance(m, nn.Conv2d)
        and m.out_channels == 1
        and m.bias is not None
    ]


@torch.no_grad()
def init_readouts_to_mean(
    model: nn.Module, mean_disparity_px: float, image_hw: tuple[int, int]
) -> bool:
    """Start every output at the training set's mean disparity (zero read-out weights).

    He-initialised read-outs make an untrained network's outputs noise of tens to
    thousands of px, and Adam at lr 1e-3 needs many hundred steps just to bring them to
    the disparity scale. With zero read-out weights every output is a constant set by its
    bias; one probe forward pass measures each output's scale per unit bias (×4 for the
    quarter-resolution heads) and the biases are set so every output is exactly the mean.

    Returns:
        True when done; False (weights untouched) when the network has no recognisable
        read-outs or the probe does not give constant outputs.
    """
    readouts = _readout_convs(model)
    if not readouts:
        return False
    saved = [(conv.weight.clone(), conv.bias.clone()) for _, conv in readouts]
    for _, conv in readouts:
        conv.weight.zero_()
        conv.bias.fill_(1.0)
    scales = _probe_output_scales(model, image_hw)
    if scales is None:
        for (_, conv), (weight, bias) in zip(readouts, saved):
            conv.weight.copy_(weight)
            conv.bias.copy_(bias)
        return False
    for name, conv in readouts:
        conv.bias.fill_(mean_disparity_px / scales["head" if name.endswith("head") else "out"])
    return True


def _probe_output_scales(model: nn.Module, image_hw: tuple[int, int]) -> dict | None:
    """Output per unit read-out bias, {"head": s, "out": s}, when all outputs are constant."""
    was_training = model.training
    model.eval()
    generator = torch.Generator().manual_seed(0)
    probe = {name: torch.rand(1, 3, *image_hw, generator=generator) for name in model.input_names}
    outputs = disparity_maps(model(probe))
    model.train(was_training)
    values = [float(out.flatten()[0]) for out in outputs]
    constant = all(torch.allclose(out, torch.full_like(out, v)) for out, v in zip(outputs, values))
    heads = set(values[:-1])
    if not constant or len(heads) > 1 or min(values) <= 0:
        return None
    return {"head": heads.pop() if heads else 1.0, "out": values[-1]}


def _apply_batch_norm_mode(model: nn.Module, mode: str, ctx: DistContext) -> nn.Module:
    """Frozen: BN layers in eval mode (running statistics); sync: SyncBatchNorm (CUDA DDP).

    Raises:
        InputError: sync asked for on CPU (torch's SyncBatchNorm runs on GPUs only).
    """
    if mode == "frozen":
        for module in model.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.eval()
    elif mode == "sync":
        if ctx.device.type != "cuda":
            raise InputError("--batch-norm sync needs CUDA (torch's SyncBatchNorm is GPU-only)")
        if ctx.world_size > 1:
            converted = nn.SyncBatchNorm.convert_sync_batchnorm(model)
            for name in ("arch", "preset", "stride", "input_names", "config"):
                if hasattr(model, name):
                    setattr(converted, name, getattr(model, name))
            model = converted
    return model


def check_batch_norm_batch(config: TrainConfig, stride: int) -> None:
    """Refuse a batch whose deepest feature map gives BatchNorm one value per channel.

    At the network's coarsest level (1/``stride`` of the patch) a batch holds
    ``batch_size · (H/stride) · (W/stride)`` values per channel; training-mode BatchNorm
    needs at least 2.

    Raises:
        InputError: fewer than 2 values (with ``batch_norm`` ``batch`` or ``sync``).
    """
    cells = (config.patch_height // stride) * (config.patch_width // stride)
    if config.batch_norm != "frozen" and config.batch_size * max(cells, 1) < 2:
        raise InputError(
            f"batch size {config.batch_size} with {config.patch_width}x{config.patch_height} "
            f"patches leaves BatchNorm one value per channel at the network's 1/{stride} "
            "level; use --batch-size 2 or more, a larger --patch, or --batch-norm frozen"
        )


def new_run(
    config: TrainConfig,
    ctx: DistContext,
    run_dir: Path,
    model: nn.Module,
    dataset: PatchDataset,
    sampler: EpochSampler,
) -> TrainRun:
    model = model.to(ctx.device)
    precision = resolve_train_precision(config.precision, ctx.device, getattr(model, "arch", None))
    if precision != "fp32":  # 4-D weights channels_last, 5-D (Conv3d) channels_last_3d
        model = to_channels_last(model)
    model = _apply_batch_norm_mode(model, config.batch_norm, ctx)
    net: nn.Module = model
    if ctx.world_size > 1:
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        net = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    steps_per_epoch = len(sampler) // config.batch_size
    if steps_per_epoch == 0:
        raise InputError(
            f"{len(dataset)} training patches are fewer than one batch of "
            f"{config.batch_size} per process × {ctx.world_size} processes"
        )
    total = config.steps or config.epochs * steps_per_epoch
    optimizer, scheduler = make_optimizer(model, config, total)
    scaler = torch.amp.GradScaler("cuda", enabled=precision == "fp16")
    return TrainRun(
        config,
        ctx,
        run_dir,
        model,
        net,
        optimizer,
        scheduler,
        scaler,
        precision,
        steps_per_epoch,
        total,
    )
