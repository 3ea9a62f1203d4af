"""Versioned checkpoints of the networks: `.pt` (plain dict, weights_only) and `.safetensors`.

A `.pt` checkpoint is a plain dict holding only tensors and primitives, so it loads with
`torch.load(weights_only=True)` and never runs code:

    {format_version: 1, hdfd_version: str, arch: str, preset: str,
     config: {NetConfig fields}, state_dict: {name: Tensor},
     metrics: dict (optional), train_state: dict (optional; optimizer state, epoch, ...)}

A `.safetensors` checkpoint holds the same state_dict as tensors and the rest as JSON strings
in its metadata (format_version, hdfd_version, arch, preset, config, metrics, train_state);
tensors inside train_state are stored as extra tensors named `train_state/<n>` and referenced
from the JSON as {"__tensor__": "train_state/<n>"}.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pickle
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hdfd_cli import __version__
from hdfd_cli.errors import CheckpointError
from hdfd_cli.io import atomic_path
from hdfd_cli.models import ARCHS, build_model, config_to_dict
from hdfd_cli.models.networks import ZooNetwork

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
TORCH_SUFFIXES = (".pt", ".pth")
SAFETENSORS_SUFFIX = ".safetensors"
_TENSOR_REF = "__tensor__"
_TS_PREFIX = "train_state/"
_PLAIN = (str, int, float, bool, type(None))
_STRIP_PREFIXES = ("module.", "_orig_mod.")


def _check_plain(value: Any, where: str) -> None:
    """Raise unless `value` is built only of dict/list/tuple, primitives and tensors."""
    if isinstance(value, (*_PLAIN, torch.Tensor)):
        return
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str | int):
                raise CheckpointError(f"{where}: key {key!r} is not a str or int")
            _check_plain(item, f"{where}.{key}")
        return
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
        return
    raise CheckpointError(
        f"{where}: {type(value).__name__} is not plain data (dict, list, number, str, tensor)"
    )


def _clean_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """state_dict on CPU, contiguous, without DDP / torch.compile name prefixes."""
    state = {}
    for name, tensor in model.state_dict().items():
        for prefix in _STRIP_PREFIXES:
            name = name.removeprefix(prefix)
        state[name] = tensor.detach().cpu().contiguous().clone()
    return state


def _config_dict(config: Any, arch: str = "fusion") -> dict[str, Any]:
    """Model config as plain values (every NetConfig / HybridConfig field, validated)."""
    from hdfd_cli.models._registry import config_type

    kind = config_type(arch)
    if isinstance(config, kind):
        return config_to_dict(config)
    try:
        return config_to_dict(kind(**dict(config)))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"model config {dict(config)!r} is not valid: {err}") from None


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    arch: str,
    config: Any,
    metrics: Mapping[str, Any] | None = None,
    train_state: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically; the format follows the suffix (.pt/.pth or .safetensors).

    Args:
        path: destination file.
        model: the network (a DDP / compiled wrapper is fine: prefixes are stripped).
        arch: one of `ARCHS`.
        config: its NetConfig or HybridConfig (or a dict of its fields).
        metrics: optional plain dict (e.g. validation MAE).
        train_state: optional plain dict (optimizer state_dict, epoch, step, RNG tensors...).

    Returns:
        the path written.

    Raises:
        CheckpointError: unknown arch or suffix, or metrics/train_state not plain data.
    """
    path = Path(path)
    if arch not in ARCHS:
        raise CheckpointError(f"{path}: unknown arch {arch!r}; choose from {', '.join(ARCHS)}")
    _check_plain(metrics or {}, "metrics")
    _check_plain(train_state or {}, "train_state")
    payload: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "hdfd_version": __version__,
        "arch": arch,
        "preset": str(getattr(model, "preset", "paper")),
        "config": _config_dict(config, arch),
        "state_dict": _clean_state_dict(model),
    }
    if metrics is not None:
        payload["metrics"] = dict(metrics)
    if train_state is not None:
        payload["train_state"] = dict(train_state)
    suffix = path.suffix.lower()
    if suffix not in (*TORCH_SUFFIXES, SAFETENSORS_SUFFIX):
        raise CheckpointError(f"{path}: unknown checkpoint suffix; use .pt or .safetensors")
    data = _safetensors_bytes(path, payload) if suffix == SAFETENSORS_SUFFIX else None
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            # Through a Python file: a full disk is an OSError naming the cause (torch's own
            # file writer reports it as "unexpected pos" in a RuntimeError).
            if data is None:
                torch.save(payload, fh)
            else:
                fh.write(data)
    except (OSError, RuntimeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err)
        raise CheckpointError(
            f"{path}: could not write the checkpoint ({reason.splitlines()[0][:160]}); "
            "nothing was written and an earlier file of that name is unchanged"
        ) from None
    logger.info("wrote %s checkpoint %s", arch, path)
    return path


