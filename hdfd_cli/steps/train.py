"""Training: the paper's recipe over grid patches, resumable runs, mixed precision, DDP.

Recipe (paper Sec. 5, research note networks.md §1.3):

* **Loss.** Mean absolute error, over the pixels with ground truth, of the final output and
  of every intermediate output, all in full-resolution px (the networks upsample their
  quarter-resolution outputs ×4 in size and value), summed with equal weights (1 each).
* **Optimizer.** Adam, lr 0.001, betas (0.9, 0.999), weight decay 0.002 as MXNet's ``wd``:
  coupled L2 (λ·w added to the gradient, ``torch.optim.Adam(weight_decay=…)``, not AdamW),
  on every parameter. Optional schedule: ``constant`` (default) or ``cosine`` to the last
  step, each with optional linear warm-up.
* **Data.** See :mod:`hdfd_cli.steps.patches` (512×256 patches with stride 64; vertical flips
  always, horizontal flips for ``dfd`` only).
* **Validation.** On the test split (or, with ``holdout``, on training triplets set aside by
  seed, so that ``best.pt`` is chosen without looking at the test split), whole images
  through :func:`hdfd_cli.models.predict` (padded to the network stride), scored with
  :mod:`hdfd_cli.steps.metrics` like ``hdfd evaluate``: >1/>3/>5 px (%) and MAE (px), per-image
  averaging (pooled MAE also logged).
  Before the first step the run also scores itself and the mean-disparity predictor (the
  training set's mean ground truth everywhere), as references.

Run folder: ``config.json``, ``metrics.jsonl`` (one JSON object per line: ``kind`` is
``baseline``, ``step`` or ``epoch``), ``last.pt`` (model, optimizer, scheduler, grad scaler,
epoch/step, RNG states) and ``best.pt`` (lowest validation MAE, else lowest epoch loss).

Resume is exact: the patch order is a function of (seed, epoch) and the flips of
(seed, epoch, index), so a resumed run re-creates the sampler, skips the batches already
done in the current epoch and continues bit for bit (on CPU) where an uninterrupted run
would be.

Devices and precision: ``auto`` uses CUDA when available; bf16 autocast with channels_last
on CUDA and on CPUs with AMX/AVX512-BF16 for an arch whose bf16 output is verified against
fp32 (`names.bf16_verified_archs`), fp32 elsewhere; fp16 (CUDA only) adds a grad scaler.
Under ``torchrun`` every process trains on its shard of each epoch
(:class:`~hdfd_cli.steps.patches.EpochSampler`, a DistributedSampler) with DistributedDataParallel
(gloo on CPU, NCCL on CUDA); ``batch_size`` is per process; only rank 0 writes files and shows
progress.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import random
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from hdfd_cli import __version__
from hdfd_cli.choices import BN_MODES, LR_SCHEDULES, READOUT_INITS
from hdfd_cli.errors import HdfdError, InputError
from hdfd_cli.io import atomic_path, find_triplets, read_json, write_json
from hdfd_cli.lock import folder_lock, remove_orphans
from hdfd_cli.methods.model import resolve_device
from hdfd_cli.models import (
    INPUTS,
    build_model,
    config_to_dict,
    predict,
    preset_config,
    resolve_precision,
)
from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint, warm_start
from hdfd_cli.models.inference import (
    disparity_maps,
    forget_inference_model,
    takes_optics,
    to_channels_last,
)
from hdfd_cli.models.names import ARCH_SPECS, bf16_verified_archs, default_preset
from hdfd_cli.models.names import TRAIN_PRECISIONS as TRAIN_PRECISIONS
from hdfd_cli.steps.camera_effects import CameraEffects
from hdfd_cli.steps.metrics import image_errors, summarize
from hdfd_cli.steps.patches import (
    DISPARITY_KEY,
    OPTICS_KEY,
    EpochSampler,
    PatchDataset,
    TripletStore,
    check_patch_size,
    flip_policy,
)

logger = logging.getLogger(__name__)

RUN_FILES = ("config.json", "metrics.jsonl", "last.pt", "best.pt")
# Fields that may change when a run is resumed; every other field must match config.json.
RESUMABLE_CHANGES = frozenset(
    {
        "epochs",
        "steps",
        "workers",
        "device",
        "val_every",
        "val_limit",
        "log_every",
        "save_every",
        "cache_gib",
        "max_minutes",
        "init_from",
    }
)
"""Settings a resume may change. ``init_from`` is ignored on resume (last.pt holds the
weights), so a run restored on another machine, where the checkpoint it started from lives
under another path, resumes too."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written to ``config.json``).

    Attributes:
        arch, preset: network (``hdfd_cli.models.ARCHS`` / ``PRESETS``).
        epochs: passes over the training patches (ignored when ``steps`` is set).
        steps: total optimizer steps (overrides ``epochs``).
        batch_size: patches per step and process.
        patch_width, patch_height, patch_stride: patch grid, px.
        lr, betas, weight_decay: Adam (coupled L2 weight decay, as MXNet's wd).
        lr_schedule: ``constant`` or ``cosine``; warmup_steps: linear warm-up steps.
        hflip: horizontal flips (None: on for dfd only); vflip: vertical flips.
        workers: DataLoader worker processes.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
        precision: ``auto``, ``fp32``, ``bf16`` or ``fp16`` (CUDA only).
        seed: seeds initialisation, patch order and flips.
        val_every: validate every N epochs (0: only at the end); val_limit: first N test images.
        holdout: set this many training triplets aside (drawn by ``seed``) and validate on
            them instead of the test split (0: validate on the test split and ``val_data``).
        log_every: write a step record every N steps; save_every: also save last.pt every N
            steps (0: only after each epoch).
        cache_gib: keep decoded triplets in memory up to this size.
        batch_norm: ``batch`` (statistics of each process's batch, the default), ``sync``
            (SyncBatchNorm across processes; CUDA under torchrun) or ``frozen`` (running
            statistics, only the affine parameters train; per-sample independent, so
            results do not depend on how a batch is split across processes).
        readout_init: ``mean`` (read-out convs start at zero weights and a bias giving the
            training set's mean disparity, see :func:`init_readouts_to_mean`) or ``he`` (the
            networks' own He initialisation everywhere).
        max_minutes: stop (validate, save) after the first step that ends this many minutes
            after training started; ``--resume`` continues to ``steps``/``epochs`` later.
        scale_min, scale_max: scale and crop augmentation (:mod:`hdfd_cli.steps.patches`): each
            patch is a random crop resized by a factor drawn from [scale_min, scale_max]
            (None: the fixed patch grid, the paper's recipe).
        init_from: checkpoint of the same arch to start from instead of a fresh
            initialisation (`checkpoint.warm_start`: equal tensors copied, layers that gained
            inputs widened with zeros); ignored on resume, where last.pt holds the weights.
        model_options: config fields of the network replaced in its preset (e.g.
            ``{"stereo_hint": False}``, ``{"evidence_dropout": 0.5}``).
        camera_effects: probability of each real-camera effect per patch (wrong optics,
            exposure mismatch, misregistration, blur absent; `hdfd_cli.steps.camera_effects`);
            0 trains on the rendered triplets as they are.
    """

    arch: str = "fusion"
    preset: str | None = None
    epochs: int = 10
    steps: int | None = None
    batch_size: int = 4
    patch_width: int = 512
    patch_height: int = 256
    patch_stride: int = 64
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.002
    lr_schedule: str = "constant"
    warmup_steps: int = 0
    hflip: bool | None = None
    vflip: bool = True
    workers: int = 2
    device: str = "auto"
    precision: str = "auto"
    seed: int = 0
    val_every: int = 1
    val_limit: int | None = None
    holdout: int = 0
    log_every: int = 10
    save_every: int = 500
    cache_gib: float = 8.0
    batch_norm: str = "batch"
    readout_init: str = "mean"
    max_minutes: float | None = None
    scale_min: float | None = None
    scale_max: float = 1.0
    init_from: str | None = None
    model_options: dict[str, Any] = field(default_factory=dict)
    camera_effects: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.camera_effects <= 1.0:
            raise InputError(f"camera effects rate must be in [0, 1], got {self.camera_effects}")
        positive = {
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "patch_stride": self.patch_stride,
            "log_every": self.log_every,
        }
        for name, value in positive.items():
            if value < 1:
                raise InputError(f"{name} must be >= 1, got {value}")
        if self.holdout < 0:
            raise InputError(f"holdout must be >= 0, got {self.holdout}")
        if self.steps is not None and self.steps < 1:
            raise InputError(f"steps must be >= 1, got {self.steps}")
        if self.scale_min is not None and not 0.1 <= self.scale_min <= self.scale_max <= 4.0:
            raise InputError(
                f"scale range must satisfy 0.1 <= min <= max <= 4, got "
                f"{self.scale_min}…{self.scale_max}"
            )
        if self.arch in ARCH_SPECS:
            if self.preset is None:
                object.__setattr__(self, "preset", default_preset(self.arch))
            presets = ARCH_SPECS[self.arch].presets
            if self.preset not in presets:
                raise InputError(
                    f"unknown preset {self.preset!r} for {self.arch}; choose from "
                    f"{', '.join(presets)}"
                )
            try:
                preset_config(self.preset, self.arch, **self.model_options)
            except (TypeError, ValueError) as err:
                raise InputError(f"model options {self.model_options}: {err}") from None
        choices = (
            ("precision", self.precision, TRAIN_PRECISIONS),
            ("lr schedule", self.lr_schedule, LR_SCHEDULES),
            ("read-out init", self.readout_init, READOUT_INITS),
            ("batch-norm mode", self.batch_norm, BN_MODES),
            ("arch", self.arch, tuple(INPUTS)),
        )
        for label, value, options in choices:
            if value not in options:
                raise InputError(f"unknown {label} {value!r}; choose from {', '.join(options)}")

    @property
    def patch_hw(self) -> tuple[int, int]:
        """Patch (height, width), px."""
        return self.patch_height, self.patch_width


@dataclass(frozen=True)
class DistContext:
    """Where this process trains: rank and world size (1 without torchrun) and its device."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        """True on rank 0, the only process that writes files and shows progress."""
        return self.rank == 0


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or already finished) run reports."""

    run_dir: Path
    steps: int
    epochs: float
    best_checkpoint: Path
    last_checkpoint: Path
    val: dict[str, Any] | None
    start_val: dict[str, Any] | None
    mean_baseline: dict[str, Any] | None
    train_loss: float | None
    patches_per_s: float | None


@dataclass
class _Run:
    """Mutable state of a run in progress (everything last.pt restores)."""

    config: TrainConfig
    ctx: DistContext
    run_dir: Path
    model: nn.Module
    net: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    precision: str
    steps_per_epoch: int
    total_steps: int
    step: int = 0
    best_score: float = math.inf
    epoch_loss_sum: float = 0.0
    epoch_loss_steps: int = 0
    patches_per_s: float | None = None
    saved_step: int | None = None
    deadline: float = math.inf
    history: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- setup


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


def split_data(
    paths: Iterable[str | os.PathLike[str]], val_paths: Iterable[str | os.PathLike[str]] = ()
) -> tuple[list[Path], list[Path]]:
    """Training and test triplet folders.

    A dataset folder (``train/`` and/or ``test/`` inside) contributes its train split to
    training and its test split to validation; any other path (triplet folders, folders of
    triplets) goes to training. ``val_paths`` add test triplets.

    Raises:
        InputError: a path holds no triplet, or there is nothing to train on.
    """
    train_dirs: list[Path] = []
    test_dirs: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if (path / "train").is_dir() or (path / "test").is_dir():
            train_dirs += find_triplets([path], split="train")
            if (path / "test").is_dir():
                test_dirs += find_triplets([path], split="test")
        else:
            train_dirs += find_triplets([path])
    val_paths = list(val_paths)
    if val_paths:
        test_dirs += find_triplets(val_paths)
    if not train_dirs:
        raise InputError("no training triplets given (empty dataset)")
    return sorted(set(train_dirs)), sorted(set(test_dirs))


def hold_out(train_dirs: Sequence[Path], count: int, seed: int) -> tuple[list[Path], list[Path]]:
    """Split ``count`` validation triplets off the training triplets, drawn by ``seed``.

    The draw depends only on (sorted folders, count, seed), so a resumed run holds out the
    same triplets.

    Returns:
        (remaining training folders, held-out folders), each sorted.

    Raises:
        InputError: ``count`` leaves no training triplet.
    """
    if count >= len(train_dirs):
        raise InputError(
            f"--holdout {count} leaves no training triplet (there are {len(train_dirs)})"
        )
    rng = np.random.default_rng([seed, count])
    chosen = set(rng.choice(len(train_dirs), size=count, replace=False).tolist())
    kept = [p for i, p in enumerate(train_dirs) if i not in chosen]
    held = [p for i, p in enumerate(train_dirs) if i in chosen]
    return kept, held


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (legacy global RNG, for third-party code)
    torch.manual_seed(seed)


def _make_schedule(config: TrainConfig, total_steps: int):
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
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _make_schedule(config, total_steps))
    return optimizer, scheduler


# ----------------------------------------------------------------------------- steps


def multi_output_loss(
    outputs: Sequence[torch.Tensor], disparity_px: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum over outputs of the masked MAE against the ground truth (equal weights).

    Args:
        outputs: (B, 1, H, W) disparity maps, px (intermediate..., final).
        disparity_px: (B, 1, H, W) ground truth, px; NaN/inf = no ground truth.

    Returns:
        (loss, final_mae): scalar fp32 tensors; final_mae is detached. A batch without any
        ground truth gives 0 (no gradient), not NaN.
    """
    mask = torch.isfinite(disparity_px)
    target = torch.where(mask, disparity_px, torch.zeros_like(disparity_px))
    weight = mask.float()
    count = weight.sum().clamp(min=1.0)
    terms = [((out.float() - target).abs() * weight).sum() / count for out in outputs]
    return torch.stack(terms).sum(), terms[-1].detach()


def network_inputs(model: nn.Module, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The images a network reads."""
    return {name: tensors[name] for name in model.input_names if name in tensors}


def network_optics(model: nn.Module, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``{"optics": (B, 2)}`` for a network that takes optics, when the batch has them."""
    if takes_optics(model) and OPTICS_KEY in tensors:
        return {"optics": tensors[OPTICS_KEY]}
    return {}


def _to_device(batch: dict[str, torch.Tensor], run: _Run) -> dict[str, torch.Tensor]:
    fmt = torch.channels_last if run.precision != "fp32" else torch.contiguous_format
    device = run.ctx.device
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    return {
        k: v if v.dim() != 4 or k == DISPARITY_KEY else v.contiguous(memory_format=fmt)
        for k, v in out.items()
    }


def _global_mean(value: torch.Tensor, ctx: DistContext) -> float:
    """Mean over processes of a scalar (the value itself without torchrun)."""
    if ctx.world_size > 1:
        value = value.detach().clone()
        dist.all_reduce(value, op=dist.ReduceOp.SUM)
        value /= ctx.world_size
    return float(value)


def train_step(run: _Run, batch: dict[str, torch.Tensor]) -> tuple[float, float]:
    """One optimizer step on a batch; returns (loss, final-output MAE), averaged over ranks.

    Raises:
        HdfdError: the loss is NaN or inf (nothing is updated; last.pt stays as it was).
    """
    batch = _to_device(batch, run)
    images = network_inputs(run.model, batch)
    device_type = run.ctx.device.type
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(run.precision)
    autocast = (
        torch.autocast(device_type, dtype=dtype) if dtype is not None else contextlib.nullcontext()
    )
    with autocast:
        outputs = disparity_maps(run.net(images, **network_optics(run.model, batch)))
    loss, final_mae = multi_output_loss(outputs, batch[DISPARITY_KEY])
    losses = torch.stack([loss.detach(), final_mae])
    if run.ctx.world_size > 1:
        dist.all_reduce(losses, op=dist.ReduceOp.SUM)
        losses /= run.ctx.world_size
    loss_value, mae_value = (float(v) for v in losses)
    if not math.isfinite(loss_value):
        last = run.run_dir / "last.pt"
        kept = f"last good checkpoint {last} kept" if last.exists() else "no checkpoint yet"
        raise HdfdError(
            f"{run.run_dir}: loss is {loss_value} at step {run.step + 1}; training stopped, "
            f"{kept} (try --precision fp32 or a lower --lr)"
        )
    run.optimizer.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    run.scaler.step(run.optimizer)
    run.scaler.update()
    run.scheduler.step()
    return loss_value, mae_value


def train_one_epoch(run: _Run, loader: DataLoader, bar: Any) -> None:
    """Steps over one epoch's loader until it ends or the run reaches its last step.

    Writes a ``step`` record every ``log_every`` steps and last.pt every ``save_every``
    steps (except at an epoch's end, where :func:`train` saves after validating).
    """
    config = run.config
    patches_per_step = config.batch_size * run.ctx.world_size
    tick = time.perf_counter()
    for batch in loader:
        lr = run.optimizer.param_groups[0]["lr"]
        loss, final_mae = train_step(run, batch)
        run.step += 1
        run.epoch_loss_sum += loss
        run.epoch_loss_steps += 1
        now = time.perf_counter()
        rate = patches_per_step / max(now - tick, 1e-9)
        tick = now
        run.patches_per_s = (
            rate if run.patches_per_s is None else (0.9 * run.patches_per_s + 0.1 * rate)
        )
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}", lr=f"{lr:.2e}", patches_s=f"{run.patches_per_s:.2f}")
        if run.step % config.log_every == 0:
            _log(
                run,
                {
                    "kind": "step",
                    "step": run.step,
                    "epoch": _epoch_float(run),
                    "loss": loss,
                    "final_mae_px": final_mae,
                    "lr": lr,
                    "patches_per_s": rate,
                },
            )
        at_epoch_end = run.step % run.steps_per_epoch == 0
        if (
            config.save_every
            and run.step % config.save_every == 0
            and not at_epoch_end
            and run.step < run.total_steps
        ):
            save(run, run.run_dir / "last.pt")
        if run.step < run.total_steps and _time_is_up(run, now):
            run.total_steps = run.step
        if run.step >= run.total_steps:
            break


def _time_is_up(run: _Run, now: float) -> bool:
    """True once ``max_minutes`` has passed (rank 0's clock decides for every process)."""
    if run.config.max_minutes is None:
        return False
    flag = torch.tensor([float(now >= run.deadline)])
    if run.ctx.world_size > 1:
        flag = flag.to(run.ctx.device)
        dist.broadcast(flag, src=0)
    up = bool(flag.item())
    if up and run.ctx.is_main:
        logger.info("time limit of %g min reached at step %d", run.config.max_minutes, run.step)
    return up


def _epoch_float(run: _Run) -> float:
    return round(run.step / run.steps_per_epoch, 6)


# ----------------------------------------------------------------------------- validation


def _shard(indices: Sequence[int], ctx: DistContext) -> list[int]:
    return list(indices)[ctx.rank :: ctx.world_size]


def _gather(items: list[Any], ctx: DistContext) -> list[Any]:
    """All processes' lists, concatenated (in rank order)."""
    if ctx.world_size == 1:
        return items
    gathered: list[list[Any]] = [[] for _ in range(ctx.world_size)]
    dist.all_gather_object(gathered, items)
    return [item for part in gathered for item in part]


def _summary_dict(per_image: list) -> dict[str, Any]:
    """metrics.Summary (per-image averaging) plus the pooled MAE, as JSON-ready numbers."""
    image = summarize(per_image, averaging="image")
    pixel = summarize(per_image, averaging="pixel")
    bad = dict(zip(("bad1_percent", "bad3_percent", "bad5_percent"), image.bad_percent))
    return {
        "mae_px": image.mae_px,
        **bad,
        "pooled_mae_px": pixel.mae_px,
        "images": image.images,
        "valid_pixels": image.valid_pixels,
        "averaging": "image",
    }


def validate(
    model: nn.Module,
    store: TripletStore,
    precision: str,
    ctx: DistContext,
    limit: int | None = None,
) -> dict[str, Any]:
    """Score a network on whole test images, like ``hdfd evaluate``.

    Args:
        model: the (unwrapped) network; its training mode is kept.
        store: test triplets (with ground truth).
        precision: ``fp32`` or ``bf16`` for :func:`hdfd_cli.models.predict`.
        ctx: processes share the images and gather the per-image errors.
        limit: only the first ``limit`` images.

    Returns:
        mae_px, bad1/3/5_percent (per-image averaging), pooled_mae_px, images, valid_pixels.
    """
    count = len(store) if limit is None else min(limit, len(store))
    forget_inference_model(model)  # fused Adam steps leave the tensor versions unchanged
    per_image = []
    for index in _shard(range(count), ctx):
        tensors = store.tensors(index)
        images = network_inputs(model, tensors)
        estimate = predict(
            model, images, precision=precision, device=ctx.device, **network_optics(model, tensors)
        )
        per_image.append(image_errors(estimate[0, 0].numpy(), tensors[DISPARITY_KEY][0, 0].numpy()))
    return _summary_dict(_gather(per_image, ctx))


def mean_disparity(store: TripletStore) -> float:
    """Mean ground-truth disparity over every valid pixel of a store, px."""
    total, pixels = 0.0, 0
    for index in range(len(store)):
        gt = store.arrays(index)[DISPARITY_KEY]
        valid = gt[np.isfinite(gt)]
        total += float(valid.sum(dtype=np.float64))
        pixels += valid.size
    return total / max(pixels, 1)


def mean_disparity_baseline(
    train_store: TripletStore,
    test_store: TripletStore,
    ctx: DistContext,
    limit: int | None = None,
) -> dict[str, Any]:
    """Metrics of predicting the training set's mean ground-truth disparity everywhere."""
    mean_px = mean_disparity(train_store)
    count = len(test_store) if limit is None else min(limit, len(test_store))
    per_image = []
    for index in _shard(range(count), ctx):
        gt = test_store.arrays(index)[DISPARITY_KEY][0]
        per_image.append(image_errors(np.full_like(gt, mean_px), gt))
    return {"mean_disparity_px": mean_px, **_summary_dict(_gather(per_image, ctx))}


# ----------------------------------------------------------------------------- run folder


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()  # noqa: NPY002
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))  # noqa: NPY002
    kind, internal, gauss = state["python"]
    random.setstate((kind, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _train_state(run: _Run) -> dict[str, Any]:
    return {
        "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict(),
        "scaler": run.scaler.state_dict(),
        "step": run.step,
        "epoch": _epoch_float(run),
        "best_score": run.best_score,
        "epoch_loss_sum": run.epoch_loss_sum,
        "epoch_loss_steps": run.epoch_loss_steps,
        "rng": _rng_state(),
        "history": json.dumps(run.history),
        "train_config": json.dumps(dataclasses.asdict(run.config)),
    }


def save(
    run: _Run, path: Path, metrics: dict[str, Any] | None = None, with_train_state: bool = True
) -> Path:
    """Write a checkpoint of the run (rank 0 only; other ranks return at once)."""
    if not run.ctx.is_main:
        return path
    save_checkpoint(
        path,
        run.model,
        run.config.arch,
        run.model.config,
        metrics=metrics,
        train_state=_train_state(run) if with_train_state else None,
    )
    if with_train_state:
        run.saved_step = run.step
    return path


def _restore(run: _Run, path: Path) -> None:
    """Load last.pt into the run (model, optimizer, scheduler, scaler, counters, RNG)."""
    loaded, info = load_checkpoint(path, map_location=run.ctx.device)
    state = info.get("train_state")
    if not state:
        raise InputError(f"{path}: checkpoint has no training state; cannot resume from it")
    run.model.load_state_dict(loaded.state_dict())
    run.optimizer.load_state_dict(state["optimizer"])
    run.scheduler.load_state_dict(state["scheduler"])
    run.scaler.load_state_dict(state["scaler"])
    run.step = int(state["step"])
    run.best_score = float(state["best_score"])
    run.epoch_loss_sum = float(state["epoch_loss_sum"])
    run.epoch_loss_steps = int(state["epoch_loss_steps"])
    run.history = json.loads(state["history"])
    _set_rng_state(state["rng"])


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _log(run: _Run, record: dict[str, Any]) -> None:
    """Append one record to metrics.jsonl (rank 0)."""
    if run.ctx.is_main:
        with open(run.run_dir / "metrics.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(_json_safe(record), sort_keys=True) + "\n")


def _truncate_metrics(run_dir: Path, step: int) -> None:
    """Drop metrics.jsonl records written after ``step`` (by an interrupted run)."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    records = [(line, _parse_record(line)) for line in lines if line.strip()]
    torn = sum(record is None for _, record in records)
    if torn:
        logger.warning(
            "%s: dropped %d damaged line(s) (torn by a crash or a full disk)", path, torn
        )
    keep = [line for line, record in records if record is not None and _record_step(record) <= step]
    with atomic_path(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in keep), encoding="utf-8")


def _parse_record(line: str) -> dict[str, Any] | None:
    """One metrics.jsonl record, or None when the line is not a JSON object (torn)."""
    try:
        record = json.loads(line)
    except (ValueError, RecursionError):
        return None
    return record if isinstance(record, dict) else None


def _record_step(record: dict[str, Any]) -> float:
    step = record.get("step", 0)
    return step if isinstance(step, int | float) and not isinstance(step, bool) else math.inf


def _saved_train_config(run_dir: Path) -> dict[str, Any]:
    """The ``train`` settings of the run in ``run_dir``: config.json, else last.pt's copy.

    A damaged config.json (torn by a crash or a full disk; it is rewritten on resume) falls
    back to the settings stored in last.pt.

    Raises:
        InputError: neither holds readable settings.
    """
    path = run_dir / "config.json"
    try:
        saved = read_json(path).get("train")
        if isinstance(saved, dict):
            return saved
        problem = "has no train settings"
    except HdfdError as err:
        problem = str(err).removeprefix(f"{path}: ")
    except AttributeError:
        problem = "is not a JSON object"
    try:
        _, info = load_checkpoint(run_dir / "last.pt")
        saved = json.loads(info["train_state"]["train_config"])
    except (HdfdError, KeyError, TypeError, ValueError):
        raise InputError(
            f"{path}: {problem}, and last.pt holds no readable settings; "
            "cannot resume (use --overwrite to start again)"
        ) from None
    logger.warning(
        "%s: %s; using the settings saved in last.pt (config.json is rewritten)", path, problem
    )
    return saved


def _prepare_run_dir(
    run_dir: Path, config: TrainConfig, resume: bool, overwrite: bool, ctx: DistContext
) -> bool:
    """Check or clear the run folder; True when last.pt should be resumed from."""
    last = run_dir / "last.pt"
    if resume and last.exists():
        saved = _saved_train_config(run_dir)
        current = json.loads(json.dumps(dataclasses.asdict(config)))
        # A key the saved config lacks is an option added since that run: it ran with the
        # option's default, so only a non-default value counts as a change.
        defaults = json.loads(json.dumps(dataclasses.asdict(TrainConfig(arch=config.arch))))
        changed = sorted(
            k
            for k in current
            if k not in RESUMABLE_CHANGES and saved.get(k, defaults.get(k)) != current[k]
        )
        if changed:
            raise InputError(
                f"{run_dir}: cannot resume with changed {', '.join(changed)} "
                "(see config.json); use a new --out or --overwrite"
            )
        return True
    if any((run_dir / name).exists() for name in RUN_FILES) and not (overwrite or resume):
        raise InputError(
            f"{run_dir}: run folder already holds a run; pass --resume to "
            "continue it or --overwrite to start again"
        )
    if ctx.is_main and (overwrite or resume):  # resume without last.pt: a fresh start
        for name in RUN_FILES:
            (run_dir / name).unlink(missing_ok=True)
    return False


# ----------------------------------------------------------------------------- entry


def _build_data(data, val_data, config: TrainConfig, stride: int):
    train_dirs, test_dirs = split_data(data, val_data)
    if config.holdout:
        train_dirs, test_dirs = hold_out(train_dirs, config.holdout, config.seed)
    names = INPUTS[config.arch]
    optics = OPTICS_KEY in ARCH_SPECS[config.arch].optional_inputs
    flips = flip_policy(names, config.hflip, config.vflip)
    check_patch_size(config.patch_hw, config.patch_stride, stride)
    budget = int(config.cache_gib * 2**30)
    train_store = TripletStore(train_dirs, names, budget, optics)
    scale_range = None if config.scale_min is None else (config.scale_min, config.scale_max)
    camera = CameraEffects(config.camera_effects) if config.camera_effects > 0 else None
    dataset = PatchDataset(
        train_store, config.patch_hw, config.patch_stride, flips, config.seed, scale_range, camera
    )
    test_store = TripletStore(test_dirs, names, budget, optics) if test_dirs else None
    return dataset, test_store


def _make_loader(dataset: PatchDataset, run: _Run, sampler: EpochSampler) -> DataLoader:
    epoch = run.step // run.steps_per_epoch
    sampler.set_epoch(epoch)
    sampler.set_skip((run.step % run.steps_per_epoch) * run.config.batch_size)
    generator = torch.Generator().manual_seed(run.config.seed + epoch)
    workers = run.config.workers
    return DataLoader(
        dataset,
        batch_size=run.config.batch_size,
        sampler=sampler,
        num_workers=workers,
        drop_last=True,
        generator=generator,
        pin_memory=run.ctx.device.type == "cuda",
        persistent_workers=False,
        prefetch_factor=2 if workers else None,
    )


def _new_run(
    config: TrainConfig,
    ctx: DistContext,
    run_dir: Path,
    model: nn.Module,
    dataset: PatchDataset,
    sampler: EpochSampler,
) -> _Run:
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
    return _Run(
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


def _write_config(run: _Run, dataset: PatchDataset, test_store: TripletStore | None) -> None:
    if not run.ctx.is_main:
        return
    write_json(
        run.run_dir / "config.json",
        {
            "train": json.loads(json.dumps(dataclasses.asdict(run.config))),
            "model": {
                "arch": run.config.arch,
                "preset": run.config.preset,
                **config_to_dict(run.model.config),
            },
            "data": {
                "train": [str(p) for p in dataset.store.folders],
                "test": [str(p) for p in test_store.folders] if test_store else [],
                "patches_per_epoch": len(dataset),
            },
            "flips": dataclasses.asdict(dataset.flips),
            "precision": run.precision,
            "device": str(run.ctx.device),
            "world_size": run.ctx.world_size,
            "steps_per_epoch": run.steps_per_epoch,
            "total_steps": run.total_steps,
            "hdfd_version": __version__,
        },
    )


def _val_precision(run: _Run) -> str:
    return "bf16" if run.precision == "bf16" else "fp32"


def _start_references(run: _Run, dataset: PatchDataset, test_store: TripletStore | None) -> None:
    """Score the untrained network and the mean-disparity predictor (first start only)."""
    if test_store is None:
        return
    limit = run.config.val_limit
    baseline = mean_disparity_baseline(dataset.store, test_store, run.ctx, limit)
    start = validate(run.model, test_store, _val_precision(run), run.ctx, limit)
    run.history.update(mean_baseline=baseline, start_val=start)
    _log(
        run, {"kind": "baseline", "step": 0, "epoch": 0.0, "mean_disparity": baseline, "val": start}
    )
    if run.ctx.is_main:
        logger.info(
            "step 0: val MAE %.3f px; mean-disparity predictor MAE %.3f px",
            start["mae_px"],
            baseline["mae_px"],
        )


def _finish_unit(run: _Run, test_store: TripletStore | None) -> None:
    """After an epoch (or the last step): validate when due, log, save last.pt/best.pt."""
    epoch_done = run.step % run.steps_per_epoch == 0
    epoch = run.step // run.steps_per_epoch
    due = run.config.val_every and epoch_done and epoch % run.config.val_every == 0
    val = None
    if test_store is not None and (due or run.step >= run.total_steps):
        val = validate(run.model, test_store, _val_precision(run), run.ctx, run.config.val_limit)
    train_loss = run.epoch_loss_sum / max(run.epoch_loss_steps, 1)
    run.history["train_loss"] = train_loss
    record = {
        "kind": "epoch",
        "step": run.step,
        "epoch": _epoch_float(run),
        "train_loss": train_loss,
        "lr": run.optimizer.param_groups[0]["lr"],
    }
    if val is not None:
        record["val"] = val
        run.history["val"] = val
    _log(run, record)
    if run.ctx.is_main:
        logger.info(
            "epoch %.2f (step %d): train loss %.4f%s",
            _epoch_float(run),
            run.step,
            train_loss,
            f", val MAE {val['mae_px']:.3f} px" if val else "",
        )
    score = val["mae_px"] if val is not None else train_loss
    metrics = {"train_loss": train_loss, "step": run.step, **(val or {})}
    if epoch_done:
        run.epoch_loss_sum, run.epoch_loss_steps = 0.0, 0
    improved = math.isfinite(score) and score < run.best_score
    if improved:
        run.best_score = score
    save(run, run.run_dir / "last.pt", metrics)
    if improved:
        save(run, run.run_dir / "best.pt", metrics, with_train_state=False)


def train(
    data: Sequence[str | os.PathLike[str]],
    run_dir: str | os.PathLike[str],
    config: TrainConfig,
    progress: bool | None = None,
    *,
    val_data: Sequence[str | os.PathLike[str]] = (),
    resume: bool = False,
    overwrite: bool = False,
) -> TrainResult:
    """Train a network on triplets; see the module docstring for the recipe and run folder.

    Args:
        data: dataset folders (train/ test/), triplet folders or folders of triplets.
        run_dir: the run folder (created).
        config: the run's settings.
        progress: tqdm's ``disable`` (None: a bar only on a terminal; True: none).
        val_data: extra test triplets for validation.
        resume: continue from ``run_dir/last.pt`` when it exists (exactly).
        overwrite: start again, deleting the run files of ``run_dir``.

    Raises:
        InputError: bad data (empty, missing ground truth or images, patch larger than the
            images), bad settings, or a run folder in use.
        HdfdError: the loss became NaN/inf (last.pt keeps the last good state).
    """
    ctx = setup_distributed(config.device)
    try:
        return _train(data, Path(run_dir), config, progress, val_data, resume, overwrite, ctx)
    finally:
        if ctx.owns_group:
            dist.destroy_process_group()


def _train(
    data,
    run_dir: Path,
    config: TrainConfig,
    progress: bool | None,
    val_data,
    resume: bool,
    overwrite: bool,
    ctx: DistContext,
) -> TrainResult:
    created = _make_run_dir(run_dir)
    try:
        return _train_locked(data, run_dir, config, progress, val_data, resume, overwrite, ctx)
    except BaseException:
        if created and ctx.is_main:
            _remove_if_empty(run_dir)
        raise


def _make_run_dir(run_dir: Path) -> bool:
    """Create the run folder (and parents); True when this call created it."""
    existed = run_dir.is_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    return not existed


def _remove_if_empty(run_dir: Path) -> None:
    """A failed start leaves no empty run folder behind (a folder with files stays)."""
    with contextlib.suppress(OSError):
        run_dir.rmdir()


def _train_locked(
    data,
    run_dir: Path,
    config: TrainConfig,
    progress: bool | None,
    val_data,
    resume: bool,
    overwrite: bool,
    ctx: DistContext,
) -> TrainResult:
    with folder_lock(run_dir) if ctx.is_main else contextlib.nullcontext():
        if ctx.is_main:
            for orphan in remove_orphans(run_dir, recursive=False):
                logger.info("removed %s (left by a killed run)", orphan)
        resuming = _prepare_run_dir(run_dir, config, resume, overwrite, ctx)
        try:
            return _train_in(data, run_dir, config, progress, val_data, resuming, ctx)
        except BaseException:
            if ctx.is_main and not resuming and not (run_dir / "last.pt").exists():
                for name in RUN_FILES:  # nothing to resume: leave no half-started run
                    (run_dir / name).unlink(missing_ok=True)
            raise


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


def _train_in(
    data,
    run_dir: Path,
    config: TrainConfig,
    progress: bool | None,
    val_data,
    resuming: bool,
    ctx: DistContext,
) -> TrainResult:
    _seed_everything(config.seed)
    model = build_model(config.arch, config.preset, **config.model_options)
    if any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules()):
        check_batch_norm_batch(config, int(model.stride))  # HybridNet has no BatchNorm
    if config.init_from is not None and not resuming:
        report = warm_start(model, config.init_from)
        logger.info(
            "started from %s: %d tensors copied, %d widened, %d fresh, %d dropped",
            config.init_from,
            *(len(report[k]) for k in ("copied", "widened", "fresh", "dropped")),
        )
    dataset, test_store = _build_data(data, val_data, config, int(model.stride))
    family = ARCH_SPECS[config.arch].family
    if config.readout_init == "mean" and not resuming and family == "paper":
        mean_px = mean_disparity(dataset.store)
        if not init_readouts_to_mean(model, mean_px, config.patch_hw):
            logger.warning("%s: no read-out convs found; kept the He initialisation", config.arch)
    sampler = EpochSampler(dataset, ctx.world_size, ctx.rank, config.seed)
    run = _new_run(config, ctx, run_dir, model, dataset, sampler)
    if resuming:
        _restore(run, run_dir / "last.pt")
        run.saved_step = run.step
        if ctx.is_main:
            _truncate_metrics(run_dir, run.step)
            logger.info("resuming %s at step %d of %d", run_dir, run.step, run.total_steps)
    _write_config(run, dataset, test_store)
    if not resuming:
        _start_references(run, dataset, test_store)
    _loop(run, dataset, sampler, test_store, progress)
    return _result(run)


def _loop(
    run: _Run,
    dataset: PatchDataset,
    sampler: EpochSampler,
    test_store: TripletStore | None,
    progress: bool | None,
) -> None:
    from tqdm.auto import tqdm

    disable = True if not run.ctx.is_main else progress
    if run.config.max_minutes is not None:
        run.deadline = time.perf_counter() + 60.0 * run.config.max_minutes
    with tqdm(
        total=run.total_steps,
        initial=run.step,
        disable=disable,
        unit="step",
        desc=f"train {run.config.arch}",
        dynamic_ncols=True,
    ) as bar:
        try:
            while run.step < run.total_steps:
                train_one_epoch(run, _make_loader(dataset, run, sampler), bar)
                _finish_unit(run, test_store)
        except KeyboardInterrupt:
            if run.ctx.is_main:
                held = "nothing" if run.saved_step is None else f"step {run.saved_step}"
                logger.warning(
                    "interrupted at step %d; %s holds %s; continue with --resume",
                    run.step,
                    run.run_dir / "last.pt",
                    held,
                )
            raise
    if run.ctx.world_size > 1:
        dist.barrier()


def _result(run: _Run) -> TrainResult:
    history = run.history
    return TrainResult(
        run_dir=run.run_dir,
        steps=run.step,
        epochs=_epoch_float(run),
        best_checkpoint=run.run_dir / "best.pt",
        last_checkpoint=run.run_dir / "last.pt",
        val=history.get("val"),
        start_val=history.get("start_val"),
        mean_baseline=history.get("mean_baseline"),
        train_loss=history.get("train_loss"),
        patches_per_s=run.patches_per_s,
    )
