"""The run folder: the state of a run in progress (:class:`TrainRun`), last.pt / best.pt
(:func:`save`, :func:`restore`), ``metrics.jsonl`` and ``config.json``, and the checks
that decide whether a run resumes (:func:`prepare_run_dir`).

Resume is exact: last.pt holds the model, optimizer, scheduler, grad scaler, the step
counters and every RNG state; records an interrupted run wrote after its last save are
dropped (:func:`truncate_metrics`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hdfd_cli import __version__
from hdfd_cli.errors import CheckpointError, HdfdError, InputError
from hdfd_cli.io import atomic_path, loads_json, read_json, write_json
from hdfd_cli.models import config_to_dict
from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint
from hdfd_cli.steps.patches import PatchDataset, TripletStore
from hdfd_cli.steps.train_config import RESUMABLE_CHANGES, RUN_FILES, DistContext, TrainConfig

logger = logging.getLogger("hdfd_cli.steps.train")
"""The run's messages keep the logger name they had before the module was split."""


@dataclass
class TrainRun:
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


def epoch_float(run: TrainRun) -> float:
    """Epochs done (steps / steps per epoch), rounded to 6 decimals as the records show it."""
    return round(run.step / run.steps_per_epoch, 6)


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


def _train_state(run: TrainRun) -> dict[str, Any]:
    return {
        "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict(),
        "scaler": run.scaler.state_dict(),
        "step": run.step,
        "epoch": epoch_float(run),
        "best_score": run.best_score,
        "epoch_loss_sum": run.epoch_loss_sum,
        "epoch_loss_steps": run.epoch_loss_steps,
        "rng": _rng_state(),
        "history": json.dumps(run.history),
        "train_config": json.dumps(dataclasses.asdict(run.config)),
    }


