"""Real-photograph validation bench (issue 20, item 8): models against classical references.

Per set it prints a table of MAE px and > 3 px % (``hdfd evaluate``'s rules, per-image mean)
for: each ``--model`` (default: the shipped ``hybrid``), the training-free hybrid
(``hdfd_cli.methods.classical``), SGBM as ``hdfd evaluate --baseline sgbm`` runs it, a tuned
SGBM (the best block size / mode / P1-P2 / median on a separate procedural validation seed,
never on a reported set) and the constant predictor (the mean ground truth of that validation set).

Sets (each built by a function of its own, reusable from tests):

(a) ``motorcycle``: scikit-image's Middlebury 2014 Motorcycle pair (real photographs, ground
    truth), quarter size (as scikit-image ships it: 741×500, 0-60 px), defocus rendered by
    ``hdfd synth --image``'s renderer (``datasets.synthesize_image``) at focus 12 / 32 / 52 px,
    kernel 15.
(b) the same with one perturbation each: K stated ×0.7 / ×1.3, d_f stated ±2 px, a Gaussian PSF
    (σ = r/2, the disk's second moment) instead of the disk, the defocused image 1.1× brighter
    with gamma 1.1 (sRGB ``clip(1.1·x)^(1/1.1)``), the defocused image shifted 1 px right, blur
    absent (defocus := left) with optics stated, optics withheld.
(c) fresh procedural 960×540 scenes (seed 310), the ``staircase-stripes`` (seed 320) and
    ``repetitive`` (seed 330) presets at 480×270.
(d) with ``--large``: two fresh procedural 1920×1080 scenes (seed 340).

Each ``--model`` is scored in each ``--guard-mode`` (``pick``, ``sgm``: see ``hdfd infer
--guard-mode``).

Validation data for the tuned SGBM and the constant: procedural 960×540, seed 301.

    python bench/world_validation.py [--quick] [--large] [--model hybrid] [--guard-mode pick]
        [--out build/world_validation]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from hdfd_cli import io
from hdfd_cli.choices import GUARD_MODES
from hdfd_cli.steps import metrics

FOCUS_PX = (12.0, 32.0, 52.0)
KERNEL_PX = 15
TUNE_SEED, PROCEDURAL_SEED, STRIPES_SEED, REPETITIVE_SEED, LARGE_SEED = 301, 310, 320, 330, 340
PERTURBATIONS = (
    "k_x0.7",
    "k_x1.3",
    "df_+2",
    "df_-2",
    "gaussian_psf",
    "exposure_1.1_gamma_1.1",
    "shift_1px",
    "blur_absent",
    "optics_withheld",
)


# ----------------------------------------------------------------------------- set builders


def motorcycle_quarter() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motorcycle (scikit-image, offline): left, right float32 (H, W, 3) sRGB in [0, 1],
    disparity float32 (H, W) px, NaN where unknown. scikit-image ships it at quarter size
    already (741×500 of Middlebury's 2964×2000, disparities up to 60 px), so it is used as is.
    """
    from skimage import data

    left, right, disp = data.stereo_motorcycle()
    d = np.where(np.isfinite(disp), disp, np.nan).astype(np.float32)
    return left.astype(np.float32) / 255.0, right.astype(np.float32) / 255.0, d


def write_triplet(folder: Path, left, right, defocus, disparity_px, meta: dict) -> Path:
    """One triplet folder: left/right/defocus.png (16 bit), disparity.pfm, meta.json."""
    folder.mkdir(parents=True, exist_ok=True)
    io.write_image(folder / "left.png", left)
    io.write_image(folder / "right.png", right)
    io.write_image(folder / "defocus.png", defocus)
    io.write_pfm(folder / "disparity.pfm", disparity_px)
    io.write_json(folder / "meta.json", meta)
    return folder


