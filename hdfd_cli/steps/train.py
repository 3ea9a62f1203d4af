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

Modules: :mod:`~hdfd_cli.steps.train_config` (the settings), :mod:`~hdfd_cli.steps.train_state`
(the run folder, resume), :mod:`~hdfd_cli.steps.train_setup` (processes, precision, network and
optimizer set-up), :mod:`~hdfd_cli.steps.train_data` (triplets, patches, loaders); this module runs
the loop and the validation, and re-exports their public names.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader

from hdfd_cli.errors import HdfdError, Terminated
from hdfd_cli.lock import folder_lock, remove_orphans
from hdfd_cli.models import build_model, predict
from hdfd_cli.models.checkpoint import warm_start
from hdfd_cli.models.inference import disparity_maps, forget_inference_model
from hdfd_cli.models.names import ARCH_SPECS, TRAIN_PRECISIONS
from hdfd_cli.runtime import stop_if_terminated
from hdfd_cli.steps.metrics import image_errors, summarize
from hdfd_cli.steps.patches import DISPARITY_KEY, EpochSampler, PatchDataset, TripletStore
from hdfd_cli.steps.train_config import (
    RESUMABLE_CHANGES,
    RUN_FILES,
    DistContext,
    TrainConfig,
    TrainResult,
)
from hdfd_cli.steps.train_data import (
    build_data,
    hold_out,
    make_loader,
    network_inputs,
    network_optics,
    split_data,
    to_device,
)
from hdfd_cli.steps.train_setup import (
    READOUT_NAMES,
    check_batch_norm_batch,
    init_readouts_to_mean,
    make_optimizer,
    new_run,
    resolve_train_precision,
    seed_everything,
    setup_distributed,
)
from hdfd_cli.steps.train_state import (
    TrainRun,
    epoch_float,
    log_record,
    make_run_dir,
    prepare_run_dir,
    remove_if_empty,
    restore,
    save,
    truncate_metrics,
    write_config,
)

__all__ = [
    "READOUT_NAMES",
    "RESUMABLE_CHANGES",
    "RUN_FILES",
    "TRAIN_PRECISIONS",
    "DistContext",
    "TrainConfig",
    "TrainResult",
    "check_batch_norm_batch",
    "hold_out",
    "init_readouts_to_mean",
    "make_optimizer",
    "mean_disparity",
    "mean_disparity_baseline",
    "multi_output_loss",
    "network_inputs",
    "network_optics",
    "resolve_train_precision",
    "save",
    "setup_distributed",
    "split_data",
    "train",
    "train_one_epoch",
    "train_step",
    "validate",
]

logger = logging.getLogger(__name__)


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


def train_step(run: TrainRun, batch: dict[str, torch.Tensor]) -> tuple[float, float]:
    """One optimizer step on a batch; returns (loss, final-output MAE), averaged over ranks.

    Raises:
        HdfdError: the loss is NaN or inf (nothing is updated; last.pt stays as it was).
    """
    batch = to_device(batch, run)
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


def train_one_epoch(run: TrainRun, loader: DataLoader, bar: Any) -> None:
    """Steps over one epoch's loader until it ends or the run reaches its last step.

    Writes a ``step`` record every ``log_every`` steps and last.pt every ``save_every``
    steps (except at an epoch's end, where :func:`train` saves after validating).
    """
    config = run.config
    patches_per_step = config.batch_size * run.ctx.world_size
    tick = time.perf_counter()
    for batch in loader:
        stop_if_terminated()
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
            log_record(
                run,
                {
                    "kind": "step",
                    "step": run.step,
                    "epoch": epoch_float(run),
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


def _time_is_up(run: TrainRun, now: float) -> bool:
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


def _val_precision(run: TrainRun) -> str:
    return "bf16" if run.precision == "bf16" else "fp32"


def _start_references(
    run: TrainRun, dataset: PatchDataset, test_store: TripletStore | None
) -> None:
    """Score the untrained network and the mean-disparity predictor (first start only)."""
    if test_store is None:
        return
    limit = run.config.val_limit
    baseline = mean_disparity_baseline(dataset.store, test_store, run.ctx, limit)
    start = validate(run.model, test_store, _val_precision(run), run.ctx, limit)
    run.history.update(mean_baseline=baseline, start_val=start)
    log_record(
        run, {"kind": "baseline", "step": 0, "epoch": 0.0, "mean_disparity": baseline, "val": start}
    )
    if run.ctx.is_main:
        logger.info(
            "step 0: val MAE %.3f px; mean-disparity predictor MAE %.3f px",
            start["mae_px"],
            baseline["mae_px"],
        )


def _finish_unit(run: TrainRun, test_store: TripletStore | None) -> None:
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
        "epoch": epoch_float(run),
        "train_loss": train_loss,
        "lr": run.optimizer.param_groups[0]["lr"],
    }
    if val is not None:
        record["val"] = val
        run.history["val"] = val
    log_record(run, record)
    if run.ctx.is_main:
        logger.info(
            "epoch %.2f (step %d): train loss %.4f%s",
            epoch_float(run),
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
    created = make_run_dir(run_dir)
    try:
        return _train_locked(data, run_dir, config, progress, val_data, resume, overwrite, ctx)
    except BaseException:
        if created and ctx.is_main:
            remove_if_empty(run_dir)
        raise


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
        resuming = prepare_run_dir(run_dir, config, resume, overwrite, ctx)
        try:
            return _train_in(data, run_dir, config, progress, val_data, resuming, ctx)
        except BaseException:
            if ctx.is_main and not resuming and not (run_dir / "last.pt").exists():
                for name in RUN_FILES:  # nothing to resume: leave no half-started run
                    (run_dir / name).unlink(missing_ok=True)
            raise


def _train_in(
    data,
    run_dir: Path,
    config: TrainConfig,
    progress: bool | None,
    val_data,
    resuming: bool,
    ctx: DistContext,
) -> TrainResult:
    seed_everything(config.seed)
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
    dataset, test_store = build_data(data, val_data, config, int(model.stride))
    family = ARCH_SPECS[config.arch].family
    if config.readout_init == "mean" and not resuming and family == "paper":
        mean_px = mean_disparity(dataset.store)
        if not init_readouts_to_mean(model, mean_px, config.patch_hw):
            logger.warning("%s: no read-out convs found; kept the He initialisation", config.arch)
    sampler = EpochSampler(dataset, ctx.world_size, ctx.rank, config.seed)
    run = new_run(config, ctx, run_dir, model, dataset, sampler)
    if resuming:
        restore(run, run_dir / "last.pt")
        run.saved_step = run.step
        if ctx.is_main:
            truncate_metrics(run_dir, run.step)
            logger.info("resuming %s at step %d of %d", run_dir, run.step, run.total_steps)
    write_config(run, dataset, test_store)
    if not resuming:
        _start_references(run, dataset, test_store)
    _loop(run, dataset, sampler, test_store, progress)
    return _result(run)


def _loop(
    run: TrainRun,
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
                train_one_epoch(run, make_loader(dataset, run, sampler), bar)
                _finish_unit(run, test_store)
        except (KeyboardInterrupt, Terminated):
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


def _result(run: TrainRun) -> TrainResult:
    history = run.history
    return TrainResult(
        run_dir=run.run_dir,
        steps=run.step,
        epochs=epoch_float(run),
        best_checkpoint=run.run_dir / "best.pt",
        last_checkpoint=run.run_dir / "last.pt",
        val=history.get("val"),
        start_val=history.get("start_val"),
        mean_baseline=history.get("mean_baseline"),
        train_loss=history.get("train_loss"),
        patches_per_s=run.patches_per_s,
    )
