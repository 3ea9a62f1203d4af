"""The samples of a dataset: the seeded choice of usable frames per split (:func:`select_jobs`)
and one sample's recipe, its parameters drawn (:func:`sample_parameters`), rendered
(:func:`render_sample`) and written (:func:`run_job`, the worker body).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import __version__, io
from hdfd_cli.choices import SPLITS
from hdfd_cli.errors import InputError
from hdfd_cli.synth.sources import (
    FlyingThingsSubset,
    Frame,
    FrameRef,
    Procedural,
    Source,
    fill_invalid_disparity,
    frame_problem,
)
from hdfd_cli.synth.synth_config import (
    KERNEL_SIZES_PX,
    SPLIT_IDS,
    SynthConfig,
    resolved_max_disparity_px,
)

log = logging.getLogger("hdfd_cli.synth.datasets")
"""Messages keep the logger name they had before the module was split."""


@dataclass(frozen=True)
class Job:
    """One sample to write: split, index within the split, and its frame."""

    split: str
    index: int
    frame: FrameRef

    @property
    def name(self) -> str:
        return f"{self.index:06d}"


def select_jobs(source: Source, config: SynthConfig) -> tuple[list[Job], dict]:
    """Seeded draw of usable frames per split, and skip counts.

    File sources: the split's frames in a seeded random order are screened one after another
    (disparity read and checked) until ``train``/``test`` usable frames are found; rejected
    frames are counted by reason. Procedural frames are always usable.

    Raises:
        InputError: a split has fewer usable frames than asked for (nothing is written).
    """
    jobs, skipped = [], {}
    for split in SPLITS:
        want = config.train if split == "train" else config.test
        refs = source.frames(split) if want > 0 else []
        counts: Counter[str] = Counter()
        extra = getattr(source, "unused_count", {}).get(split, 0)
        if extra:
            counts["listed in all_unused_files.txt"] = extra
        chosen = _screen(source, refs, want, config, split, counts)
        if len(chosen) < want:
            reasons = "; ".join(f"{n} {r}" for r, n in sorted(counts.items())) or "none"
            raise InputError(
                f"{source.root}: only {len(chosen)} usable {split} frames, asked for {want} "
                f"(skipped: {reasons}); ask for at most {len(chosen)}"
            )
        jobs += [Job(split, i, ref) for i, ref in enumerate(chosen)]
        skipped[split] = dict(sorted(counts.items()))
    return jobs, skipped


def _screen(source, refs, want, config, split, counts) -> list[FrameRef]:
    if isinstance(source, Procedural):
        return refs[:want]
    order = np.random.default_rng([config.seed, SPLIT_IDS[split], 0]).permutation(len(refs))
    chosen = []
    for i in order:
        if len(chosen) >= want:
            break
        ref = refs[int(i)]
        try:
            disparity = io.read_pfm(ref.disparity)
        except Exception as err:
            log.info("%s: unreadable (%s)", ref.disparity, err)
            counts["unreadable disparity"] += 1
            continue
        if disparity.ndim == 3:
            disparity = disparity[:, :, 0]
        if isinstance(source, FlyingThingsSubset) or ref.negate:
            finite = disparity[np.isfinite(disparity)]
            if finite.size and np.median(finite) < 0:
                disparity = -disparity
        problem = frame_problem(
            disparity, resolved_max_disparity_px(config, False), source.invalid_is_inf
        )
        if problem:
            counts[problem] += 1
            continue
        chosen.append(ref)
    return chosen


def sample_parameters(
    config: SynthConfig, split: str, index: int, disparity_filled: np.ndarray
) -> dict[str, Any]:
    """Draw focus, largest kernel, K and noise peak for one sample (deterministic).

    Fixed optics in ``config`` replace the drawn values; the draws are made all the same, so
    the rest of the sample (noise peak, noise) is that of the default recipe.
    """
    seq = np.random.SeedSequence([config.seed, SPLIT_IDS[split], index])
    rng = np.random.default_rng(seq.spawn(1)[0])
    lo, hi = float(disparity_filled.min()), float(disparity_filled.max())
    focus = float(rng.uniform(lo, hi))
    max_kernel = int(rng.choice(KERNEL_SIZES_PX))
    peak_range = config.noise_peak_range()
    peak = None
    if peak_range is not None:
        a, b = (math.log(v) for v in peak_range)
        peak = float(math.exp(rng.uniform(a, b))) if b > a else float(peak_range[0])
    if config.focus_disparity_px is not None:
        focus = float(config.focus_disparity_px)
    if config.max_kernel_px is not None:
        max_kernel = int(config.max_kernel_px)
    span = max(abs(hi - focus), abs(focus - lo))
    if config.aperture_k is not None:
        aperture_k = float(config.aperture_k)
        max_radius = aperture_k * span
        max_kernel = 2 * math.ceil(max_radius) + 1  # the odd kernel that holds r_max
    else:
        aperture_k = (max_kernel - 1) / 2 / span if span > 1e-6 else 0.0
        max_radius = (max_kernel - 1) / 2
    return {
        "focus_disparity_px": focus,
        "max_kernel_px": max_kernel,
        "max_blur_radius_px": max_radius,
        "K": aperture_k,
        "noise_peak_photons": peak,
        "seed": [config.seed, SPLIT_IDS[split], index],
    }


def check_blur_radius(
    disparity_px: np.ndarray, focus_disparity_px: float, aperture_k: float, what: object
) -> None:
    """Refuse optics whose largest blur radius ``K·max|d − d_f|`` exceeds the image's larger
    side: such a blur spreads every pixel over the whole frame, and its kernel (a 1e300 K,
    a 10^6 px --max-kernel) would not fit in memory or take hours to render.

    Raises:
        InputError: naming the radius, the image size and the options that set it.
    """
    from hdfd_cli.synth.defocus import max_abs_defocus_px

    h, w = disparity_px.shape[:2]
    with np.errstate(over="ignore", invalid="ignore"):
        radius = float(aperture_k) * max_abs_defocus_px(disparity_px, focus_disparity_px)
    if not radius <= max(h, w):
        raise InputError(
            f"{what}: the largest blur radius would be {radius:.4g} px, more than the image "
            f"({w}×{h} px); lower --max-kernel or --aperture-k"
        )


def render_sample(
    frame: Frame, params: dict[str, Any], config: SynthConfig, split: str, index: int
) -> io.Triplet:
    """Defocus and noise for one frame with the given parameters; returns the triplet."""
    from hdfd_cli.color import linear_to_srgb, srgb_to_linear
    from hdfd_cli.synth import defocus

    filled = fill_invalid_disparity(frame.disparity_px)
    what = f"sample {split}/{index:06d}"
    check_blur_radius(filled, params["focus_disparity_px"], params["K"], what)
    left_lin = srgb_to_linear(frame.left)
    right_lin = srgb_to_linear(frame.right)
    blurred = defocus.defocus_linear(
        left_lin,
        filled,
        params["focus_disparity_px"],
        params["K"],
        config.renderer,
        config.view_spacing_px,
    )
    images = [np.clip(blurred, 0.0, 1.0), left_lin, right_lin]
    if params["noise_peak_photons"] is not None:
        seq = np.random.SeedSequence([config.seed, SPLIT_IDS[split], index])
        streams = seq.spawn(4)[1:]
        images = [
            defocus.add_poisson_noise(img, params["noise_peak_photons"], np.random.default_rng(s))
            for img, s in zip(images, streams, strict=True)
        ]
    defocused, left, right = (linear_to_srgb(img).astype(np.float32) for img in images)
    return io.Triplet(
        left=left, right=right, defocus=defocused, disparity=frame.disparity_px.astype(np.float32)
    )


def _sample_meta(source_info, job: Job, params, frame: Frame, config: SynthConfig) -> dict:
    d = frame.disparity_px[np.isfinite(frame.disparity_px)]
    return {
        **source_info,
        "frame": job.frame.frame_id,
        "split": job.split,
        "index": job.index,
        **params,
        "renderer": config.renderer,
        "view_spacing_px": config.view_spacing_px,
        "noise": params["noise_peak_photons"] is not None,
        "noise_space": "linear",
        "disparity_range_px": [float(d.min()), float(d.max())],
        "size": [int(frame.left.shape[1]), int(frame.left.shape[0])],
        "frame_meta": frame.meta,
        "hdfd_version": __version__,
    }


def run_job(source: Source, job: Job, out: str, config: SynthConfig) -> str:
    """Worker body: load, render, write ``out/<split>/<index>``; returns the sample folder."""
    frame = source.load(job.frame)
    limit = resolved_max_disparity_px(config, isinstance(source, Procedural))
    problem = frame_problem(frame.disparity_px, limit, source.invalid_is_inf)
    if problem:
        raise InputError(f"{job.frame.frame_id}: {problem} (changed since screening?)")
    filled = fill_invalid_disparity(frame.disparity_px)
    params = sample_parameters(config, job.split, job.index, filled)
    triplet = render_sample(frame, params, config, job.split, job.index)
    triplet.meta = _sample_meta(source.describe(), job, params, frame, config)
    folder = Path(out) / job.split / job.name
    io.write_triplet(folder, triplet, bits=config.bits)
    return str(folder)
