"""`hdfd infer` and `hdfd evaluate`: run checkpoints (and baselines) on triplets.

Inference pipeline (:func:`infer`): triplets are decoded by a thread pool ahead of the model,
same-size triplets are batched, and the outputs are encoded by a second pool while the model
runs on the next batch, so that file I/O hides behind the forward pass. Per triplet, under
``OUT/<triplet name>/``::

    disparity.pfm        float32 px, left view (PFM, rows bottom-to-top on disk)
    disparity.png        uint16, round(d × 256), 0 = invalid (KITTI convention)
    disparity_color.png  8-bit turbo preview (range in the sidecar)
    disparity.json       sidecar, written last: model, precision, device, time, size...

Both PNGs are stored uncompressed (:data:`COMPRESS_PNG`): deflate would cost 10–30 ms of CPU
per 960×540 triplet, taken from the cores the forward pass is using, to save 1.2–2.4 MB.

A triplet whose sidecar exists is done and skipped unless ``overwrite``. Every file is
written atomically, and the sidecar last, so an interrupted run never leaves a triplet that
looks done.

Colour handling: the networks were trained on sRGB-encoded images. DSLR RAW inputs are read
linear (one white balance for the triplet, see ``io.read_triplet``) and sRGB-encoded before
the model; exposure matching (``hdfd_cli.exposure``) always works in linear light.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import itertools
import json
import logging
import os
import struct
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import __version__, io, metrics, report
from hdfd_cli.baselines import Method, SGBMBaseline
from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import CheckpointError, HdfdError, InputError
from hdfd_cli.exposure import ExposureConfig, match_exposure
from hdfd_cli.lock import writes_folder

logger = logging.getLogger(__name__)

OUTPUT_FILES = ("disparity.pfm", "disparity.png", "disparity_color.png", "disparity.json")
"""Files written per triplet, in writing order (the sidecar last marks the triplet done)."""
SIDECAR = OUTPUT_FILES[-1]
COMPRESS_PNG = False
"""Deflate-compress ``disparity.png`` and the preview (True: OpenCV's default, its fastest
compressing setting, ~10× slower to write than stored; files 2× (noisy maps) to 5–30×
(smooth maps) smaller)."""
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".safetensors")
RANGE_MODES = ("auto", "shared")


# ----------------------------------------------------------------------------- configs


@dataclass(frozen=True)
class InferConfig:
    """Options of :func:`infer`.

    Attributes:
        batch_size: triplets per forward pass (only same-size triplets share a batch).
        value_range: preview colour range: ``"auto"`` (each map's own min..max),
            ``"shared"`` (min..max over all maps of this run) or a fixed ``(low, high)`` px.
        overwrite: redo triplets whose outputs exist.
        match_exposure: normalise the defocused image to the all-focus one first.
        workers: threads for decoding and for encoding (each pool).
    """

    batch_size: int = 4
    value_range: str | tuple[float, float] = "auto"
    overwrite: bool = False
    match_exposure: bool = False
    workers: int = 2

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.workers < 1:
            raise InputError("batch size and workers must be at least 1")
        if isinstance(self.value_range, str):
            if self.value_range not in RANGE_MODES:
                raise InputError(f"--range must be auto, shared or LOW:HIGH, "
                                 f"got {self.value_range!r}")
        elif not self.value_range[0] < self.value_range[1]:
            raise InputError(f"--range needs LOW < HIGH, got {self.value_range}")


@dataclass(frozen=True)
class EvaluateConfig:
    """Options of :func:`evaluate`.

    Attributes:
        max_disparity_px: ground truth at or above this is not scored (None: no cap).
        averaging: ``"image"`` or ``"pixel"`` (see ``hdfd_cli.metrics``).
        split: dataset split to score; ``None`` = ``test`` when the folder has one.
        figure: write a Fig. 4-style grid PNG here (None: no figure).
        figure_rows: triplets shown in the figure (the first ones).
        workers: decoding threads.
    """

    max_disparity_px: float | None = None
    averaging: str = "image"
    split: str | None = None
    figure: Path | None = None
    figure_rows: int = 4
    workers: int = 2

    def __post_init__(self) -> None:
        if self.averaging not in metrics.AVERAGING_MODES:
            raise InputError(f"averaging must be image or pixel, got {self.averaging!r}")
        if self.max_disparity_px is not None and self.max_disparity_px <= 0:
            raise InputError(f"--max-disparity must be positive, got {self.max_disparity_px}")


# ----------------------------------------------------------------------------- models


def resolve_device(device: str = "auto"):
    """``auto`` → CUDA when available, else CPU; ``cpu`` / ``cuda`` / ``cuda:N`` as given.

    Raises:
        InputError: unknown device, or CUDA asked for but not available.
    """
    import torch

    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, ValueError):
        raise InputError(f"unknown device {device!r}; use auto, cpu or cuda[:N]") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} asked for, but CUDA is not available here")
    if resolved.type not in ("cpu", "cuda"):
        raise InputError(f"unsupported device {device!r}; use auto, cpu or cuda[:N]")
    return resolved


@dataclass
class ModelMethod:
    """A loaded checkpoint behind the method interface of ``hdfd_cli.baselines``.

    Attributes:
        name: display name (shipped name, file stem, or run folder for best/last.pt).
        inputs: the images its arch reads (``models.INPUTS[arch]``).
        model: the network, on ``device``, eval mode.
        info: the checkpoint's info dict (arch, preset, config, metrics...).
        source: the checkpoint path as given.
        sha256: hash of the checkpoint file.
        device: torch device it runs on.
        precision: precision asked for (``auto``, ``fp32``, ``bf16``).
        precision_used: what ``auto`` resolved to on this device.
        warmed: :meth:`warm_up` has run (it runs once per method, not once per run).
    """

    name: str
    inputs: tuple[str, ...]
    model: Any
    info: dict[str, Any]
    source: str
    sha256: str
    device: Any
    precision: str
    precision_used: str
    warmed: bool = field(default=False, repr=False, compare=False)

    def describe(self) -> dict[str, Any]:
        """JSON-ready description, for sidecars and reports."""
        return {
            "kind": "checkpoint",
            "source": self.source,
            "sha256": self.sha256,
            "arch": self.info.get("arch"),
            "preset": self.info.get("preset"),
            "inputs": list(self.inputs),
            "device": str(self.device),
            "precision": self.precision_used,
        }

    def warm_up(self) -> None:
        """Build the cached inference copy (BN folded, precision cast) on a small input, so
        that the first real batch's time is the forward pass only. Only the first call
        does any work (``predict`` rebuilds the copy by itself if the weights change)."""
        if self.warmed:
            return
        side = int(getattr(self.model, "stride", 64))
        blank = np.zeros((side, side, 3), np.float32)
        self.predict_batch([dict.fromkeys(self.inputs, blank)])
        self.warmed = True

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """One triplet: name → float32 (H, W, 3) sRGB in [0, 1]; returns float32 (H, W) px."""
        return self.predict_batch([images])[0]

    def predict_batch(self, batch: Sequence[dict[str, np.ndarray]]) -> list[np.ndarray]:
        """Same-size triplets in one forward pass; returns float32 (H, W) px per triplet."""
        import torch

        from hdfd_cli.models import predict

        tensors = {}
        for name in self.inputs:
            arrays = [images[name] for images in batch]
            # one triplet: a view, not a copy (predict copies while padding anyway)
            stacked = arrays[0][None] if len(arrays) == 1 else np.stack(arrays)
            tensor = torch.from_numpy(np.ascontiguousarray(stacked)).permute(0, 3, 1, 2)
            if self.device.type == "cuda":
                tensor = tensor.pin_memory().to(self.device, non_blocking=True)
            tensors[name] = tensor
        disparity = predict(self.model, tensors, precision=self.precision_used)
        out = disparity[:, 0].float().cpu().numpy()
        return [np.ascontiguousarray(d) for d in out]


PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
PRETRAINED_INDEX = "models.json"
DEFAULT_MODEL = "fusion"


def shipped_models() -> dict[str, dict[str, Any]]:
    """The models shipped in ``hdfd_cli/pretrained``: name -> entry of ``models.json``.

    Each entry holds ``file`` (the safetensors file next to the index), ``arch``, ``preset``,
    the training recipe and the metrics it reached. Empty when nothing is shipped.
    """
    index = PRETRAINED_DIR / PRETRAINED_INDEX
    if not index.is_file():
        return {}
    return dict(io.read_json(index))


def shipped_model_path(name: str) -> Path:
    """Checkpoint file of the shipped model ``name``.

    Raises:
        InputError: no shipped model has that name (the message lists the names).
    """
    models = shipped_models()
    if name not in models:
        names = ", ".join(sorted(models)) or "none are installed"
        raise InputError(f"{name}: no such checkpoint file or shipped model (shipped: {names})")
    path = PRETRAINED_DIR / models[name]["file"]
    if not path.is_file():
        raise InputError(f"{path}: shipped model {name!r} is listed but its file is missing")
    return path


def _is_model_name(spec: str) -> bool:
    """A bare word without a checkpoint suffix that is not an existing file is a name."""
    path = Path(spec)
    return (len(path.parts) == 1 and path.suffix.lower() not in CHECKPOINT_SUFFIXES
            and not path.exists())


def _display_name(spec: str, path: Path) -> str:
    """Shipped name, else the file stem (the run folder's name for ``best``/``last``)."""
    if _is_model_name(spec):
        return spec
    if path.stem in ("best", "last") and path.resolve().parent.name:
        return path.resolve().parent.name
    return path.stem


def resolve_model(spec: str = DEFAULT_MODEL, device: str = "auto",
                  precision: str = "auto") -> ModelMethod:
    """Turn a ``--model`` value into a runnable method.

    ``spec`` is a checkpoint path (``.pt``/``.pth``/``.safetensors``) or the name of a shipped
    model (``shipped_models()``: dfd, stereo, fusion).

    Raises:
        InputError: no such file or shipped model, unknown suffix, bad device or precision.
        CheckpointError: the file is not a loadable checkpoint (corrupt, truncated...).
    """
    from hdfd_cli.models import INPUTS, resolve_precision

    path = shipped_model_path(spec) if _is_model_name(spec) else Path(spec)
    if not path.is_file():
        raise InputError(f"{spec}: no such checkpoint file")
    if path.suffix.lower() not in CHECKPOINT_SUFFIXES:
        raise InputError(f"{spec}: not a checkpoint (expected {', '.join(CHECKPOINT_SUFFIXES)})")
    run_device = resolve_device(device)
    model, info = _load_checkpoint(path, run_device)
    arch = info.get("arch") or getattr(model, "arch", None)
    if arch not in INPUTS:
        raise CheckpointError(f"{spec}: checkpoint has unknown arch {arch!r}")
    return ModelMethod(
        name=_display_name(spec, path),
        inputs=tuple(INPUTS[arch]),
        model=model,
        info={**info, "arch": arch},
        source=str(spec),
        sha256=_sha256(path),
        device=run_device,
        precision=precision,
        precision_used=resolve_precision(precision, run_device),
    )


def _load_checkpoint(path: Path, device) -> tuple[Any, dict[str, Any]]:
    from hdfd_cli.checkpoint import load_checkpoint

    try:
        model, info = load_checkpoint(path, map_location="cpu")
    except HdfdError:
        raise
    except Exception as err:  # torch/safetensors raise many types on a damaged file
        raise CheckpointError(f"{path}: cannot load checkpoint ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else 'no detail'})"
                              ) from None
    return model.to(device).eval(), dict(info)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def method_batch_predict(method: Method, batch: Sequence[dict[str, np.ndarray]]):
    """Run a method on same-size triplets (one forward pass when it supports batches)."""
    batch_fn = getattr(method, "predict_batch", None)
    if batch_fn is not None:
        return batch_fn(batch)
    return [method.predict(images) for images in batch]


# ----------------------------------------------------------------------------- reading


@dataclass
class LoadedTriplet:
    """A triplet's images ready for a method.

    Attributes:
        path: the triplet folder.
        images: name → float32 (H, W, 3) sRGB-encoded RGB in [0, 1].
        ground_truth_px: float32 (H, W) when loaded with ``need_disparity``, else None.
        exposure: the exposure fit (JSON-ready) when ``match_exposure`` ran.
        linear_inputs: names of the images that were read linear (RAW).
    """

    path: Path
    images: dict[str, np.ndarray]
    ground_truth_px: np.ndarray | None = None
    exposure: dict[str, Any] | None = None
    linear_inputs: tuple[str, ...] = ()

    @property
    def size_hw(self) -> tuple[int, int]:
        """(H, W) of the images."""
        first = next(iter(self.images.values()))
        return first.shape[0], first.shape[1]


def load_triplet(
    folder: Path,
    inputs: Sequence[str],
    match_exposure_first: bool = False,
    need_disparity: bool = False,
) -> LoadedTriplet:
    """Read the images ``inputs`` of a triplet, sRGB-encode RAW ones, match exposure.

    With ``match_exposure_first`` and a defocused image among ``inputs``, the left image is
    read too (as the reference) and the defocused image is normalised to it in linear light.
    The ground truth ``disparity.pfm`` is read (and checked) only with ``need_disparity``.

    Raises:
        InputError: missing image, sizes differ, missing ground truth when needed.
        FormatError: undecodable file.
    """
    wanted = list(inputs)
    matching = match_exposure_first and "defocus" in wanted
    if matching and "left" not in wanted:
        wanted.append("left")
    triplet = io.read_triplet(folder, images=wanted, need_disparity=need_disparity,
                              read_disparity=need_disparity)
    linear = tuple(n for n in wanted if _is_raw(folder, n))
    images = {n: triplet.image(n) for n in wanted}
    fit = None
    if matching:
        images["defocus"], fit = _matched_defocus(images, linear)
    for name in linear:
        images[name] = np.clip(linear_to_srgb(images[name]), 0, 1).astype(np.float32)
    selected = {n: np.ascontiguousarray(images[n], dtype=np.float32) for n in inputs}
    return LoadedTriplet(folder, selected, triplet.disparity, fit, linear)


def _is_raw(folder: Path, name: str) -> bool:
    found = io.find_image(folder, name)
    return found is not None and found.suffix.lower() in io.RAW_SUFFIXES


def _matched_defocus(images: dict[str, np.ndarray], linear: tuple[str, ...]):
    """The defocused image normalised to the left one; same encoding as it came in."""
    def to_linear(name):
        return images[name] if name in linear else srgb_to_linear(images[name])

    corrected, fit = match_exposure(to_linear("defocus"), to_linear("left"), ExposureConfig())
    if "defocus" not in linear:
        corrected = np.clip(linear_to_srgb(corrected), 0, 1).astype(np.float32)
    return corrected, fit.as_dict()


def check_inputs_present(triplets: Sequence[Path], method: Method) -> None:
    """Fail before any work when a triplet lacks an image the method reads.

    PNG sizes are compared from their headers too, so a size mismatch is caught before
    anything is written (other formats are checked when decoded).

    Raises:
        InputError: naming the triplet, the method and the missing image.
    """
    for folder in triplets:
        paths = {}
        for name in method.inputs:
            found = io.find_image(folder, name)
            if found is None:
                raise InputError(f"{folder}: missing {name} image, which {method.name} "
                                 f"({_arch_text(method)}) needs")
            paths[name] = found
        sizes = {n: _png_size(p) for n, p in paths.items()}
        known = {n: s for n, s in sizes.items() if s is not None}
        if len(set(known.values())) > 1:
            listing = ", ".join(f"{n} {w}×{h}" for n, (w, h) in known.items())
            raise InputError(f"{folder}: images differ in size ({listing})")


def _arch_text(method: Method) -> str:
    arch = getattr(method, "info", {}).get("arch")
    needs = "+".join(method.inputs)
    return f"arch {arch}, reads {needs}" if arch else f"reads {needs}"


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header, None for other or damaged files."""
    if path.suffix.lower() != ".png":
        return None
    with path.open("rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", head[16:24])


IO_THREAD_NICENESS = 10
"""Decode/encode threads run this much nicer than the caller (Linux), see :func:`io_pool`."""


def io_pool(workers: int, name: str) -> ThreadPoolExecutor:
    """A thread pool for file decoding/encoding that yields the CPU to the forward pass.

    On a CPU-bound machine the network's OpenMP threads stall at every barrier when an I/O
    thread takes their core; lowering the I/O threads' priority (per-thread niceness on
    Linux, ignored elsewhere) lets the I/O fill idle gaps instead.
    """
    return ThreadPoolExecutor(workers, name, initializer=_lower_thread_priority)


def _lower_thread_priority() -> None:
    import contextlib
    import threading

    with contextlib.suppress(AttributeError, OSError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid)
                       + IO_THREAD_NICENESS)


def prefetch(
    pool: ThreadPoolExecutor, items: Sequence[Any], load: Callable[[Any], Any], depth: int
) -> Iterator[Any]:
    """Yield ``load(item)`` in order while up to ``depth`` loads run ahead in ``pool``.

    The first ``depth`` loads are submitted at once (before the first value is asked for),
    so work done between this call and the first ``next()`` overlaps with them.
    """
    items_iter = iter(items)
    pending: deque[Future] = deque(
        pool.submit(load, item) for item in itertools.islice(items_iter, max(1, depth))
    )
    return _drain(pool, pending, items_iter, load)


def _drain(pool, pending: deque[Future], items_iter: Iterator[Any], load) -> Iterator[Any]:
    while pending:
        result = pending.popleft().result()
        for item in itertools.islice(items_iter, 1):
            pending.append(pool.submit(load, item))
        yield result


def batches_by_size(loaded: Iterable[LoadedTriplet], batch_size: int):
    """Group triplets of equal size into batches of up to ``batch_size``, order kept per size."""
    buckets: dict[tuple[int, int], list[LoadedTriplet]] = {}
    for item in loaded:
        bucket = buckets.setdefault(item.size_hw, [])
        bucket.append(item)
        if len(bucket) == batch_size:
            yield buckets.pop(item.size_hw)
    yield from buckets.values()


# ----------------------------------------------------------------------------- infer


def output_names(triplets: Sequence[Path]) -> dict[Path, Path]:
    """Output sub-folder per triplet: its name, or its path below the common parent when
    two triplets share a name (``train/0001`` and ``test/0001``)."""
    names = [t.name for t in triplets]
    if len(set(names)) == len(names):
        return {t: Path(t.name) for t in triplets}
    absolute = [t.resolve() for t in triplets]
    root = Path(os.path.commonpath(absolute))
    if len(triplets) == 1 or root in absolute:
        root = root.parent
    return {t: a.relative_to(root) for t, a in zip(triplets, absolute)}


def prepare_output_folder(out: Path) -> Path:
    """Create ``out`` and prove it is writable, before any work.

    Raises:
        InputError: it cannot be created or written to.
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".hdfd-write-test-"):
            pass
    except OSError as err:
        raise InputError(f"{out}: output folder is not writable ({err.strerror or err})"
                         ) from None
    return out