def save(
    run: TrainRun, path: Path, metrics: dict[str, Any] | None = None, with_train_state: bool = True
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


def restore(run: TrainRun, path: Path) -> None:
    """Load last.pt into the run (model, optimizer, scheduler, scaler, counters, RNG).

    Every part of the training state is checked against what this run's own objects hold
    before anything is loaded: the optimizer's groups and per-parameter state (shapes,
    finite values), the scheduler's and scaler's fields (names and types), the counters
    (whole numbers ≥ 0, finite sums) and the three RNG states.

    Raises:
        InputError: the checkpoint has no training state.
        CheckpointError: the training state is damaged or does not fit this run.
    """
    loaded, info = load_checkpoint(path, map_location=run.ctx.device)
    state = info.get("train_state")
    if not state:
        raise InputError(f"{path}: checkpoint has no training state; cannot resume from it")
    try:
        counters = _checked_train_state(run, state)
        rng = state["rng"]
        _check_rng_state(rng)
        run.model.load_state_dict(loaded.state_dict())
        run.optimizer.load_state_dict(state["optimizer"])
        run.scheduler.load_state_dict(state["scheduler"])
        run.scaler.load_state_dict(state["scaler"])
        _set_rng_state(rng)
    except _DamagedState as err:
        raise CheckpointError(f"{path}: {_RESUME_REFUSED.format(err)}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as err:
        what = f"{type(err).__name__}: {str(err).splitlines()[0][:120] if str(err) else ''}"
        raise CheckpointError(f"{path}: {_RESUME_REFUSED.format(what)}") from None
    for name, value in counters.items():
        setattr(run, name, value)


_RESUME_REFUSED = "training state is damaged ({}); cannot resume (use --overwrite to start again)"


class _DamagedState(Exception):
    """One part of a saved training state that does not fit (message: which and why)."""


_COUNTERS = {  # name -> (kind, allow inf)
    "step": (int, False),
    "epoch_loss_steps": (int, False),
    "epoch_loss_sum": (float, False),
    "best_score": (float, True),
}


def _checked_train_state(run: TrainRun, state: Any) -> dict[str, Any]:
    """The counters and history of ``state`` after checking every part against ``run``.

    Raises:
        _DamagedState: a part is missing, of the wrong type or shape, or not finite.
    """
    if not isinstance(state, dict):
        raise _DamagedState(f"a {type(state).__name__}, not a dict")
    missing = [
        k
        for k in ("optimizer", "scheduler", "scaler", "rng", "history", *_COUNTERS)
        if k not in state
    ]
    if missing:
        raise _DamagedState(f"no {', '.join(missing)}")
    values: dict[str, Any] = {}
    for name, (kind, allow_inf) in _COUNTERS.items():
        values[name] = _counter(name, state[name], kind, allow_inf)
    try:
        history = loads_json(state["history"], "history")
    except (HdfdError, TypeError):
        history = None
    if not isinstance(history, dict):
        raise _DamagedState("history is not a JSON object")
    values["history"] = history
    _check_optimizer_state(run.optimizer, state["optimizer"])
    _check_like("scheduler", state["scheduler"], run.scheduler.state_dict())
    _check_like("scaler", state["scaler"], run.scaler.state_dict())
    return values


def _counter(name: str, value: Any, kind: type, allow_inf: bool) -> int | float:
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _DamagedState(f"{name} is {type(value).__name__}, not a number")
    if math.isnan(value) or (math.isinf(value) and not allow_inf):
        raise _DamagedState(f"{name} is {value}")
    if kind is int and (value != int(value) or value < 0):
        raise _DamagedState(f"{name} is {value}, not a whole number ≥ 0")
    return int(value) if kind is int else float(value)


def _check_like(where: str, saved: Any, fresh: Any) -> None:
    """``saved`` has the structure of ``fresh`` (its keys, the same kinds of leaf, finite
    numbers); flags an older torch did not save may be missing.

    Raises:
        _DamagedState: naming the first place that differs.
    """
    if isinstance(fresh, dict):
        if not isinstance(saved, dict):
            raise _DamagedState(f"{where} is {type(saved).__name__}, not a dict")
        unknown = [k for k in saved if k not in fresh]
        missing = [k for k, v in fresh.items() if k not in saved and not _optional_field(v)]
        if unknown or missing:
            raise _DamagedState(
                f"{where} has {'unknown' if unknown else 'no'} field {(unknown or missing)[0]!r}"
            )
        for key, value in saved.items():
            _check_like(f"{where}.{key}", value, fresh[key])
    elif isinstance(fresh, list | tuple):
        if not isinstance(saved, list | tuple) or len(saved) != len(fresh):
            raise _DamagedState(f"{where} is not a list of {len(fresh)}")
        for i, (a, b) in enumerate(zip(saved, fresh)):
            _check_like(f"{where}[{i}]", a, b)
    elif isinstance(fresh, bool) or fresh is None or isinstance(fresh, str):
        if type(saved) is not type(fresh):
            raise _DamagedState(f"{where} is {type(saved).__name__}")
    elif isinstance(fresh, int | float):
        if isinstance(saved, bool) or not isinstance(saved, int | float):
            raise _DamagedState(f"{where} is {type(saved).__name__}, not a number")
        if not math.isfinite(saved) or (isinstance(fresh, int) and saved != int(saved)):
            raise _DamagedState(f"{where} is {saved}")
    elif isinstance(fresh, torch.Tensor):
        _check_tensor(where, saved, tuple(fresh.shape))


def _optional_field(fresh: Any) -> bool:
    """A flag (bool/None/str) that an older torch did not save; the current default stays."""
    return isinstance(fresh, bool | str) or fresh is None


def _check_tensor(where: str, value: Any, shape: tuple[int, ...]) -> None:
    if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape:
        got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise _DamagedState(f"{where} is {got}, expected a tensor of shape {shape}")
    if not (value.is_floating_point() or value.dtype in (torch.int64, torch.int32)):
        raise _DamagedState(f"{where} has {value.dtype} values")
    if not torch.isfinite(value).all():
        raise _DamagedState(f"{where} has non-finite values")


_OPTIMIZER_STATE_KEYS = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "momentum_buffer")


def _check_optimizer_state(optimizer: torch.optim.Optimizer, saved: Any) -> None:
    """Adam's (or SGD's) state: the groups' settings like this run's, per-parameter buffers
    of each parameter's shape, steps ≥ 0, every value finite."""
    fresh = optimizer.state_dict()
    if not isinstance(saved, dict) or set(saved) != {"state", "param_groups"}:
        raise _DamagedState("optimizer does not have an optimizer's fields")
    groups = saved["param_groups"]
    if not isinstance(groups, list) or len(groups) != len(fresh["param_groups"]):
        raise _DamagedState("optimizer has another number of parameter groups")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    for i, (group, mine) in enumerate(zip(groups, fresh["param_groups"])):
        if not isinstance(group, dict) or "params" not in group:
            raise _DamagedState(f"optimizer group {i} is damaged")
        settings = {k: v for k, v in group.items() if k != "params"}
        _check_like(
            f"optimizer group {i}", settings, {k: v for k, v in mine.items() if k != "params"}
        )
        if list(group["params"]) != list(mine["params"]):
            raise _DamagedState(f"optimizer group {i} lists other parameters")
    per_param = saved["state"]
    if not isinstance(per_param, dict):
        raise _DamagedState("optimizer state is not a dict")
    for index, buffers in per_param.items():
        if not (isinstance(index, int) and 0 <= index < len(params)) or not isinstance(
            buffers, dict
        ):
            raise _DamagedState(f"optimizer state {index!r} names no parameter")
        for key, value in buffers.items():
            where = f"optimizer state {index}.{key}"
            if key == "step":
                _counter(where, value, float, False)
                if float(value) < 0:
                    raise _DamagedState(f"{where} is negative")
            elif key in _OPTIMIZER_STATE_KEYS:
                _check_tensor(where, value, tuple(params[index].shape))
            else:
                raise _DamagedState(f"optimizer state {index} has an unknown field {key!r}")


def _check_rng_state(rng: Any) -> None:
    """The three RNG states set on copies first (none of the process's own is touched)."""
    if not isinstance(rng, dict) or not {"torch", "numpy", "python"} <= set(rng):
        raise _DamagedState("rng does not hold the torch, numpy and python states")
    generator = torch.Generator()
    value = rng["torch"]
    if not isinstance(value, torch.Tensor) or value.dtype != torch.uint8:
        raise _DamagedState("rng.torch is not a byte tensor")
    try:
        generator.set_state(value)
        name, keys, *rest = rng["numpy"]
        np.random.RandomState().set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
        kind, internal, gauss = rng["python"]
        random.Random().setstate((kind, tuple(internal), gauss))
    except (TypeError, ValueError, RuntimeError, OverflowError, IndexError) as err:
        raise _DamagedState(f"bad rng state ({type(err).__name__})") from None


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def log_record(run: TrainRun, record: dict[str, Any]) -> None:
    """Append one record to metrics.jsonl (rank 0)."""
    if run.ctx.is_main:
        with open(run.run_dir / "metrics.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(_json_safe(record), sort_keys=True) + "\n")


def truncate_metrics(run_dir: Path, step: int) -> None:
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
        saved = loads_json(info["train_state"]["train_config"], "train_config")
        if not isinstance(saved, dict):
            raise TypeError("train_config is not an object")
    except (HdfdError, KeyError, TypeError, ValueError):
        raise InputError(
            f"{path}: {problem}, and last.pt holds no readable settings; "
            "cannot resume (use --overwrite to start again)"
        ) from None
    logger.warning(
        "%s: %s; using the settings saved in last.pt (config.json is rewritten)", path, problem
    )
    return saved


def prepare_run_dir(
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


def write_config(run: TrainRun, dataset: PatchDataset, test_store: TripletStore | None) -> None:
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


def make_run_dir(run_dir: Path) -> bool:
    """Create the run folder (and parents); True when this call created it."""
    existed = run_dir.is_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    return not existed


def remove_if_empty(run_dir: Path) -> None:
    """A failed start leaves no empty run folder behind (a folder with files stays)."""
    with contextlib.suppress(OSError):
        run_dir.rmdir()