def build_motorcycle(out: Path, focus_px=FOCUS_PX, kernel_px: int = KERNEL_PX) -> Path:
    """Set (a): one triplet per focus setting under ``out/motorcycle``; returns the set."""
    from hdfd_cli.synth import datasets

    root = out / "motorcycle"
    left, right, disp = motorcycle_quarter()
    for focus in focus_px:
        folder = root / f"focus{focus:g}"
        if (folder / "meta.json").is_file():
            continue
        folder.mkdir(parents=True, exist_ok=True)
        io.write_image(folder / "left.png", left)
        io.write_pfm(folder / "disparity.pfm", disp)
        datasets.synthesize_image(
            folder / "left.png", folder / "disparity.pfm", folder / "defocus.png", focus, kernel_px
        )
        filled = datasets.fill_invalid_disparity(disp)
        k = (kernel_px - 1) / 2 / float(np.max(np.abs(filled - focus)))
        io.write_image(folder / "right.png", right)
        io.write_json(
            folder / "meta.json",
            {"focus_disparity_px": focus, "K": k, "source": "skimage stereo_motorcycle, 1/4"},
        )
    return root


def gaussian_defocus(
    left_srgb: np.ndarray, disparity_px: np.ndarray, focus_px: float, k: float
) -> np.ndarray:
    """Gather blur with a Gaussian PSF of the disk's second moment (σ = r/2), linear light."""
    import cv2

    from hdfd_cli.color import linear_to_srgb, srgb_to_linear

    lin = srgb_to_linear(left_srgb)
    radius = k * np.abs(disparity_px - focus_px)
    levels = np.arange(0.0, float(radius.max()) + 0.5, 0.5)
    pos = np.clip(radius / 0.5, 0, len(levels) - 1)
    out = np.zeros_like(lin)
    for i, r in enumerate(levels):
        weight = np.clip(1 - np.abs(pos - i), 0, 1).astype(np.float32)
        if not weight.any():
            continue
        blurred = lin if r == 0 else cv2.GaussianBlur(lin, (0, 0), r / 2)
        out += blurred * weight[..., None]
    return linear_to_srgb(np.clip(out, 0, 1)).astype(np.float32)


def perturbed(base: Path, folder: Path, kind: str) -> Path:
    """Copy of triplet ``base`` with one perturbation ``kind`` (``PERTURBATIONS``)."""
    from hdfd_cli.synth.datasets import fill_invalid_disparity

    left, right = io.read_image(base / "left.png"), io.read_image(base / "right.png")
    defocus, disp = io.read_image(base / "defocus.png"), io.read_pfm(base / "disparity.pfm")
    meta = dict(io.read_json(base / "meta.json"))
    if kind.startswith("k_x"):
        meta["K"] *= float(kind[3:])
    elif kind.startswith("df_"):
        meta["focus_disparity_px"] += float(kind[3:])
    elif kind == "gaussian_psf":
        defocus = gaussian_defocus(
            left, fill_invalid_disparity(disp), meta["focus_disparity_px"], meta["K"]
        )
    elif kind == "exposure_1.1_gamma_1.1":
        defocus = np.clip(1.1 * defocus, 0, 1) ** (1 / 1.1)
    elif kind == "shift_1px":
        defocus = np.concatenate([defocus[:, :1], defocus[:, :-1]], axis=1)
    elif kind == "blur_absent":
        defocus = left.copy()
    elif kind == "optics_withheld":
        meta = {k: v for k, v in meta.items() if k not in ("focus_disparity_px", "K")}
    else:
        raise ValueError(f"unknown perturbation {kind!r}")
    meta["perturbation"] = kind
    return write_triplet(folder, left, right, defocus.astype(np.float32), disp, meta)


def build_perturbations(motorcycle: Path, out: Path, kinds=PERTURBATIONS) -> list[Path]:
    """Set (b): one set per perturbation, of every triplet of the motorcycle set."""
    sets = []
    for kind in kinds:
        root = out / f"motorcycle_{kind}"
        for base in sorted(p for p in motorcycle.iterdir() if p.is_dir()):
            if not (root / base.name / "meta.json").is_file():
                perturbed(base, root / base.name, kind)
        sets.append(root)
    return sets


def build_procedural(
    out: Path, name: str, seed: int, count: int, size=(960, 540), preset: str = "flying"
) -> Path:
    """Procedural test triplets (``hdfd synth --procedural``), returns the set's test folder."""
    from hdfd_cli.synth.datasets import SynthConfig, synthesize

    root = out / name
    config = SynthConfig(train=0, test=count, seed=seed, scene_preset=preset, size=size)
    synthesize(None, root, config, progress=True)
    return root / "test"


# ----------------------------------------------------------------------------- references