def done_by(folder: Path) -> dict[str, Any] | None:
    """The method (its ``describe()``) that completed a triplet's outputs, or None.

    Outputs are complete when the sidecar, written last, exists; it names the method that
    wrote them (checkpoint hash, precision, device...). A missing or unreadable sidecar: None.
    """
    try:
        written_by = json.loads((folder / SIDECAR).read_text(encoding="utf-8")).get("model")
    except (OSError, ValueError, AttributeError):
        return None
    return written_by if isinstance(written_by, dict) else None


@dataclass(frozen=True)
class RunInfo:
    """What every sidecar of a run shares."""

    method: dict[str, Any]
    batch_size: int
    range_mode: str


def write_outputs(
    folder: Path,
    loaded: LoadedTriplet,
    disparity_px: np.ndarray,
    seconds: float,
    run: RunInfo,
    value_range: tuple[float, float] | None,
    sidecar: bool = True,
) -> list[Path]:
    """Write disparity PFM + PNG, and (when ``sidecar``) the preview and the sidecar.

    ``value_range`` None shows the map's own finite min..max; ``sidecar`` False (shared range,
    not known yet) writes only PFM and PNG, and :func:`finish_outputs` writes the rest later.
    """
    return _write_triplet(folder, loaded, disparity_px, seconds, run, value_range, sidecar)[0]


