"""Frame sources of ``hdfd synth``: FlyingThings3D (full release and DispNet subset),
Middlebury 2014 and the procedural scenes (trees drawn in :mod:`hdfd_cli.synth.datasets`),
the frame checks (:func:`frame_problem`) and the fill of invalid disparity for rendering.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io
from hdfd_cli.errors import InputError
from hdfd_cli.synth.synth_config import SPLIT_IDS, SynthConfig, resolved_max_disparity_px

log = logging.getLogger("hdfd_cli.synth.datasets")
"""Messages keep the logger name they had before the module was split."""


LAYOUTS = (
    "FlyingThings3D full (frames_cleanpass|frames_finalpass[_webp]/TRAIN|TEST/… + disparity/…)",
    "FlyingThings3D subset (train|val/image_clean|image_final/left + train|val/disparity/left)",
    "Middlebury 2014 (<scene>/im0.png, im1.png, disp0GT.pfm or disp0.pfm)",
)


_IMAGE_SUFFIXES = (".png", ".webp")


_SCENE_ATTEMPTS = 8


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
