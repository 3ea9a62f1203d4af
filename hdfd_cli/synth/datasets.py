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
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import multiprocessing
import os
import re
import shutil
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import __version__, io
from hdfd_cli.choices import SPLITS as SPLITS
from hdfd_cli.choices import SYNTH_PRESETS as PRESETS
from hdfd_cli.errors import InputError
from hdfd_cli.lock import LOCK_NAME, folder_lock, remove_orphans
from hdfd_cli.synth.defocus import DEFAULT_VIEW_SPACING_PX

log = logging.getLogger(__name__)

SPLIT_IDS = {"train": 0, "test": 1}
KERNEL_SIZES_PX = tuple(range(7, 24, 2))
LAYOUTS = (
    "FlyingThings3D full (frames_cleanpass|frames_finalpass[_webp]/TRAIN|TEST/… + disparity/…)",
    "FlyingThings3D subset (train|val/image_clean|image_final/left + train|val/disparity/left)",
    "Middlebury 2014 (<scene>/im0.png, im1.png, disp0GT.pfm or disp0.pfm)",
)
_IMAGE_SUFFIXES = (".png", ".webp")
DEFAULT_MAX_DISPARITY_PX = 100.0
"""The paper's frame filter (FlyingThings3D, 960 px wide): maximum disparity below this."""
_SCENE_ATTEMPTS = 8


@dataclass(frozen=True)
class SynthConfig:
    """How `synthesize` builds a dataset.

    Attributes:
        train, test: samples per split.
        seed: global seed (frame selection and every per-sample draw).
        workers: processes (1 = in-process).
        shard: ``(i, n)``: this run writes samples whose index ≡ i (mod n) of each split.
        overwrite: redo finished samples.
        preset: ``default`` (noise peak log-uniform 300–3000) or ``paper`` (peak 1000).
        noise: False builds the clean set (no Poisson noise anywhere).
        noise_peak: one photon peak for every sample (overrides ``preset``; e.g. a low
            peak builds a harder, noisier test set).
        focus_disparity_px: fixed focus disparity d_f, px (None: uniform per sample).
        max_kernel_px: fixed largest kernel diameter N, px (None: drawn from 7…23).
        aperture_k: fixed K, px of blur radius per px of |d − d_f| (None: from N); not
            together with ``max_kernel_px``.
        renderer: `hdfd_cli.synth.defocus.RENDERERS` name.
        view_spacing_px: lens-sample spacing of the virtual renderer.
        max_disparity_px: frames whose maximum disparity reaches this are skipped; None:
            `DEFAULT_MAX_DISPARITY_PX`, scaled by width/960 for procedural scenes (see
            `resolved_max_disparity_px`).
        frames_pass: FlyingThings3D render pass, ``clean`` or ``final``.
        scene_preset: procedural scene preset (`hdfd_cli.synth.scenes.PRESETS`).
        size: procedural frame size ``(width, height)`` px.
        bits: PNG bit depth of the written images.
    """

    train: int = 750
    test: int = 160
    seed: int = 0
    workers: int = 1
    shard: tuple[int, int] = (0, 1)
    overwrite: bool = False
    preset: str = "default"
    noise: bool = True
    noise_peak: float | None = None
    focus_disparity_px: float | None = None
    max_kernel_px: int | None = None
    aperture_k: float | None = None
    renderer: str = "virtual"
    view_spacing_px: float = DEFAULT_VIEW_SPACING_PX
    max_disparity_px: float | None = None
    frames_pass: str = "clean"
    scene_preset: str = "flying"
    size: tuple[int, int] = (960, 540)
    bits: int = 16

    def noise_peak_range(self) -> tuple[float, float] | None:
        """(low, high) photon peak, log-uniform; None without noise."""
        if not self.noise:
            return None
        if self.noise_peak is not None:
            return (float(self.noise_peak), float(self.noise_peak))
        return (1000.0, 1000.0) if self.preset == "paper" else (300.0, 3000.0)


def resolved_max_disparity_px(config: SynthConfig, procedural: bool) -> float:
    """The frame filter's limit (px): ``config.max_disparity_px``, or by default the paper's
    `DEFAULT_MAX_DISPARITY_PX`, for procedural scenes scaled to the frame width
    (``100 · width / 960``) so that small frames keep the paper's disparity-to-width ratio.
    """
    if config.max_disparity_px is not None:
        return float(config.max_disparity_px)
    if procedural:
        return DEFAULT_MAX_DISPARITY_PX * config.size[0] / 960.0
    return DEFAULT_MAX_DISPARITY_PX