def _write_triplet(folder, loaded, disparity_px, seconds, run, value_range, sidecar):
    """:func:`write_outputs`, also returning the map's own (min, max) px for a shared range."""
    folder.mkdir(parents=True, exist_ok=True)
    stats = finite_stats(disparity_px)
    written = [io.write_pfm(folder / OUTPUT_FILES[0], disparity_px),
               io.write_disparity_png(folder / OUTPUT_FILES[1], disparity_px, COMPRESS_PNG)]
    if sidecar:
        written += finish_outputs(folder, loaded, disparity_px, seconds, run, value_range,
                                  stats)
    return written, own_range(stats)


def finite_stats(disparity_px: np.ndarray) -> dict[str, float | None]:
    """min, max, mean (px) over the finite pixels (None when there are none) and the
    valid fraction of a (H, W) disparity map: the sidecar's ``disparity_px`` entry."""
    finite = disparity_px[np.isfinite(disparity_px)]
    return {
        "min": float(finite.min()) if finite.size else None,
        "max": float(finite.max()) if finite.size else None,
        "mean": float(finite.mean()) if finite.size else None,
        "valid_fraction": float(finite.size / disparity_px.size),
    }


def own_range(stats: dict[str, float | None]) -> tuple[float, float]:
    """A map's preview range from :func:`finite_stats`: (min, max), (0, 1) when none is
    finite (the same as ``io.disparity_range``)."""
    if stats["min"] is None or stats["max"] is None:
        return 0.0, 1.0
    return stats["min"], stats["max"]