@dataclass
class TunedSGBM:
    """OpenCV SGBM with a chosen block, mode, P1/P2 multipliers and median; background fill."""

    block: int = 5
    mode: str = "3WAY"
    p1: int = 8
    p2: int = 32
    median_px: int = 0
    max_disparity_px: float | None = None
    name: str = "sgbm (tuned)"
    inputs: tuple[str, ...] = ("left", "right")
    range_from_data: ClassVar[bool] = True

    def describe(self) -> dict[str, Any]:
        return {"kind": "baseline", **dataclasses.asdict(self)}

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        import cv2

        from hdfd_cli.sgbm import fill_holes_background, sgbm_num_disparities, to_uint8

        num = sgbm_num_disparities(self.max_disparity_px or 127.0)
        modes = {
            "SGBM": cv2.STEREO_SGBM_MODE_SGBM,
            "HH": cv2.STEREO_SGBM_MODE_HH,
            "3WAY": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        }
        matcher = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=num,
            blockSize=self.block,
            P1=self.p1 * 3 * self.block**2,
            P2=self.p2 * 3 * self.block**2,
            disp12MaxDiff=1,
            preFilterCap=63,
            uniquenessRatio=10,
            speckleWindowSize=100,
            speckleRange=2,
            mode=modes[self.mode],
        )
        pad = ((0, 0), (num, 0), (0, 0))
        left, right = (np.pad(to_uint8(images[n]), pad, mode="edge") for n in ("left", "right"))
        raw = matcher.compute(left, right)[:, num:]
        filled = fill_holes_background(raw.astype(np.float32) / 16.0, raw >= 0)
        return cv2.medianBlur(filled, self.median_px) if self.median_px else filled


@dataclass
class ConstantPredictor:
    """Predicts one value everywhere (the mean ground truth of a validation set)."""

    value_px: float
    name: str = "constant"
    inputs: tuple[str, ...] = ("left",)

    def describe(self) -> dict[str, Any]:
        return {"kind": "baseline", "value_px": self.value_px}

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        return np.full(images["left"].shape[:2], self.value_px, np.float32)


def mean_ground_truth(folder: Path) -> float:
    """Pooled mean of the finite ground truth of a set (``mean_baseline.py``'s rule)."""
    total, count = 0.0, 0
    for triplet in io.find_triplets([folder]):
        d = io.read_ground_truth(triplet)
        total, count = (
            total + float(np.nansum(d, dtype=np.float64)),
            count + int(np.isfinite(d).sum()),
        )
    return total / count


def sgbm_grid(quick: bool) -> list[TunedSGBM]:
    """Configurations searched for the tuned SGBM."""
    blocks = (3, 5) if quick else (3, 5, 7)
    modes = ("HH", "3WAY") if quick else ("SGBM", "HH", "3WAY")
    penalties = ((8, 32), (4, 32), (8, 64)) if quick else ((8, 32), (4, 32), (8, 64), (2, 16))
    return [
        TunedSGBM(b, m, p1, p2, med)
        for b in blocks
        for m in modes
        for p1, p2 in penalties
        for med in (0, 5)
    ]


def tune_sgbm(validation: Path, quick: bool) -> tuple[TunedSGBM, float]:
    """The grid's configuration of lowest MAE on ``validation``; returns it and its MAE."""
    triplets = io.find_triplets([validation])
    items = [(io.read_triplet(t, ("left", "right")), io.read_ground_truth(t)) for t in triplets]
    top = max(float(np.nanmax(gt)) for _, gt in items)
    best, best_mae = None, float("inf")
    for candidate in sgbm_grid(quick):
        candidate.max_disparity_px = top
        errors = [metrics.image_errors(candidate.predict(_images(t)), gt) for t, gt in items]
        mae = metrics.summarize(errors, "image").mae_px
        if mae < best_mae:
            best, best_mae = candidate, mae
    best = dataclasses.replace(best, max_disparity_px=None)
    return best, best_mae


def _images(triplet) -> dict[str, np.ndarray]:
    return {
        n: getattr(triplet, n) for n in ("left", "right") if getattr(triplet, n, None) is not None
    }


# ----------------------------------------------------------------------------- scoring


def score_set(folder: Path, methods: list) -> list[tuple[str, float, float, float]]:
    """``hdfd evaluate`` on a set: (name, MAE px, > 3 px %, s/image) per method."""
    from hdfd_cli.steps.evaluate import EvaluateConfig, evaluate

    rep = evaluate([folder], methods, EvaluateConfig(workers=1), progress=True)
    return [
        (r.name, r.summary.mae_px, r.summary.bad_percent[1], r.seconds_per_image)
        for r in rep.methods
    ]