@dataclass(frozen=True)
class FrameRef:
    """One input frame: its split, a stable id, and its files (paths None for procedural)."""

    split: str
    frame_id: str
    left: str | None = None
    right: str | None = None
    disparity: str | None = None
    negate: bool = False


@dataclass
class Frame:
    """A loaded frame: sRGB views ``(H, W, 3)``, disparity ``(H, W)`` (inf where invalid)."""

    left: np.ndarray
    right: np.ndarray
    disparity_px: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class SynthSummary:
    """What `synthesize` did."""

    out: Path
    written: int
    already_done: int
    counts: dict[str, int]
    skipped: dict[str, dict[str, int]]
    manifest: Path | None


# ----------------------------------------------------------------------------- sources


class Source:
    """A frame source: ``name``, ``frames(split)`` (deterministic order), ``load(ref)``."""

    name = "source"
    invalid_is_inf = False

    def __init__(self, root: Path | None, config: SynthConfig):
        self.root = root
        self.config = config

    def frames(self, split: str) -> list[FrameRef]:
        raise NotImplementedError

    def load(self, ref: FrameRef) -> Frame:
        left = io.read_image(ref.left)
        right = io.read_image(ref.right)
        disparity = io.read_pfm(ref.disparity)
        if disparity.ndim == 3:
            disparity = disparity[:, :, 0]
        if ref.negate:
            disparity = -disparity
        if left.shape != right.shape or left.shape[:2] != disparity.shape:
            raise InputError(f"{ref.left}: left, right and disparity differ in size")
        return Frame(left, right, disparity.astype(np.float32))

    def describe(self) -> dict[str, Any]:
        return {"source": self.name, "root": str(self.root) if self.root else None}


class FlyingThingsFull(Source):
    """FlyingThings3D full release (see module docstring)."""

    name = "flyingthings3d"

    def _frames_dir(self) -> Path:
        base = f"frames_{self.config.frames_pass}pass"
        for cand in (base, base + "_webp"):
            if (self.root / cand).is_dir():
                return self.root / cand
        raise InputError(f"{self.root}: no {base}/ or {base}_webp/ folder")

    def _unused(self) -> set[str]:
        path = self.root / "all_unused_files.txt"
        if not path.is_file():
            return set()
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        return {Path(line.strip()).with_suffix("").as_posix() for line in lines if line.strip()}

    def frames(self, split: str) -> list[FrameRef]:
        frames_dir, unused = self._frames_dir(), self._unused()
        sub = "TRAIN" if split == "train" else "TEST"
        refs, self.unused_count = [], getattr(self, "unused_count", {})
        dropped = 0
        for left in sorted((frames_dir / sub).glob("*/*/left/*")):
            if left.suffix.lower() not in _IMAGE_SUFFIXES:
                continue
            rel = left.relative_to(frames_dir).with_suffix("")
            if rel.as_posix() in unused:
                dropped += 1
                continue
            right = left.parent.parent / "right" / left.name
            disp = self.root / "disparity" / rel.with_suffix(".pfm")
            if right.is_file() and disp.is_file():
                refs.append(FrameRef(split, rel.as_posix(), str(left), str(right), str(disp)))
        self.unused_count[split] = dropped
        return refs


class FlyingThingsSubset(Source):
    """FlyingThings3D DispNet/FlowNet subset (see module docstring)."""

    name = "flyingthings3d-subset"

    def frames(self, split: str) -> list[FrameRef]:
        part = self.root / ("train" if split == "train" else "val")
        kind = "image_clean" if self.config.frames_pass == "clean" else "image_final"
        refs = []
        for left in sorted((part / kind / "left").glob("*")):
            if left.suffix.lower() not in _IMAGE_SUFFIXES:
                continue
            right = part / kind / "right" / left.name
            disp = part / "disparity" / "left" / (left.stem + ".pfm")
            if right.is_file() and disp.is_file():
                fid = f"{part.name}/{left.stem}"
                refs.append(FrameRef(split, fid, str(left), str(right), str(disp)))
        return refs

    def load(self, ref: FrameRef) -> Frame:
        frame = super().load(ref)
        d = frame.disparity_px
        finite = d[np.isfinite(d)]
        if finite.size and np.median(finite) < 0:  # the subset stores signed displacement
            frame.disparity_px = -d
            frame.meta["disparity_negated"] = True
        return frame