def finish_outputs(
    folder: Path,
    loaded: LoadedTriplet,
    disparity_px: np.ndarray,
    seconds: float,
    run: RunInfo,
    value_range: tuple[float, float] | None,
    stats: dict[str, float | None] | None = None,
) -> list[Path]:
    """Write the preview, then the sidecar (which marks the triplet done).

    ``stats``: :func:`finite_stats` of the map when the caller has it already.
    """
    stats = finite_stats(disparity_px) if stats is None else stats
    shown = value_range if value_range is not None else own_range(stats)
    preview = io.write_disparity_preview(folder / OUTPUT_FILES[2], disparity_px, shown,
                                         COMPRESS_PNG)
    side = io.write_json(folder / SIDECAR,
                         _sidecar(loaded, disparity_px.shape, seconds, run, shown, stats))
    return [preview, side]


def _sidecar(loaded, size_hw, seconds, run: RunInfo, shown, stats) -> dict[str, Any]:
    h, w = size_hw
    return {
        "hdfd_version": __version__,
        "triplet": str(loaded.path),
        "model": run.method,
        "precision": run.method.get("precision", "fp32"),
        "device": run.method.get("device", "cpu"),
        "time": {
            "forward_s_per_image": seconds,
            "batch_size": run.batch_size,
            "finished_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        },
        "size": {"height": h, "width": w},
        "inputs": {n: io.find_image(loaded.path, n).name for n in loaded.images},
        "linear_inputs_srgb_encoded": list(loaded.linear_inputs),
        "exposure_match": loaded.exposure,
        "outputs": {
            "disparity_pfm": {"file": OUTPUT_FILES[0], "unit": "px", "view": "left"},
            "disparity_png": {"file": OUTPUT_FILES[1], "scale": io.DISPARITY_PNG_SCALE,
                              "invalid": 0},
            "preview": {"file": OUTPUT_FILES[2], "colormap": "turbo",
                        "range_px": [float(shown[0]), float(shown[1])],
                        "range_mode": run.range_mode},
        },
        "disparity_px": dict(stats),
    }


@writes_folder("out")  # one writer per output folder; orphans of a killed run removed
def infer(
    paths: Iterable[str | os.PathLike[str]],
    model: Method,
    out: str | os.PathLike[str],
    config: InferConfig = InferConfig(),
    progress: bool | None = None,
) -> list[Path]:
    """Predict disparity for every triplet under ``paths`` and write it under ``out``.

    Args:
        paths: triplet folders, dataset folders or parents of triplets.
        model: a :class:`ModelMethod` (or any method, e.g. a baseline).
        out: output folder; one sub-folder per triplet.
        config: options.
        progress: tqdm ``disable`` semantics (None: only on a terminal; True: silent).

    Returns:
        The files written, per triplet in ``OUTPUT_FILES`` order (skipped triplets absent).

    Raises:
        InputError: bad inputs (before anything is written where detectable up front).
        FormatError: an image cannot be decoded.
    """
    triplets = io.find_triplets(paths)
    check_inputs_present(triplets, model)
    if config.match_exposure and "defocus" not in model.inputs:
        logger.warning("--match-exposure ignored: %s does not read the defocused image",
                       model.name)
    out_dir = prepare_output_folder(Path(out))
    names = output_names(triplets)
    method = model.describe()
    # done = the sidecar names this very method; another model's outputs are redone
    previous = {t: None if config.overwrite else done_by(out_dir / names[t]) for t in triplets}
    wanted = json.loads(json.dumps(method))
    todo = [t for t in triplets if previous[t] != wanted]
    if len(todo) < len(triplets):
        logger.info("skipping %d triplet(s) already done with this model "
                    "(use --overwrite to redo)", len(triplets) - len(todo))
    stale = sum(previous[t] is not None for t in todo)
    if stale:
        logger.info("redoing %d triplet(s) done with another model", stale)
    if not todo:
        return []
    range_mode = config.value_range if isinstance(config.value_range, str) else "fixed"
    run = RunInfo(method, config.batch_size, range_mode)
    return _run_pipeline(todo, model, {t: out_dir / names[t] for t in todo}, run, config,
                         progress)


def _run_pipeline(todo, method, folders, run, config: InferConfig, progress) -> list[Path]:
    """Decode ahead, predict in same-size batches, encode behind; returns files in order.

    The main thread only runs the forward passes; every decode and encode (and the map
    statistics) happens in the pools. An error stops the run after the writes already
    queued have finished, so every triplet folder is either complete or without sidecar.
    """
    from tqdm import tqdm

    shared = config.value_range == "shared"
    fixed = config.value_range if isinstance(config.value_range, tuple) else None
    written: dict[Path, list[Path]] = {}
    pending: deque[tuple[LoadedTriplet, float, Future]] = deque()
    done: list[tuple[LoadedTriplet, float]] = []
    ranges: list[tuple[float, float]] = []

    def load(folder: Path) -> LoadedTriplet:
        return load_triplet(folder, method.inputs, config.match_exposure)

    def collect_one() -> None:
        item, seconds, future = pending.popleft()
        written[item.path], own = future.result()
        ranges.append(own)
        done.append((item, seconds))

    with (
        io_pool(config.workers, "hdfd-read") as readers,
        io_pool(config.workers, "hdfd-write") as writers,
        tqdm(total=len(todo), disable=progress, unit="triplet", desc="infer") as bar,
    ):
        loaded = prefetch(readers, todo, load, depth=config.batch_size + config.workers)
        if hasattr(method, "warm_up"):
            method.warm_up()  # overlaps with the first reads
        for batch in batches_by_size(loaded, config.batch_size):
            start = time.perf_counter()
            disparities = method_batch_predict(method, [item.images for item in batch])
            seconds = (time.perf_counter() - start) / len(batch)
            for item, disparity in zip(batch, disparities):
                light = dataclasses.replace(item, images=dict.fromkeys(item.images))
                future = writers.submit(_write_triplet, folders[item.path], light, disparity,
                                        seconds, run, fixed, not shared)
                pending.append((light, seconds, future))
            while len(pending) > 2 * config.workers + config.batch_size:
                collect_one()
            bar.update(len(batch))
        while pending:
            collect_one()
        if shared:
            shared_range = (min(r[0] for r in ranges), max(r[1] for r in ranges))
            _finish_shared(writers, done, folders, run, written, shared_range)
    return [path for folder in todo for path in written[folder]]


def _finish_shared(pool, done, folders, run: RunInfo, written, shared_range) -> None:
    """Shared preview range (min..max over every map of the run): previews + sidecars,
    written by ``pool`` (the forward passes are over, so every core is free)."""
    logger.info("shared preview range %.3f..%.3f px", *shared_range)

    def finish(item: LoadedTriplet, seconds: float) -> list[Path]:
        folder = folders[item.path]
        disparity = io.read_pfm(folder / OUTPUT_FILES[0])
        return finish_outputs(folder, item, disparity, seconds, run, shared_range)

    futures = [(item.path, pool.submit(finish, item, seconds)) for item, seconds in done]
    for path, future in futures:
        written[path] += future.result()


# ----------------------------------------------------------------------------- evaluate

TIMING_RULE = ("mean wall time of one prediction per image (batch 1, after one untimed "
               "warm-up run; host-device copies included, file reading excluded)")


def evaluate(
    data: Iterable[str | os.PathLike[str]],
    methods: Sequence[Method],
    config: EvaluateConfig = EvaluateConfig(),
    progress: bool | None = None,
) -> report.EvaluationReport:
    """Score methods on the test triplets of ``data`` (Table 1 columns).

    Args:
        data: dataset folders (their ``test/`` split when present), triplet folders or
            parents of triplets; every triplet needs ``disparity.pfm``.
        methods: models (:func:`resolve_model`) and baselines, scored in this order. An
            SGBM baseline without a search range gets the largest ground truth of the set.
        config: options.
        progress: tqdm ``disable`` semantics.

    Returns:
        The report (rows, policy, per-image scores); the figure is written when asked.

    Raises:
        InputError: no method, missing images or ground truth, unwritable figure folder.
    """
    if not methods:
        raise InputError("evaluate needs at least one --model or --baseline")
    paths = [Path(p) for p in data]
    split = config.split or ("test" if any((p / "test").is_dir() for p in paths) else None)
    triplets = io.find_triplets(paths, split=split)
    for method in methods:
        check_inputs_present(triplets, method)
    missing_gt = [t for t in triplets if not (t / "disparity.pfm").is_file()]
    if missing_gt:
        raise InputError(f"{missing_gt[0]}: missing ground truth disparity.pfm "
                         f"({len(missing_gt)} of {len(triplets)} test triplets lack it)")
    if config.figure is not None:
        prepare_output_folder(Path(config.figure).parent)
    methods = _with_data_range(_unique_names(methods), triplets, config.max_disparity_px)
    scores, samples = _score_all(triplets, methods, config, progress)
    policy = metrics.policy(config.max_disparity_px, config.averaging) | {
        "timing": TIMING_RULE, "split": split}
    results = [_method_result(m, scores[m.name], config.averaging) for m in methods]
    rep = report.EvaluationReport([str(p) for p in paths], len(triplets), policy, results)
    if config.figure is not None:
        report.write_figure_grid(config.figure, samples)
    return rep


def _unique_names(methods: Sequence[Method]) -> list[Method]:
    """Give methods sharing a name (two ``best.pt``) distinct names: best, best#2."""
    seen: dict[str, int] = {}
    unique = []
    for method in methods:
        count = seen.get(method.name, 0) + 1
        seen[method.name] = count
        if count > 1:
            method = dataclasses.replace(method, name=f"{method.name}#{count}")
        unique.append(method)
    return unique


def _with_data_range(methods, triplets, cap: float | None) -> list[Method]:
    """Fill in the SGBM search range from the data: the largest finite ground truth."""
    if not any(isinstance(m, SGBMBaseline) and m.max_disparity_px is None for m in methods):
        return list(methods)
    top = 0.0
    for folder in triplets:
        gt = io.read_pfm(folder / "disparity.pfm")
        top = max(top, float(np.nanmax(np.where(np.isfinite(gt), gt, np.nan), initial=0.0)))
    if cap is not None:
        top = min(top, cap)
    logger.info("SGBM search range from the data: 0..%.2f px", top)
    return [dataclasses.replace(m, max_disparity_px=top)
            if isinstance(m, SGBMBaseline) and m.max_disparity_px is None else m
            for m in methods]


@dataclass
class _Scores:
    errors: list[metrics.ImageErrors] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    per_image: list[dict[str, Any]] = field(default_factory=list)


def _score_all(triplets, methods, config: EvaluateConfig, progress):
    """Run every method on every triplet; returns scores per method and figure samples."""
    from tqdm import tqdm

    needed = tuple(n for n in ("defocus", "left", "right") if any(n in m.inputs for m in methods))
    scores = {m.name: _Scores() for m in methods}
    samples: list[report.FigureSample] = []

    def load(folder: Path) -> LoadedTriplet:
        return load_triplet(folder, needed, need_disparity=True)

    with (
        io_pool(config.workers, "hdfd-read") as readers,
        tqdm(total=len(triplets), disable=progress, unit="triplet", desc="evaluate") as bar,
    ):
        for index, item in enumerate(prefetch(readers, triplets, load, config.workers + 1)):
            if index == 0:
                for method in methods:  # warm-up (lazy init, caches, cuDNN autotune)
                    _predict_one(method, item)
            estimates = {m.name: _score_one(m, item, scores[m.name], config) for m in methods}
            if config.figure is not None and index < config.figure_rows:
                samples.append(_figure_sample(item, estimates, config))
            bar.update(1)
    return scores, samples


def _predict_one(method: Method, item: LoadedTriplet) -> tuple[np.ndarray, float]:
    images = {n: item.images[n] for n in method.inputs}
    start = time.perf_counter()
    estimate = method_batch_predict(method, [images])[0]
    return estimate, time.perf_counter() - start


def _score_one(method, item: LoadedTriplet, scores: _Scores, config) -> np.ndarray:
    estimate, seconds = _predict_one(method, item)
    errors = metrics.image_errors(estimate, item.ground_truth_px, config.max_disparity_px)
    scores.errors.append(errors)
    scores.seconds.append(seconds)
    bad = errors.bad_percent
    scores.per_image.append({
        "triplet": str(item.path), "valid_pixels": errors.valid_pixels,
        "bad_1px_pct": bad[0], "bad_3px_pct": bad[1], "bad_5px_pct": bad[2],
        "mae_px": errors.mae_px, "seconds": seconds,
    })
    return estimate


def _figure_sample(item: LoadedTriplet, estimates, config) -> report.FigureSample:
    return report.FigureSample(
        name=item.path.name,
        inputs=dict(item.images),
        ground_truth_px=item.ground_truth_px,
        estimates_px=estimates,
        scored=metrics.evaluation_mask(item.ground_truth_px, config.max_disparity_px),
    )


def _method_result(method: Method, scores: _Scores, averaging: str) -> report.MethodResult:
    return report.MethodResult(
        name=method.name,
        description=method.describe(),
        summary=metrics.summarize(scores.errors, averaging),
        pooled=metrics.summarize(scores.errors, "pixel"),
        seconds_per_image=float(np.mean(scores.seconds)) if scores.seconds else float("nan"),
        per_image=scores.per_image,
    )
