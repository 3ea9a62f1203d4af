"""Training-set synthesis: frame sources, the paper's defocus recipe, the dataset builder.

Sources (detected from the tree given as ``root``; ``None`` means procedural scenes):

* **FlyingThings3D, full release** ::

      <root>/frames_cleanpass[_webp]/TRAIN|TEST/A|B|C/NNNN/left|right/0006.png|.webp …
      <root>/frames_finalpass[_webp]/…            (``frames_pass="final"``)
      <root>/disparity/TRAIN|TEST/A|B|C/NNNN/left/0006.pfm …
      <root>/all_unused_files.txt                 (optional; listed frames are dropped)

* **FlyingThings3D, DispNet/FlowNet subset** ::

      <root>/train|val/image_clean|image_final/left|right/0000000.png|.webp
      <root>/train|val/disparity/left/0000000.pfm   (signed: negated when mostly negative)

  ``train`` → TRAIN, ``val`` → TEST.
* **Middlebury 2014** ::

      <root>/<Scene>[-perfect|-imperfect]/im0.png im1.png disp0GT.pfm|disp0.pfm

  (also one level deeper, e.g. MiddEval3 ``trainingQ/<Scene>/``). ``inf`` is invalid. Scenes
  under a folder whose name starts with ``test`` form TEST; otherwise a seeded
  ``test/(train+test)`` share of the scenes is held out as TEST.
* **Procedural** — `hdfd_cli.synth.scenes` (``render_stereo``: the left view and its disparity are
  the all-focus input, exactly like a FlyingThings3D frame).

Invalid ground truth (Middlebury's ``inf``) is filled **for rendering only**: each invalid pixel
takes the smaller (farther) of the nearest valid disparities to its left and right in the same
row (background fill, as for occlusions), rows without a valid pixel take the frame's smallest
valid disparity. The written ``disparity.pfm`` keeps ``inf``.

Frames whose valid disparity has a non-finite value (NaN, −inf; ``inf`` for FlyingThings3D),
a negative value, or a maximum ≥ ``max_disparity_px`` are skipped and counted by reason. That
limit defaults to the paper's 100 px for dataset trees; procedural scenes keep the paper's ratio
to the frame width by default (100 px × width / 960, e.g. 26.7 px at 256 px) and are drawn with
disparities up to 0.96 × the limit (any explicit limit included).

Recipe per sample (seeded from ``SeedSequence([seed, split_id, index])``): focus disparity
uniform in the frame's valid disparity range; largest kernel diameter N uniform over the odd
sizes 7…23 px, ``K = ((N − 1)/2) / max|d − d_f|``; Poisson noise (linear light) on the
defocused image and on both stereo views with one photon peak per sample (log-uniform
300–3000, 1000 for the ``paper`` preset), independent draws (exact Poisson below 20 photons,
the skew-corrected normal approximation above: `hdfd_cli.synth.defocus.add_poisson_noise`). Output
bytes depend only on the seed, never on the number of workers or shards.

Fixed optics (one camera instead of the paper's random focus and aperture per sample):
``focus_disparity_px`` fixes d_f, ``max_kernel_px`` fixes N, ``aperture_k`` fixes K itself
(the blur radius then follows the scene, ``r = K·|d − d_f|``, as it does in a real camera).
The random draws are made all the same, so the noise and everything else of sample i match
the default recipe with the same seed.

Modules: :mod:`~hdfd_cli.synth.synth_config` (the settings), :mod:`~hdfd_cli.synth.sources`
(frame sources and checks), :mod:`~hdfd_cli.synth.samples` (frame selection, one sample's recipe);
this module builds the dataset (locks, workers, manifest) and re-exports their public names.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import multiprocessing
import os
import re
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from hdfd_cli import __version__, io
from hdfd_cli.choices import SPLITS
from hdfd_cli.choices import SYNTH_PRESETS as PRESETS
from hdfd_cli.errors import InputError, Terminated
from hdfd_cli.limits import NOISE_PEAK_PHOTONS
from hdfd_cli.lock import LOCK_NAME, folder_lock, is_held, remove_orphans
from hdfd_cli.synth.defocus import DEFAULT_VIEW_SPACING_PX
from hdfd_cli.synth.samples import (
    Job,
    check_blur_radius,
    render_sample,
    run_job,
    sample_parameters,
    select_jobs,
)
from hdfd_cli.synth.sources import (
    LAYOUTS,
    FlyingThingsFull,
    FlyingThingsSubset,
    Frame,
    FrameRef,
    Middlebury,
    Procedural,
    Source,
    detect_source,
    fill_invalid_disparity,
    frame_problem,
)
from hdfd_cli.synth.synth_config import (
    DEFAULT_MAX_DISPARITY_PX,
    KERNEL_SIZES_PX,
    SPLIT_IDS,
    SynthConfig,
    resolved_max_disparity_px,
)

__all__ = [
    "DEFAULT_MAX_DISPARITY_PX",
    "KERNEL_SIZES_PX",
    "LAYOUTS",
    "PRESETS",
    "SPLITS",
    "SPLIT_IDS",
    "FlyingThingsFull",
    "FlyingThingsSubset",
    "Frame",
    "FrameRef",
    "Job",
    "Middlebury",
    "Procedural",
    "Source",
    "SynthConfig",
    "SynthSummary",
    "detect_source",
    "fill_invalid_disparity",
    "frame_problem",
    "render_sample",
    "resolved_max_disparity_px",
    "sample_parameters",
    "select_jobs",
    "synthesize",
    "synthesize_image",
]


log = logging.getLogger(__name__)


@dataclass
class SynthSummary:
    """What `synthesize` did."""

    out: Path
    written: int
    already_done: int
    counts: dict[str, int]
    skipped: dict[str, dict[str, int]]
    manifest: Path | None


def synthesize(
    root: str | os.PathLike[str] | None,
    out: str | os.PathLike[str],
    config: SynthConfig,
    progress: bool | None = None,
) -> SynthSummary:
    """Build (or resume) a dataset of triplets under ``out/train`` and ``out/test``.

    A sample is finished iff its ``meta.json`` exists (written last); finished samples are
    skipped unless ``config.overwrite``. ``manifest.json`` is written last, once every sample
    of both splits exists (so the last shard to finish writes it).

    Args:
        root: dataset tree (FlyingThings3D full/subset, Middlebury 2014) or None (procedural).
        out: output folder.
        config: see `SynthConfig`.
        progress: tqdm's ``disable`` (None = only on a terminal, True = never).

    Raises:
        InputError: unknown layout, bad shard, or no usable frame.
    """
    _check_config(config, procedural=root is None)
    config = replace(config, max_disparity_px=resolved_max_disparity_px(config, root is None))
    out_dir = Path(out)
    source = detect_source(Path(root) if root is not None else None, config)
    jobs, skipped = select_jobs(source, config)
    with _dataset_lock(out_dir, config.shard):
        return _synthesize_locked(source, jobs, skipped, out_dir, config, progress)


def _lock_name(shard: tuple[int, int]) -> str:
    """One lock per shard: the shards of one dataset write side by side."""
    return LOCK_NAME if shard == (0, 1) else f".hdfd.shard-{shard[0]}-of-{shard[1]}.lock"


@contextlib.contextmanager
def _dataset_lock(out_dir: Path, shard: tuple[int, int]) -> Iterator[None]:
    """The locks of one writer of ``out_dir``: an unsharded run holds the folder's lock
    alone; a shard holds it shared with the other shards, and its own shard's lock.

    So an unsharded run and a shard never write one folder together, nor two runs of one
    shard, nor shards of different counts (``0/2`` and ``0/3`` both write sample 0).

    Raises:
        InputError: one of those is running.
    """
    if shard == (0, 1):
        with folder_lock(out_dir):
            yield
        return
    with folder_lock(out_dir, shared=True), folder_lock(out_dir, _lock_name(shard)) as mine:
        for other in sorted(out_dir.glob(".hdfd.shard-*-of-*.lock")):
            count = re.fullmatch(r"\.hdfd\.shard-\d+-of-(\d+)\.lock", other.name)
            if other != mine and count and int(count[1]) != shard[1] and is_held(other):
                raise InputError(
                    f"{out_dir}: a shard of another count ({other.name}) is writing this "
                    f"folder; every shard of a dataset needs the same n (here {shard[1]})"
                )
        yield


def _synthesize_locked(
    source, jobs, skipped, out_dir: Path, config: SynthConfig, progress
) -> SynthSummary:
    """`synthesize` once the output folder's (shard's) lock is held."""
    mine = [j for j in jobs if j.index % config.shard[1] == config.shard[0]]
    _remove_leftovers(out_dir, jobs, mine, config.shard)
    if config.overwrite:
        (out_dir / "manifest.json").unlink(missing_ok=True)
    todo = [j for j in mine if config.overwrite or not _done(out_dir, j)]
    log.info(
        "%s: %d samples, %d to render (%d done)",
        source.name,
        len(mine),
        len(todo),
        len(mine) - len(todo),
    )
    for split in SPLITS:
        (out_dir / split).mkdir(parents=True, exist_ok=True)
    _execute(source, todo, out_dir, config, progress)
    manifest = None
    if all(_done(out_dir, j) for j in jobs):
        manifest = _write_manifest(out_dir, source, jobs, skipped, config)
    counts = {s: sum(j.split == s for j in jobs) for s in SPLITS}
    return SynthSummary(out_dir, len(todo), len(mine) - len(todo), counts, skipped, manifest)


def _remove_leftovers(
    out_dir: Path, jobs: list[Job], mine: list[Job], shard: tuple[int, int]
) -> None:
    """Delete what killed runs left (temp files) and samples this dataset no longer has.

    Temporary files go from the folders this shard writes (everywhere for an unsharded run).
    A sample folder ``<split>/NNNNNN`` that is not one of ``jobs`` (an earlier run asked for
    more samples) is removed, so the folder holds exactly the manifest's samples.
    """
    if shard == (0, 1):
        orphans = remove_orphans(out_dir)
    else:
        orphans = [p for j in mine for p in remove_orphans(out_dir / j.split / j.name)]
    for orphan in orphans:
        log.info("removed %s (left by a killed run)", orphan)
    names = {(j.split, j.name) for j in jobs}
    for split in SPLITS:
        folder = out_dir / split
        stale = (
            [
                c
                for c in sorted(folder.iterdir())
                if c.is_dir() and (split, c.name) not in names and re.fullmatch(r"\d{6}", c.name)
            ]
            if folder.is_dir()
            else []
        )
        for sample in stale:
            shutil.rmtree(sample, ignore_errors=True)
        if stale:
            log.warning(
                "%s: removed %d samples beyond the %d asked for (%s ... %s)",
                folder,
                len(stale),
                sum(j.split == split for j in jobs),
                stale[0].name,
                stale[-1].name,
            )


def _check_config(config: SynthConfig, procedural: bool = False) -> None:
    i, n = config.shard
    if n < 1 or not 0 <= i < n:
        raise InputError(f"bad shard {i}/{n}: need 0 ≤ i < n")
    if config.preset not in PRESETS:
        raise InputError(f"unknown preset {config.preset!r}; expected one of {PRESETS}")
    if config.frames_pass not in ("clean", "final"):
        raise InputError(f"unknown pass {config.frames_pass!r}; expected clean or final")
    if config.train < 0 or config.test < 0 or config.workers < 1:
        raise InputError("train/test counts must be ≥ 0 and workers ≥ 1")
    if config.train == 0 and config.test == 0:
        raise InputError("nothing to synthesize: the train and test counts are both 0")
    if procedural:
        from hdfd_cli.synth.scenes import PRESETS as SCENE_PRESETS

        if config.scene_preset not in SCENE_PRESETS:
            raise InputError(
                f"unknown scene preset {config.scene_preset!r}; choose from "
                f"{', '.join(SCENE_PRESETS)}"
            )
    if config.max_disparity_px is not None and not config.max_disparity_px > 0:
        raise InputError(f"max disparity must be positive, got {config.max_disparity_px}")
    if config.max_kernel_px is not None and config.aperture_k is not None:
        raise InputError("give a fixed largest kernel or a fixed aperture K, not both")
    if config.max_kernel_px is not None and config.max_kernel_px < 1:
        raise InputError(f"largest kernel must be at least 1 px, got {config.max_kernel_px}")
    if config.aperture_k is not None and not config.aperture_k >= 0:
        raise InputError(f"aperture K must be ≥ 0, got {config.aperture_k}")
    low, high = NOISE_PEAK_PHOTONS
    if config.noise_peak is not None and not low <= config.noise_peak <= high:
        raise InputError(f"noise peak must be {low:g} to {high:g} photons, got {config.noise_peak}")


def _done(out_dir: Path, job: Job) -> bool:
    return (out_dir / job.split / job.name / "meta.json").is_file()


def _execute(source, todo, out_dir, config, progress) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="synth", unit="sample", disable=progress)
    try:
        for _ in _results(source, todo, out_dir, config):
            bar.update(1)
    finally:
        bar.close()


def _results(source, todo, out_dir, config) -> Iterator[str]:
    if config.workers == 1 or len(todo) <= 1:
        for job in todo:
            yield run_job(source, job, str(out_dir), config)
        return
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        config.workers, mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(),)
    ) as pool:
        futures = [pool.submit(run_job, source, job, str(out_dir), config) for job in todo]
        try:
            for fut in concurrent.futures.as_completed(futures):
                yield fut.result()
        except BaseException as err:
            for fut in futures:
                fut.cancel()
            if isinstance(err, KeyboardInterrupt | Terminated):
                _stop_workers(pool)  # no sample finishes after the lock is released
                remove_orphans(out_dir)  # what they were writing (the lock is still ours)
            raise


def _stop_workers(pool: concurrent.futures.ProcessPoolExecutor, wait_s: float = 10.0) -> None:
    """SIGTERM the pool's workers (interrupted run) and wait up to ``wait_s`` for them to
    exit, so that nothing writes after this returns; the pool then finds them gone and
    shuts down at once. Their half-written temporaries are left for the caller."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for process in processes:
        with contextlib.suppress(OSError, AttributeError):
            process.terminate()
    deadline = time.monotonic() + wait_s
    for process in processes:
        with contextlib.suppress(OSError, AttributeError, AssertionError):
            process.join(max(deadline - time.monotonic(), 0.0))