class Middlebury(Source):
    """Middlebury 2014 scenes (see module docstring)."""

    name = "middlebury2014"
    invalid_is_inf = True

    def _scenes(self) -> list[Path]:
        found = []
        for im0 in (
            sorted(self.root.glob("im0.png"))
            + sorted(self.root.glob("*/im0.png"))
            + sorted(self.root.glob("*/*/im0.png"))
        ):
            folder = im0.parent
            if (folder / "im1.png").is_file() and _middlebury_gt(folder) is not None:
                found.append(folder)
        return found

    def frames(self, split: str) -> list[FrameRef]:
        scenes = self._scenes()
        marked = [s for s in scenes if _under_test_folder(s, self.root)]
        if marked:
            chosen = marked if split == "test" else [s for s in scenes if s not in marked]
        else:
            order = np.random.default_rng([self.config.seed, 7]).permutation(len(scenes))
            total = max(self.config.train + self.config.test, 1)
            n_test = min(len(scenes), round(len(scenes) * self.config.test / total))
            test_set = {scenes[i] for i in order[:n_test]}
            chosen = [s for s in scenes if (s in test_set) == (split == "test")]
        return [
            FrameRef(
                split,
                s.relative_to(self.root).as_posix() or s.name,
                str(s / "im0.png"),
                str(s / "im1.png"),
                str(_middlebury_gt(s)),
            )
            for s in chosen
        ]


def _middlebury_gt(folder: Path) -> Path | None:
    for name in ("disp0GT.pfm", "disp0.pfm"):
        if (folder / name).is_file():
            return folder / name
    return None


def _under_test_folder(scene: Path, root: Path) -> bool:
    parts = scene.relative_to(root).parts[:-1]
    return any(p.lower().startswith("test") for p in parts)


class Procedural(Source):
    """Built-in procedural scenes (`hdfd_cli.synth.scenes`); an unlimited supply per split."""

    name = "procedural"

    def frames(self, split: str) -> list[FrameRef]:
        count = self.config.train if split == "train" else self.config.test
        return [FrameRef(split, f"{split}/{i:06d}") for i in range(count)]

    def load(self, ref: FrameRef) -> Frame:
        from hdfd_cli.synth import scenes

        index = int(ref.frame_id.rsplit("/", 1)[1])
        width, height = self.config.size
        top = 0.96 * resolved_max_disparity_px(self.config, procedural=True)
        cfg = scenes.SceneConfig(
            preset=self.config.scene_preset,
            width=width,
            height=height,
            disparity_min_px=min(2.0, top / 2),
            disparity_max_px=top,
        )
        for attempt in range(_SCENE_ATTEMPTS):
            scene_seed = int(
                np.random.SeedSequence(
                    [self.config.seed, SPLIT_IDS[ref.split], index, 1 + attempt]
                ).generate_state(1)[0]
            )
            try:
                views = scenes.render_stereo(scenes.make_scene(scene_seed, cfg))
            except InputError as err:  # a degenerate random scene: draw the next one
                log.debug("%s: scene seed %d rejected (%s)", ref.frame_id, scene_seed, err)
                continue
            meta = {
                "scene_seed": scene_seed,
                "scene_preset": self.config.scene_preset,
                "scene_attempt": attempt,
            }
            return Frame(views.left, views.right, views.disparity_left.astype(np.float32), meta)
        raise InputError(f"{ref.frame_id}: no renderable scene in {_SCENE_ATTEMPTS} draws")

    def describe(self) -> dict[str, Any]:
        return {
            "source": self.name,
            "root": None,
            "scene_preset": self.config.scene_preset,
            "size": list(self.config.size),
        }


def detect_source(root: Path | None, config: SynthConfig) -> Source:
    """Pick the source class matching the tree at ``root`` (None → procedural).

    Raises:
        InputError: the folder does not exist or matches none of `LAYOUTS`.
    """
    if root is None:
        return Procedural(None, config)
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such folder")
    if (root / "disparity").is_dir() and any(root.glob("frames_*pass*")):
        return FlyingThingsFull(root, config)
    if any((root / p / "disparity" / "left").is_dir() for p in ("train", "val")):
        return FlyingThingsSubset(root, config)
    source = Middlebury(root, config)
    if source._scenes():
        return source
    raise InputError(
        f"{root}: matches no known dataset layout (looked for: " + "; ".join(LAYOUTS) + ")"
    )