def print_table(name: str, rows, elapsed_s: float) -> None:
    print(f"\n### {name}  ({elapsed_s:.0f} s)")
    print("| method | MAE px | > 3 px % | s/image |")
    print("|---|---|---|---|")
    for method, mae, bad3, seconds in rows:
        print(f"| {method} | {mae:.3f} | {bad3:.2f} | {seconds:.2f} |")
    sys.stdout.flush()


def build_sets(out: Path, quick: bool, large: bool = False) -> list[Path]:
    """Every reported set, in print order (module doc); ``large`` adds (d)."""
    focus = (32.0,) if quick else FOCUS_PX
    moto = build_motorcycle(out, focus)
    kinds = (
        ("k_x0.7", "exposure_1.1_gamma_1.1", "shift_1px", "blur_absent") if quick else PERTURBATIONS
    )
    sets = [moto, *build_perturbations(moto, out, kinds)]
    sets.append(build_procedural(out, "procedural_960x540", PROCEDURAL_SEED, 1 if quick else 3))
    for name, seed, preset in (
        ("staircase-stripes", STRIPES_SEED, "staircase-stripes"),
        ("repetitive", REPETITIVE_SEED, "repetitive"),
    ):
        sets.append(
            build_procedural(out, f"{name}_480x270", seed, 1 if quick else 2, (480, 270), preset)
        )
    if large:
        sets.append(build_procedural(out, "procedural_1920x1080", LARGE_SEED, 2, (1920, 1080)))
    return sets


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--model",
        action="append",
        default=None,
        help="checkpoint or shipped model (repeat; default: hybrid)",
    )
    ap.add_argument("--out", type=Path, default=Path("build/world_validation"))
    ap.add_argument("--quick", action="store_true", help="a ~2-minute subset")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--fresh", action="store_true", help="rebuild the sets")
    ap.add_argument(
        "--unguarded",
        action="store_true",
        help="also score each model without its stereo guard (the network alone)",
    )
    ap.add_argument("--no-classical", action="store_true", help="skip the training-free hybrid")
    ap.add_argument(
        "--guard-mode",
        action="append",
        choices=GUARD_MODES,
        default=None,
        help="score each model in this guard mode (repeat; default: sgm)",
    )
    ap.add_argument("--large", action="store_true", help="add two 1920x1080 procedural scenes")
    args = ap.parse_args()
    from hdfd_cli.methods.baselines import SGBMBaseline
    from hdfd_cli.methods.classical import ClassicalHybrid
    from hdfd_cli.methods.model import resolve_model

    print(f"command: {' '.join(sys.argv)}\nCPU: {cpu_model()}")
    if args.fresh and args.out.exists():
        shutil.rmtree(args.out)
    start = time.perf_counter()
    validation = build_procedural(args.out, "validation_960x540", TUNE_SEED, 1 if args.quick else 2)
    tuned, tuned_mae = tune_sgbm(validation, args.quick)
    constant = mean_ground_truth(validation)
    print(
        f"tuned SGBM on procedural seed {TUNE_SEED}: {tuned.describe()} (MAE {tuned_mae:.3f} "
        f"px); constant = {constant:.2f} px ({time.perf_counter() - start:.0f} s)"
    )
    names = args.model or ["hybrid"]
    modes = args.guard_mode or ["sgm"]
    models = [
        resolve_model(
            m,
            device="cpu",
            precision=args.precision,
            guard_mode=mode,
            label=f"{m} ({mode})" if len(modes) > 1 else None,
        )
        for m in names
        for mode in modes
    ]
    if args.unguarded:
        models += [
            resolve_model(
                m, device="cpu", precision=args.precision, guard=False, label=f"{m} (no guard)"
            )
            for m in names
        ]
    classical = [] if args.no_classical else [ClassicalHybrid()]
    for folder in build_sets(args.out, args.quick, args.large):
        t0 = time.perf_counter()
        methods = [*models, *classical, SGBMBaseline(), tuned, ConstantPredictor(constant)]
        print_table(
            folder.parent.name if folder.name == "test" else folder.name,
            score_set(folder, methods),
            time.perf_counter() - t0,
        )
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    from hdfd_cli.cli import run_guarded

    run_guarded(main, "world_validation.py")
