"""What a run trains and validates on: the triplet folders (:func:`split_data`,
:func:`hold_out`), the patch dataset and test store (:func:`build_data`), the epoch's
DataLoader (:func:`make_loader`) and the tensors a network reads from a batch.

Patches, flips and the sampler live in :mod:`hdfd_cli.steps.patches`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from hdfd_cli.errors import InputError
from hdfd_cli.io import find_triplets
from hdfd_cli.models import INPUTS
from hdfd_cli.models.inference import takes_optics
from hdfd_cli.models.names import ARCH_SPECS
from hdfd_cli.steps.camera_effects import CameraEffects
from hdfd_cli.steps.patches import (
    DISPARITY_KEY,
    OPTICS_KEY,
    EpochSampler,
    PatchDataset,
    TripletStore,
    check_patch_size,
    flip_policy,
)
from hdfd_cli.steps.train_config import TrainConfig
from hdfd_cli.steps.train_state import TrainRun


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


def build_data(data, val_data, config: TrainConfig, stride: int):
    train_dirs, test_dirs = split_data(data, val_data)
    if config.holdout:
        train_dirs, test_dirs = hold_out(train_dirs, config.holdout, config.seed)
    names = INPUTS[config.arch]
    optics = OPTICS_KEY in ARCH_SPECS[config.arch].optional_inputs
    flips = flip_policy(names, config.hflip, config.vflip)
    check_patch_size(config.patch_hw, config.patch_stride, stride)
    budget = int(config.cache_gib * 2**30)
    train_store = TripletStore(train_dirs, names, budget, optics)
    if train_store.max_disparity_px == 0.0:
        raise InputError(
            f"{train_store.folders[0].parent}: the ground truth of every training triplet is "
            "0 px; there is nothing to learn (the loss would be 0 from the first step)"
        )
    scale_range = None if config.scale_min is None else (config.scale_min, config.scale_max)
    camera = CameraEffects(config.camera_effects) if config.camera_effects > 0 else None
    dataset = PatchDataset(
        train_store, config.patch_hw, config.patch_stride, flips, config.seed, scale_range, camera
    )
    test_store = TripletStore(test_dirs, names, budget, optics) if test_dirs else None
    return dataset, test_store


def make_loader(dataset: PatchDataset, run: TrainRun, sampler: EpochSampler) -> DataLoader:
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


def network_inputs(model: nn.Module, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The images a network reads."""
    return {name: tensors[name] for name in model.input_names if name in tensors}


def network_optics(model: nn.Module, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``{"optics": (B, 2)}`` for a network that takes optics, when the batch has them."""
    if takes_optics(model) and OPTICS_KEY in tensors:
        return {"optics": tensors[OPTICS_KEY]}
    return {}


def to_device(batch: dict[str, torch.Tensor], run: TrainRun) -> dict[str, torch.Tensor]:
    fmt = torch.channels_last if run.precision != "fp32" else torch.contiguous_format
    device = run.ctx.device
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    return {
        k: v if v.dim() != 4 or k == DISPARITY_KEY else v.contiguous(memory_format=fmt)
        for k, v in out.items()
    }