def _extract_tensors(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    """JSON-able copy of `value` with tensors replaced by references into `tensors`."""
    if isinstance(value, torch.Tensor):
        name = f"{_TS_PREFIX}{len(tensors)}"
        tensors[name] = value.detach().cpu().contiguous().clone()
        return {_TENSOR_REF: name}
    if isinstance(value, Mapping):
        return {"__dict__": [[k, _extract_tensors(v, tensors)] for k, v in value.items()]}
    if isinstance(value, list | tuple):
        return [_extract_tensors(v, tensors) for v in value]
    return value


def _restore_tensors(value: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    """Inverse of `_extract_tensors` (dict keys keep their int/str type; tuples become lists)."""
    if isinstance(value, dict):
        if _TENSOR_REF in value:
            return tensors[value[_TENSOR_REF]]
        return {k: _restore_tensors(v, tensors) for k, v in value["__dict__"]}
    if isinstance(value, list):
        return [_restore_tensors(v, tensors) for v in value]
    return value


def _safetensors_bytes(path: Path, payload: dict[str, Any]) -> bytes:
    """The payload as a safetensors file: weights + train_state tensors, JSON metadata."""
    from safetensors.torch import save

    tensors = dict(payload["state_dict"])
    metadata = {
        "format_version": str(payload["format_version"]),
        "hdfd_version": payload["hdfd_version"],
        "arch": payload["arch"],
        "preset": payload["preset"],
        "config": json.dumps(payload["config"]),
    }
    if "metrics" in payload:
        try:
            metadata["metrics"] = json.dumps(payload["metrics"], allow_nan=True)
        except TypeError as err:
            raise CheckpointError(
                f"{path}: metrics must be numbers and strings for .safetensors ({err})"
            ) from None
    if "train_state" in payload:
        extra: dict[str, torch.Tensor] = {}
        metadata["train_state"] = json.dumps(_extract_tensors(payload["train_state"], extra))
        tensors.update(extra)
    return save(tensors, metadata=metadata)


def _torch_load(path: Path, map_location: Any) -> Any:
    """torch.load with weights_only=True, every failure turned into a one-line CheckpointError."""
    try:
        with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": one line only
            warnings.simplefilter("ignore")
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        text = str(err)
        if "Weights only load failed" in text and ("GLOBAL" in text or "global" in text):
            raise CheckpointError(
                f"{path}: holds pickled Python objects, not plain tensors and values; refusing "
                "to load it (unpickling could run code)"
            ) from None
        if "Weights only load failed" in text:
            detail = (
                text.split("WeightsUnpickler error:", 1)[-1] if "WeightsUnpickler" in text else ""
            )
            raise CheckpointError(
                f"{path}: not an hdfd checkpoint: a pickle that torch's safe loader refuses "
                f"({_first_line(detail) if detail.strip() else 'unsupported content'}); "
                "hdfd never unpickles code, save the checkpoint with hdfd instead"
            ) from None
        raise CheckpointError(f"{path}: not a readable checkpoint ({_first_line(text)})") from None
    except (RuntimeError, EOFError, ValueError, zipfile.BadZipFile, OSError) as err:
        raise CheckpointError(
            f"{path}: not a readable checkpoint (truncated or corrupt: {_first_line(str(err))})"
        ) from None
    except Exception as err:  # a damaged pickle trips the safe unpickler in any way (IndexError...)
        raise CheckpointError(
            f"{path}: not a readable checkpoint (damaged: {type(err).__name__})"
        ) from None


def _first_line(text: str) -> str:
    """The first non-empty line of an error message, shortened to 160 characters."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return (lines[0] if lines else "unknown error")[:160]


def _read_safetensors(path: Path, map_location: Any) -> dict[str, Any]:
    """A safetensors checkpoint as the same payload dict as a .pt one."""
    from safetensors import SafetensorError, safe_open

    device = str(map_location) if map_location is not None else "cpu"
    try:
        with safe_open(str(path), framework="pt", device=device) as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(
            f"{path}: not a readable safetensors checkpoint ({_first_line(str(err))})"
        ) from None
    except Exception as err:  # any other failure of the parser on a damaged file
        raise CheckpointError(
            f"{path}: not a readable safetensors checkpoint (damaged: {type(err).__name__})"
        ) from None
    try:
        payload: dict[str, Any] = {
            "format_version": int(metadata["format_version"]),
            "hdfd_version": metadata.get("hdfd_version", "unknown"),
            "arch": metadata["arch"],
            "preset": metadata.get("preset", "paper"),
            "config": json.loads(metadata["config"]),
        }
        if "metrics" in metadata:
            payload["metrics"] = json.loads(metadata["metrics"])
        if "train_state" in metadata:
            payload["train_state"] = _restore_tensors(json.loads(metadata["train_state"]), tensors)
    except (KeyError, ValueError, TypeError, RecursionError) as err:
        raise CheckpointError(
            f"{path}: safetensors metadata is not an hdfd checkpoint ({_first_line(str(err))})"
        ) from None
    payload["state_dict"] = {k: v for k, v in tensors.items() if not k.startswith(_TS_PREFIX)}
    return payload


def _validate_payload(path: Path, payload: Any) -> None:
    """Raise CheckpointError unless the payload has the fields and types of format 1."""
    if not isinstance(payload, dict):
        raise CheckpointError(
            f"{path}: not an hdfd checkpoint (top level is {type(payload).__name__})"
        )
    missing = [k for k in ("format_version", "arch", "config", "state_dict") if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: not an hdfd checkpoint (missing {', '.join(missing)})")
    version = payload["format_version"]
    if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
        raise CheckpointError(
            f"{path}: checkpoint format {version!r} is not supported (this hdfd reads 1.."
            f"{FORMAT_VERSION}; upgrade hdfd)"
        )
    if payload["arch"] not in ARCHS:
        raise CheckpointError(
            f"{path}: unknown arch {payload['arch']!r}; this hdfd knows {', '.join(ARCHS)}"
        )
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: state_dict is not a dict of tensors")
    if not isinstance(payload["config"], dict):
        raise CheckpointError(f"{path}: config is not a dict")


def _stored_config(arch: str, stored: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's config with every field it lacks at the dataclass default.

    A field added to a config after a checkpoint was written defaults to the layout that
    checkpoint has, whatever today's preset says (e.g. HybridConfig.stereo_hint)."""
    from hdfd_cli.models._registry import config_type

    defaults = {
        f.name: f.default
        for f in dataclasses.fields(config_type(arch))
        if f.default is not dataclasses.MISSING
    }
    return {**defaults, **stored}


def _build_from_payload(path: Path, payload: dict[str, Any]) -> ZooNetwork:
    """The network described by a validated payload, with its weights loaded."""
    from hdfd_cli.errors import InputError
    from hdfd_cli.models.names import default_preset

    preset = payload.get("preset")
    arch = payload["arch"]
    try:
        model = build_model(
            arch,
            preset if isinstance(preset, str) else default_preset(arch),
            **_stored_config(arch, payload["config"]),
        )
    except (InputError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: model config cannot be built ({err})") from None
    result = model.load_state_dict(payload["state_dict"], strict=False)
    problems = [
        *(f"missing {k}" for k in result.missing_keys),
        *(f"unexpected {k}" for k in result.unexpected_keys),
    ]
    if problems:
        raise CheckpointError(
            f"{path}: weights do not match arch {payload['arch']!r} ({len(problems)} problems, "
            f"first: {problems[0]})"
        )
    return model


def _read_payload(path: Path, map_location: Any) -> dict[str, Any]:
    """A checkpoint file's validated payload (either format), weights not yet in a model."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if path.suffix.lower() == SAFETENSORS_SUFFIX:
        payload = _read_safetensors(path, map_location)
    else:
        payload = _torch_load(path, map_location)
    _validate_payload(path, payload)
    return payload


def load_checkpoint(
    path: str | Path, map_location: Any = "cpu"
) -> tuple[ZooNetwork, dict[str, Any]]:
    """Load a checkpoint written by `save_checkpoint` without running any code from it.

    Args:
        path: a .pt/.pth or .safetensors file.
        map_location: device for the weights (torch.load semantics; a device for safetensors).

    Returns:
        (model in eval mode, info) where info holds every payload field except state_dict
        (format_version, hdfd_version, arch, preset, config, metrics?, train_state?) and path.

    Raises:
        CheckpointError: missing, truncated or corrupt file, pickled objects, unknown arch or
            format version, weights that do not fit the arch.
    """
    path = Path(path)
    payload = _read_payload(path, map_location)
    try:
        model = _build_from_payload(path, payload)
    except RuntimeError as err:  # shape mismatch inside load_state_dict
        raise CheckpointError(
            f"{path}: weights do not match arch {payload['arch']!r} ({_first_line(str(err))})"
        ) from None
    if map_location is not None:
        model = model.to(map_location)
    info = {k: v for k, v in payload.items() if k != "state_dict"}
    info["path"] = str(path)
    return model.eval(), info


def _widened(source: torch.Tensor, target: torch.Tensor) -> bool:
    """Whether ``target`` is ``source`` with more input channels (dim 1), all else equal."""
    return (
        source.ndim == target.ndim >= 2
        and source.shape[0] == target.shape[0]
        and source.shape[2:] == target.shape[2:]
        and source.shape[1] < target.shape[1]
    )


def warm_start(model: nn.Module, path: str | Path) -> dict[str, list[str]]:
    """Start ``model`` from a checkpoint of the same arch whose layout may be older.

    Tensors of equal shape are copied. A weight that gained input channels (an input appended
    to a layer, e.g. HybridConfig.stereo_hint's) gets the old weights in its leading channels
    and zeros in the new ones, so the network computes what the checkpoint's did until
    training uses the new inputs. Anything else keeps its fresh initialisation.

    Returns:
        names per outcome: ``copied``, ``widened``, ``fresh`` (in the model, not usable from
        the checkpoint) and ``dropped`` (in the checkpoint only).

    Raises:
        CheckpointError: unreadable checkpoint, or one of another arch than ``model.arch``.
    """
    path = Path(path)
    payload = _read_payload(path, "cpu")
    arch = getattr(model, "arch", None)
    if payload["arch"] != arch:
        raise CheckpointError(
            f"{path}: a {payload['arch']} checkpoint cannot start a {arch} network"
        )
    source = payload["state_dict"]
    state = model.state_dict()
    report: dict[str, list[str]] = {"copied": [], "widened": [], "fresh": [], "dropped": []}
    for name, target in state.items():
        found = source.get(name)
        if found is not None and found.shape == target.shape:
            state[name] = found.to(target.dtype)
            report["copied"].append(name)
        elif found is not None and _widened(found, target):
            grown = torch.zeros_like(target)
            grown[:, : found.shape[1]] = found.to(target.dtype)
            state[name] = grown
            report["widened"].append(name)
        else:
            report["fresh"].append(name)
    report["dropped"] = sorted(set(source) - set(state))
    model.load_state_dict(state)
    return report
