"""The settings of a training run (:class:`TrainConfig`, written to ``config.json``), where
a process trains (:class:`DistContext`) and what a run reports (:class:`TrainResult`).

The recipe is described in :mod:`hdfd_cli.steps.train`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from hdfd_cli.choices import BN_MODES, LR_SCHEDULES, READOUT_INITS
from hdfd_cli.errors import InputError
from hdfd_cli.models import INPUTS, preset_config
from hdfd_cli.models.names import ARCH_SPECS, TRAIN_PRECISIONS, default_preset

RUN_FILES = ("config.json", "metrics.jsonl", "last.pt", "best.pt")
"""The files of a run folder."""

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
