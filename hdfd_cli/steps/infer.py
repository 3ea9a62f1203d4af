"""`hdfd infer`: run a method (checkpoint or baseline) on triplets and write disparity maps.

Inference pipeline (:func:`infer`): triplets are decoded by a thread pool ahead of the model,
same-size triplets are batched, and the outputs are encoded by a second pool while the model
runs on the next batch, so that file I/O hides behind the forward pass. Per triplet, under
``OUT/<triplet name>/``::

    disparity.pfm        float32 px, left view (PFM, rows bottom-to-top on disk)
    disparity.png        uint16, round(d × 256), 0 = invalid (KITTI convention)
    disparity_color.png  8-bit turbo preview (range in the sidecar)
    disparity.json       sidecar, written last: model, precision, device, time, size...

and on request (``legend``, ``confidence``/``min_confidence``, ``depth``)::

    disparity_legend.png the preview's colour bar, ticks in px, with the range used
                         (``legend_inside`` draws the same bar inside disparity_color.png
                         instead, under the map, with depth ticks in m when depth is known)
    confidence.pfm       float32 in [0, 1], left view (``hdfd_cli.steps.confidence``)
    depth.pfm            float32 metres, Z = f·B/d (NaN where d is invalid)
    points.ply           coloured point cloud, metres, the rectified left camera's frame
                         (x right, y down, z forward), or the left camera's own frame;
                         with ``min_confidence`` only the pixels of confidence >= it

Depth needs the rectified focal length (px) and baseline (m): from the flags, else from the
triplet's ``meta.json`` (``"camera"``, written by ``hdfd rectify``).

Both PNGs are stored uncompressed (:data:`COMPRESS_PNG`): deflate would cost 10–30 ms of CPU
per 960×540 triplet, taken from the cores the forward pass is using, to save 1.2–2.4 MB.

A triplet whose sidecar exists is done and skipped unless ``overwrite``. Every file is
written atomically, and the sidecar last, so an interrupted run never leaves a triplet that
looks done.

Colour handling: the networks were trained on sRGB-encoded images. DSLR RAW inputs are read
linear (one white balance for the triplet, see ``io.read_triplet``) and sRGB-encoded before
the model; exposure matching (``hdfd_cli.exposure``) always works in linear light.

The triplet loading and the I/O pools here are shared with ``hdfd_cli.steps.evaluate``; models are
resolved by ``hdfd_cli.methods.model``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import itertools
import json
import logging
import os
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import __version__, io
from hdfd_cli.choices import RANGE_MODES as RANGE_MODES
from hdfd_cli.errors import HdfdError, IncompleteRunError, InputError
from hdfd_cli.lock import writes_folder
from hdfd_cli.methods.baselines import Method
from hdfd_cli.methods.model import method_predict_with_optics
from hdfd_cli.runtime import stop_if_terminated
from hdfd_cli.steps import confidence as conf
from hdfd_cli.steps import preview
from hdfd_cli.steps import rectify as rig
from hdfd_cli.steps.infer_config import ALL_OUTPUT_FILES as ALL_OUTPUT_FILES
from hdfd_cli.steps.infer_config import DEPTH_FILES as DEPTH_FILES
from hdfd_cli.steps.infer_config import LEGEND_FILE as LEGEND_FILE
from hdfd_cli.steps.infer_config import OUTPUT_FILES as OUTPUT_FILES
from hdfd_cli.steps.infer_config import SIDECAR as SIDECAR
from hdfd_cli.steps.infer_config import InferConfig as InferConfig
from hdfd_cli.triplets import Triplet, load_triplet

logger = logging.getLogger(__name__)

LoadedTriplet = Triplet
"""The name of `hdfd_cli.triplets.Triplet` before 0.2.0 (removed in 0.3.0)."""

COMPRESS_PNG = False
"""Deflate-compress ``disparity.png`` and the preview (True: OpenCV's default, its fastest
compressing setting, ~10× slower to write than stored; files 2× (noisy maps) to 5–30×
(smooth maps) smaller)."""


# ----------------------------------------------------------------------------- reading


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
                raise InputError(
                    f"{folder}: missing {name} image, which {method.name} "
                    f"({_arch_text(method)}) needs"
                )
            paths[name] = found
        sizes = {n: io.png_size(p) for n, p in paths.items()}
        known = {n: s for n, s in sizes.items() if s is not None}
        if len(set(known.values())) > 1:
            listing = ", ".join(f"{n} {w}×{h}" for n, (w, h) in known.items())
            raise InputError(f"{folder}: images differ in size ({listing})")


def _arch_text(method: Method) -> str:
    arch = getattr(method, "info", {}).get("arch")
    needs = "+".join(method.inputs)
    return f"arch {arch}, reads {needs}" if arch else f"reads {needs}"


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
        os.setpriority(
            os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + IO_THREAD_NICENESS
        )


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


def batches_by_size(loaded: Iterable[Triplet], batch_size: int):
    """Group triplets of equal size into batches of up to ``batch_size``, order kept per size."""
    buckets: dict[tuple[int, int], list[Triplet]] = {}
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
    # normalised, not resolved: ".." and "." get their real names, symlinks keep theirs
    absolute = [Path(os.path.abspath(t)) for t in triplets]
    names = [a.name for a in absolute]
    if len(set(names)) == len(names) and all(names):
        return {t: Path(a.name) for t, a in zip(triplets, absolute)}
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
        raise InputError(f"{out}: output folder is not writable ({err.strerror or err})") from None
    return out


def read_sidecar(folder: Path) -> dict[str, Any] | None:
    """A triplet's parsed ``disparity.json`` (written last: the outputs are complete), or
    None when it is missing, unreadable or not a JSON object."""
    try:
        sidecar = io.read_json(folder / SIDECAR)
    except (HdfdError, OSError):
        return None
    return sidecar if isinstance(sidecar, dict) else None


def done_by(folder: Path) -> dict[str, Any] | None:
    """The method (its ``describe()``) that completed a triplet's outputs, or None.

    Outputs are complete when the sidecar, written last, exists; it names the method that
    wrote them (checkpoint hash, precision, device...). A missing or unreadable sidecar: None.
    """
    return _written_by(read_sidecar(folder))


def _written_by(sidecar: dict[str, Any] | None) -> dict[str, Any] | None:
    written_by = sidecar.get("model") if sidecar is not None else None
    return written_by if isinstance(written_by, dict) else None


@dataclass(frozen=True)
class TripletOutcome:
    """What :func:`infer` reports per triplet (``on_triplet``), as soon as it is known.

    Attributes:
        triplet: the input triplet folder.
        files: its output files, in writing order: just written, or (``skipped``) those an
            earlier run left; empty when it failed.
        skipped: done by an earlier run with the same method, not redone.
        error: with ``keep_going``, the one-line reason it failed (else None).
    """

    triplet: Path
    files: tuple[Path, ...] = ()
    skipped: bool = False
    error: str | None = None


@dataclass(frozen=True)
class RunInfo:
    """What every sidecar of a run shares."""

    method: dict[str, Any]
    batch_size: int
    range_mode: str
    legend: bool = False
    point_frame: str = "rectified"
    legend_inside: bool = False
    min_confidence: float | None = None
    """``InferConfig.confidence_threshold``: None = no confidence map."""


def write_outputs(
    folder: Path,
    loaded: Triplet,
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
    """:func:`write_outputs`, also returning the map's own (min, max) px for a shared range.

    Raises:
        HdfdError: the map has infinite values, or no finite value at all (NaN marks an
            invalid pixel; a map of nothing but NaN is never a result, and nothing is
            written).
    """
    if np.isinf(disparity_px).any() or not np.isfinite(disparity_px).any():
        bad = float((~np.isfinite(disparity_px)).mean()) * 100.0
        raise HdfdError(
            f"{loaded.path}: the method produced a non-finite disparity at {bad:.1f} % of the "
            "pixels (corrupt weights or inputs?); nothing written for this triplet"
        )
    if loaded.valid is not None:  # rectify's black border: no image, no disparity
        disparity_px = np.where(loaded.valid, disparity_px, np.float32(np.nan))
    folder.mkdir(parents=True, exist_ok=True)
    stats = finite_stats(disparity_px)
    written = [
        io.write_pfm(folder / OUTPUT_FILES[0], disparity_px),
        io.write_disparity_png(folder / OUTPUT_FILES[1], disparity_px, COMPRESS_PNG),
    ]
    written += conf.write_depth_outputs(
        folder, loaded, disparity_px, run.min_confidence, run.point_frame, DEPTH_FILES
    )
    if sidecar:
        written += finish_outputs(folder, loaded, disparity_px, seconds, run, value_range, stats)
    logger.info("%s", describe_triplet_run(loaded, stats, seconds))
    return written, own_range(stats)


def describe_triplet_run(loaded: Triplet, stats: dict[str, Any], seconds: float) -> str:
    """One line (``-v``) per triplet: its name, the optics used and where they came from, what
    the stereo guard did, the disparity range written and the time per triplet."""
    parts = [str(loaded.path)]
    optics = loaded.optics
    if optics is not None:
        values = []
        if optics.focus_disparity_px is not None:
            values.append(f"d_f {optics.focus_disparity_px:.2f} px")
        if optics.k is not None:
            values.append(f"K {optics.k:.4f}")
        shown = f" ({', '.join(values)})" if values else ""
        parts.append(f"optics {optics.source}{shown}")
    if loaded.guard:
        share = loaded.guard.get("network_share")
        if loaded.guard.get("mode") == "sgm" and share is not None:
            reliable = 100 * loaded.guard.get("reliable_share", float("nan"))
            parts.append(
                f"guard sgm: {reliable:.0f} % matched reliably, network won "
                f"{100 * share:.0f} % of pixels"
            )
        elif share is not None:
            trusted = "trusted" if loaded.guard.get("network_trusted") else "not trusted"
            parts.append(f"guard: network {trusted}, {100 * share:.0f} % of pixels")
    if stats.get("min") is not None:
        parts.append(f"disparity {stats['min']:.2f}..{stats['max']:.2f} px")
    parts.append(f"{seconds:.2f} s")
    return "; ".join(parts)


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
    loaded: Triplet,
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
    written = [
        preview.write_preview(
            folder / OUTPUT_FILES[2],
            disparity_px,
            shown,
            run.legend_inside,
            loaded.camera,
            COMPRESS_PNG,
        )
    ]
    if run.legend:
        from hdfd_cli import pictures

        written.append(io.write_png(folder / LEGEND_FILE, pictures.disparity_legend(shown)))
    side = io.write_json(
        folder / SIDECAR, _sidecar(folder, loaded, disparity_px.shape, seconds, run, shown, stats)
    )
    return [*written, side]


def _sidecar(folder, loaded, size_hw, seconds, run: RunInfo, shown, stats) -> dict[str, Any]:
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
        "inputs": {n: _image_file(loaded, n) for n in loaded.images},
        "linear_inputs_srgb_encoded": list(loaded.linear_inputs),
        "optics": None if loaded.optics is None else loaded.optics.as_dict(),
        "guard": loaded.guard,
        "exposure_match": loaded.exposure,
        "outputs": {
            "disparity_pfm": {"file": OUTPUT_FILES[0], "unit": "px", "view": "left"},
            "disparity_png": {
                "file": OUTPUT_FILES[1],
                "scale": io.DISPARITY_PNG_SCALE,
                "invalid": 0,
            },
            "preview": {
                "file": OUTPUT_FILES[2],
                "colormap": "turbo",
                "range_px": [float(shown[0]), float(shown[1])],
                "range_mode": run.range_mode,
                "legend_inside": run.legend_inside,
            },
            **_optional_outputs(folder, loaded, run),
        },
        "disparity_px": dict(stats),
    }


def _image_file(loaded: Triplet, name: str) -> str:
    """The file name an input image was read from."""
    if loaded.image_paths and name in loaded.image_paths:
        return loaded.image_paths[name].name
    return io.find_image(loaded.path, name).name


def _optional_outputs(folder: Path, loaded: Triplet, run: RunInfo) -> dict[str, Any]:
    """Sidecar entries of the legend, confidence and depth files, when written."""
    entries: dict[str, Any] = {}
    if run.legend:
        entries["legend"] = {"file": LEGEND_FILE, "unit": "px"}
    if loaded.camera is not None:
        entries["depth_pfm"] = {
            "file": DEPTH_FILES[0],
            "unit": "m",
            "invalid": "NaN",
            "camera": loaded.camera.as_dict(),
        }
        entries["points_ply"] = {
            "file": DEPTH_FILES[1],
            "unit": "m",
            "frame": rig.POINT_FRAME_TEXT[run.point_frame],
        }
    for name, entry in conf.sidecar_entries(folder, run.min_confidence, loaded.camera).items():
        entries[name] = {**entries.get(name, {}), **entry}
    return entries


@writes_folder("out")  # one writer per output folder; orphans of a killed run removed
def infer(
    paths: Iterable[str | os.PathLike[str]],
    model: Method,
    out: str | os.PathLike[str],
    config: InferConfig = InferConfig(),
    progress: bool | None = None,
    on_triplet: Callable[[TripletOutcome], None] | None = None,
) -> list[Path]:
    """Predict disparity for every triplet under ``paths`` and write it under ``out``.

    Args:
        paths: triplet folders, dataset folders, parents of triplets, or glob patterns.
        model: a ``methods.ModelMethod`` (or any method, e.g. a baseline).
        out: output folder; one sub-folder per triplet.
        config: options.
        progress: tqdm ``disable`` semantics (None: only on a terminal; True: silent).
        on_triplet: called (in the calling thread) with each triplet's
            :class:`TripletOutcome`: skipped ones first, then each as soon as its files are
            written (with a shared preview range, once the range is known at the end).

    Returns:
        The files written, per triplet in ``OUTPUT_FILES`` order (skipped triplets absent).

    Raises:
        InputError: bad inputs (before anything is written where detectable up front).
        FormatError: an image cannot be decoded.
        IncompleteRunError: with ``keep_going``, at the end, when some triplets failed.
    """
    report = on_triplet or (lambda outcome: None)
    found = io.find_triplets(paths)
    names = output_names(found)  # from every triplet: the same folders whatever fails
    triplets, failed = _checked_inputs(found, model, config)
    for folder, reason in failed:
        _log_failure(folder, reason)
    total = len(triplets) + len(failed)
    if config.match_exposure and "defocus" not in model.inputs:
        logger.warning("--match-exposure ignored: %s does not read the defocused image", model.name)
    out_dir = prepare_output_folder(Path(out))
    method = model.describe()
    todo = _not_done(triplets, {t: out_dir / names[t] for t in triplets}, method, config, report)
    written: list[Path] = []
    if todo:
        range_mode = config.value_range if isinstance(config.value_range, str) else "fixed"
        run = RunInfo(
            method,
            config.batch_size,
            range_mode,
            config.legend,
            config.point_frame,
            config.legend_inside,
            config.confidence_threshold,
        )
        written = _run_pipeline(
            todo,
            model,
            {t: out_dir / names[t] for t in todo},
            run,
            config,
            progress,
            report,
            failed,
        )
    if failed:
        raise IncompleteRunError(failed, total)
    return written


def _not_done(triplets, folders, method: dict[str, Any], config: InferConfig, report) -> list[Path]:
    """The triplets to (re)do; the others are reported as skipped with their files.

    Done = the sidecar names this very method, every file asked for exists and the preview
    has the legend asked for and ``points.ply`` the confidence threshold; another model's
    outputs (or a run without ``--depth``/``--legend``/``--legend-inside``/``--confidence``)
    are redone.
    """
    sidecars = {t: None if config.overwrite else read_sidecar(folders[t]) for t in triplets}
    previous = {t: _written_by(sidecar) for t, sidecar in sidecars.items()}
    wanted = json.loads(json.dumps(method))
    threshold = config.confidence_threshold or 0.0  # of points.ply, with depth
    finished = {
        t
        for t in triplets
        if previous[t] == wanted
        and all((folders[t] / f).is_file() for f in config.outputs)
        and preview.legend_inside_of(sidecars[t]) == config.legend_inside
        and (not config.depth or conf.threshold_of(sidecars[t]) == threshold)
    }
    if finished:
        logger.info(
            "skipping %d triplet(s) already done with this model (use --overwrite to redo)",
            len(finished),
        )
    for folder in (t for t in triplets if t in finished):
        report(TripletOutcome(folder, _existing_outputs(folders[folder], config), skipped=True))
    todo = [t for t in triplets if t not in finished]
    stale = sum(previous[t] is not None for t in todo)
    if stale:
        logger.info("redoing %d triplet(s) done with another model", stale)
    return todo


def _checked_inputs(triplets: list[Path], method: Method, config: InferConfig):
    """:func:`check_inputs_present` (and, for depth, ``rectify.camera_for_depth``) per triplet:
    (good triplets, [(bad triplet, reason)]); without ``keep_going`` the first bad one
    raises."""
    if not config.keep_going:
        check_inputs_present(triplets, method)
        for folder in triplets if config.depth else ():
            rig.camera_for_depth(folder, config.focal_length_px, config.baseline_m)
        for folder in triplets if config.confidence_threshold is not None else ():
            conf.check_stereo_present(folder)
        return triplets, []
    good, failed = [], []
    for folder in triplets:
        try:
            check_inputs_present([folder], method)
            if config.depth:
                rig.camera_for_depth(folder, config.focal_length_px, config.baseline_m)
            if config.confidence_threshold is not None:
                conf.check_stereo_present(folder)
        except InputError as err:
            failed.append((folder, str(err)))
        else:
            good.append(folder)
    return good, failed


def _log_failure(folder: Path, reason: str) -> None:
    """One error line naming the triplet (``--keep-going`` goes on after it)."""
    named = reason if str(folder) in reason else f"{folder}: {reason}"
    logger.error("%s (left out, going on)", named)


def _existing_outputs(folder: Path, config: InferConfig) -> tuple[Path, ...]:
    """The output files of a finished triplet folder these options ask for, in writing
    order."""
    return tuple(folder / name for name in config.outputs if (folder / name).is_file())


def _run_pipeline(
    todo,
    method,
    folders,
    run,
    config: InferConfig,
    progress,
    report,
    failed: list[tuple[Path, str]],
) -> list[Path]:
    """Decode ahead, predict in same-size batches, encode behind; returns files in order.

    The main thread only runs the forward passes (and ``report``); every decode and encode
    (and the map statistics) happens in the pools. An error stops the run after the writes
    already queued have finished, so every triplet folder is either complete or without
    sidecar; with ``config.keep_going`` a triplet that fails to decode or write (an
    ``HdfdError``) is appended to ``failed`` instead, and the run goes on.
    """
    from tqdm import tqdm

    shared = config.value_range == "shared"
    fixed = config.value_range if isinstance(config.value_range, tuple) else None
    written: dict[Path, list[Path]] = {}
    pending: deque[tuple[Triplet, float, Future]] = deque()
    done: list[tuple[Triplet, float]] = []
    ranges: list[tuple[float, float]] = []

    def fail(folder: Path, err: HdfdError) -> None:
        if not config.keep_going:
            raise err
        failed.append((folder, str(err)))
        _log_failure(folder, str(err))
        report(TripletOutcome(folder, error=str(err)))

    def load(folder: Path) -> Triplet | tuple[Path, HdfdError]:
        try:
            item = load_triplet(folder, method.inputs, config.match_exposure)
            if getattr(method, "uses_optics", False):
                item = item.with_optics(config.optics)
            if config.depth:
                item = dataclasses.replace(
                    item,
                    camera=rig.camera_for_depth(
                        folder, config.focal_length_px, config.baseline_m, item.meta
                    ),
                )
            return item
        except HdfdError as err:
            if not config.keep_going:
                raise
            return folder, err

    def decoded(items):
        for item in items:
            if isinstance(item, tuple):
                fail(*item)
                bar.update(1)
            else:
                yield item

    def collect_one() -> None:
        item, seconds, future = pending.popleft()
        try:
            written[item.path], own = future.result()
        except HdfdError as err:
            fail(item.path, err)
            return
        ranges.append(own)
        done.append((dataclasses.replace(item, images=dict.fromkeys(item.images)), seconds))
        if not shared:
            report(TripletOutcome(item.path, tuple(written[item.path])))

    with (
        io_pool(config.workers, "hdfd-read") as readers,
        io_pool(config.workers, "hdfd-write") as writers,
        tqdm(total=len(todo), disable=progress, unit="triplet", desc="infer") as bar,
    ):
        loaded = prefetch(readers, todo, load, depth=config.batch_size + config.workers)
        if hasattr(method, "warm_up"):
            method.warm_up()  # overlaps with the first reads
        for batch in batches_by_size(decoded(loaded), config.batch_size):
            start = time.perf_counter()
            results = method_predict_with_optics(
                method, [item.images for item in batch], [item.optics for item in batch]
            )
            seconds = (time.perf_counter() - start) / len(batch)
            guards = getattr(method, "last_guards", None) or [None] * len(batch)
            for item, (disparity, used), guard in zip(batch, results, guards):
                light = dataclasses.replace(
                    item,
                    images=_kept_images(item, config),
                    optics=used or item.optics,
                    guard=guard,
                )
                future = writers.submit(
                    _write_triplet,
                    folders[item.path],
                    light,
                    disparity,
                    seconds,
                    run,
                    fixed,
                    not shared,
                )
                pending.append((light, seconds, future))
            while pending and (
                pending[0][2].done() or len(pending) > 2 * config.workers + config.batch_size
            ):
                collect_one()  # finished writes are reported at once, in order
            bar.update(len(batch))
            stop_if_terminated()
        while pending:
            collect_one()
        if shared and done:
            shared_range = (min(r[0] for r in ranges), max(r[1] for r in ranges))
            _finish_shared(writers, done, folders, run, written, shared_range, report)
    return [path for folder in todo if folder in written for path in written[folder]]


def _kept_images(item: Triplet, config: InferConfig) -> dict[str, Any]:
    """The images the writer still needs (the left one for the point cloud's colours, both
    views for the confidence); the others are dropped (names kept, for the sidecar) so
    decoded batches are freed early."""
    keep = {"left"} if config.depth else set()
    keep |= {"left", "right"} if config.confidence_threshold is not None else set()
    return {name: (image if name in keep else None) for name, image in item.images.items()}


def _finish_shared(pool, done, folders, run: RunInfo, written, shared_range, report) -> None:
    """Shared preview range (min..max over every map of the run): previews + sidecars,
    written by ``pool`` (the forward passes are over, so every core is free); each triplet
    is reported once its sidecar is written."""
    logger.info("shared preview range %.3f..%.3f px", *shared_range)

    def finish(item: Triplet, seconds: float) -> list[Path]:
        folder = folders[item.path]
        disparity = io.read_pfm(folder / OUTPUT_FILES[0])
        return finish_outputs(folder, item, disparity, seconds, run, shared_range)

    futures = [(item.path, pool.submit(finish, item, seconds)) for item, seconds in done]
    for path, future in futures:
        written[path] += future.result()
        report(TripletOutcome(path, tuple(written[path])))