def _init_worker(parent_pid: int | None = None) -> None:
    """One thread per worker process (the parallelism is across processes), and a worker
    that dies with its parent: a SIGKILLed ``synth`` leaves no writer behind (Linux:
    ``PR_SET_PDEATHSIG``; a parent already gone by then ends the worker at once)."""
    import cv2

    cv2.setNumThreads(1)
    if parent_pid is not None:
        _die_with_parent(parent_pid)


def _die_with_parent(parent_pid: int) -> None:
    """Ask the kernel to SIGKILL this process when its parent exits (Linux only)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() != parent_pid:
        os._exit(1)


def _write_manifest(out_dir, source, jobs, skipped, config) -> Path:
    params = asdict(replace(config, workers=1, shard=(0, 1), overwrite=False))
    params.pop("workers"), params.pop("shard"), params.pop("overwrite")
    manifest = {
        "hdfd_version": __version__,
        **source.describe(),
        "counts": {s: sum(j.split == s for j in jobs) for s in SPLITS},
        "requested": {"train": config.train, "test": config.test},
        "skipped": skipped,
        "parameters": params,
        "noise_peak_range_photons": config.noise_peak_range(),
        "samples": {
            s: [{"name": j.name, "frame": j.frame.frame_id} for j in jobs if j.split == s]
            for s in SPLITS
        },
    }
    return io.write_json(out_dir / "manifest.json", manifest)


def synthesize_image(
    image: str | os.PathLike[str],
    disparity: str | os.PathLike[str],
    out: str | os.PathLike[str],
    focus_disparity_px: float,
    max_kernel_px: int,
    noise_peak: float | None = None,
    seed: int = 0,
    renderer: str = "virtual",
    view_spacing_px: float = DEFAULT_VIEW_SPACING_PX,
    bits: int = 16,
) -> Path:
    """Render one defocused image with exactly the given parameters and write it.

    ``max_kernel_px`` N is the largest kernel diameter: ``r_max = (N − 1)/2``,
    ``K = r_max / max|d − F|`` over the valid pixels. Disparity: PFM or 16-bit disparity PNG;
    invalid pixels are filled for rendering by the documented rule. Noise, when a peak is
    given, is Poisson in linear light from ``default_rng(seed)``.
    """
    from hdfd_cli.color import linear_to_srgb, srgb_to_linear
    from hdfd_cli.synth import defocus

    io.check_output_image(out, bits)  # before any work
    low, high = NOISE_PEAK_PHOTONS
    if noise_peak is not None and not low <= noise_peak <= high:
        raise InputError(f"noise peak must be {low:g} to {high:g} photons, got {noise_peak}")
    rgb = io.read_image(image)
    dpath = Path(disparity)
    d = io.read_pfm(dpath) if dpath.suffix.lower() == ".pfm" else io.read_disparity_png(dpath)
    if d.ndim == 3:
        d = d[:, :, 0]
    if d.shape != rgb.shape[:2]:
        raise InputError(
            f"{dpath}: disparity {d.shape[1]}×{d.shape[0]} does not match "
            f"{image} ({rgb.shape[1]}×{rgb.shape[0]})"
        )
    _check_image_disparity(dpath, d)
    filled = fill_invalid_disparity(d)
    aperture_k = defocus.aperture_from_max_kernel(filled, focus_disparity_px, max_kernel_px)
    check_blur_radius(filled, focus_disparity_px, aperture_k, image)
    lin = defocus.defocus_linear(
        srgb_to_linear(rgb), filled, focus_disparity_px, aperture_k, renderer, view_spacing_px
    )
    lin = np.clip(lin, 0.0, 1.0)
    if noise_peak is not None:
        lin = defocus.add_poisson_noise(lin, noise_peak, np.random.default_rng(seed))
    try:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{out}: cannot create its folder ({err.strerror or err})") from None
    return io.write_image(out, linear_to_srgb(lin).astype(np.float32), bits=bits)


def _check_image_disparity(path: Path, disparity_px: np.ndarray) -> None:
    """The rule of ``evaluate`` and ``train`` (`hdfd_cli.io.read_triplet`): finite values
    positive, at least one finite pixel; and ``train``'s: none above the width.

    Raises:
        InputError: no finite pixel, a negative one, or one above the image width.
    """
    finite = np.isfinite(disparity_px)
    if not finite.any():
        raise InputError(f"{path}: disparity has no valid (finite) pixel")
    if (disparity_px[finite] < 0).any():
        raise InputError(f"{path}: disparity has negative values (expected positive px)")
    io.check_disparity_within_width(path, disparity_px)