# ----------------------------------------------------------------------------- frame checks


def frame_problem(
    disparity_px: np.ndarray, max_disparity_px: float, invalid_is_inf: bool
) -> str | None:
    """Why a frame must be skipped (a reason string), or None when it is usable.

    With ``invalid_is_inf`` (Middlebury) ``+inf`` marks invalid pixels and is allowed.
    """
    d = np.asarray(disparity_px)
    invalid = np.isposinf(d) if invalid_is_inf else np.zeros(d.shape, bool)
    rest = d[~invalid]
    if rest.size == 0:
        return "no valid disparity"
    if not np.isfinite(rest).all():
        return "non-finite disparity"
    if (rest < 0).any():
        return "negative disparity"
    if float(rest.max()) >= max_disparity_px:
        return f"max disparity >= {max_disparity_px:g} px"
    return None


def fill_invalid_disparity(disparity_px: np.ndarray) -> np.ndarray:
    """Fill non-finite pixels for rendering (rule in the module docstring); float32 copy."""
    d = np.asarray(disparity_px, dtype=np.float32)
    bad = ~np.isfinite(d)
    if not bad.any():
        return d.copy()
    if bad.all():
        raise InputError("disparity has no valid pixel to fill from")
    cols = np.arange(d.shape[1])
    left_idx = np.maximum.accumulate(np.where(bad, -1, cols[None, :]), axis=1)
    right_idx = np.flip(
        np.minimum.accumulate(np.flip(np.where(bad, d.shape[1], cols[None, :]), axis=1), axis=1),
        axis=1,
    )
    rows = np.arange(d.shape[0])[:, None]
    big = np.float32(np.inf)
    from_left = np.where(left_idx >= 0, d[rows, np.clip(left_idx, 0, None)], big)
    from_right = np.where(
        right_idx < d.shape[1], d[rows, np.clip(right_idx, None, d.shape[1] - 1)], big
    )
    fill = np.minimum(from_left, from_right)
    fill = np.where(np.isfinite(fill), fill, np.float32(d[~bad].min()))
    return np.where(bad, fill, d).astype(np.float32)


# ----------------------------------------------------------------------------- selection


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


# ----------------------------------------------------------------------------- one sample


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


def render_sample(
    frame: Frame, params: dict[str, Any], config: SynthConfig, split: str, index: int
) -> io.Triplet:
    """Defocus and noise for one frame with the given parameters; returns the triplet."""
    from hdfd_cli.color import linear_to_srgb, srgb_to_linear
    from hdfd_cli.synth import defocus

    filled = fill_invalid_disparity(frame.disparity_px)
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


def _run_job(source: Source, job: Job, out: str, config: SynthConfig) -> str:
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


# ----------------------------------------------------------------------------- builder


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
    with folder_lock(out_dir, _lock_name(config.shard)):
        return _synthesize_locked(source, jobs, skipped, out_dir, config, progress)


def _lock_name(shard: tuple[int, int]) -> str:
    """One lock per shard: the shards of one dataset write side by side."""
    return LOCK_NAME if shard == (0, 1) else f".hdfd.shard-{shard[0]}-of-{shard[1]}.lock"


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
            yield _run_job(source, job, str(out_dir), config)
        return
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        config.workers, mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(),)
    ) as pool:
        futures = [pool.submit(_run_job, source, job, str(out_dir), config) for job in todo]
        try:
            for fut in concurrent.futures.as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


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


# ----------------------------------------------------------------------------- one image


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
    lin = defocus.defocus_linear(
        srgb_to_linear(rgb), filled, focus_disparity_px, aperture_k, renderer, view_spacing_px
    )
    lin = np.clip(lin, 0.0, 1.0)
    if noise_peak is not None:
        lin = defocus.add_poisson_noise(lin, noise_peak, np.random.default_rng(seed))
    return io.write_image(out, linear_to_srgb(lin).astype(np.float32), bits=bits)


def _check_image_disparity(path: Path, disparity_px: np.ndarray) -> None:
    """The rule of ``evaluate`` and ``train`` (`hdfd_cli.io.read_triplet`): finite values
    positive, at least one finite pixel.

    Raises:
        InputError: no finite pixel, or a negative one.
    """
    finite = np.isfinite(disparity_px)
    if not finite.any():
        raise InputError(f"{path}: disparity has no valid (finite) pixel")
    if (disparity_px[finite] < 0).any():
        raise InputError(f"{path}: disparity has negative values (expected positive px)")
