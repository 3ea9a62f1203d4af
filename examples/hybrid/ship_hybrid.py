"""Ship a trained HybridNet run as ``hdfd_cli/pretrained/hybrid.safetensors``.

``RUN/last.pt`` (the model after the last step: nothing is selected on a test split) is
re-saved with its weights, arch and config only, and its entry in ``OUT/models.json`` (the
other shipped models' entries are kept) records the training recipe, the data recipe (image
sizes, disparity ranges, optics ranges, scene presets; read from the training triplets'
``meta.json``) and the test figures of the ``hdfd evaluate --format json`` reports in
``TABLES`` (fresh-seed sets):

    python examples/hybrid/ship_hybrid.py --run build/hybrid/runs/hybrid \\
        --tables build/hybrid/tables --out hdfd_cli/pretrained
"""

from __future__ import annotations

import argparse
import hashlib
from collections import Counter
from pathlib import Path

from hdfd_cli.io import read_json, write_json
from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint

NAME = "hybrid"
TRAIN_KEYS = (
    "arch",
    "preset",
    "steps",
    "batch_size",
    "lr",
    "lr_schedule",
    "warmup_steps",
    "weight_decay",
    "patch_width",
    "patch_height",
    "scale_min",
    "scale_max",
    "seed",
    "holdout",
    "model_options",
)


def train_recipe(run_config: dict) -> dict:
    """The run's training settings, and those of the run it started from (``init_from``:
    the stages of the recipe, first stage first under ``started_from``)."""
    train = run_config["train"]
    recipe = {k: train.get(k) for k in TRAIN_KEYS}
    start = train.get("init_from")
    if start:
        parent = Path(start).parent / "config.json"
        recipe["started_from"] = (
            train_recipe(read_json(parent))
            if parent.is_file()
            else {"checkpoint": Path(start).name}
        )
    return recipe


def data_recipe(train_dirs: list[str]) -> dict:
    """Sizes, disparity and optics ranges, presets and noise of the training triplets."""
    metas = [read_json(Path(d) / "meta.json") for d in train_dirs]
    disparity = [m["disparity_range_px"] for m in metas]
    ratio = [r[1] / m["size"][0] for r, m in zip(disparity, metas)]
    peaks = [m["noise_peak_photons"] for m in metas if m.get("noise_peak_photons")]
    return {
        "triplets": len(metas),
        "sizes": dict(Counter(f"{m['size'][0]}x{m['size'][1]}" for m in metas)),
        "scene_presets": dict(Counter(m.get("scene_preset", "?") for m in metas)),
        "disparity_px": [min(r[0] for r in disparity), max(r[1] for r in disparity)],
        "max_disparity_to_width": [round(min(ratio), 3), round(max(ratio), 3)],
        "focus_disparity_px": [
            min(m["focus_disparity_px"] for m in metas),
            max(m["focus_disparity_px"] for m in metas),
        ],
        "K": [min(m["K"] for m in metas), max(m["K"] for m in metas)],
        "max_blur_radius_px": [
            min(m["max_blur_radius_px"] for m in metas),
            max(m["max_blur_radius_px"] for m in metas),
        ],
        "noise_peak_photons": [min(peaks), max(peaks)] if peaks else None,
        "seeds": sorted({m["seed"][0] for m in metas}),
    }


def test_figures(tables: Path) -> dict:
    """Per evaluation set: triplets, size and every method's row (MAE, bad-N, time)."""
    figures = {}
    for report_path in sorted(tables.glob("*.json")):
        report = read_json(report_path)
        rows = {row.pop("method"): row for row in report["rows"]}
        figures[report_path.stem] = {
            "triplets": report["triplets"],
            "methods": rows,
            "data": [Path(p).name for p in report["data"]],
        }
    return figures


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--tables", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--max-upscale",
        type=float,
        default=None,
        help="inference setting to store in the shipped config (HybridConfig."
        "max_upscale; choose it on a validation set, never a test split)",
    )
    args = ap.parse_args()
    model, info = load_checkpoint(args.run / "last.pt")
    if args.max_upscale is not None:  # save_checkpoint writes this config, not model.config
        info["config"] = {**info["config"], "max_upscale": args.max_upscale}
    config = read_json(args.run / "config.json")
    figures = test_figures(args.tables)
    headline = {name: f["methods"].get(NAME, {}).get("mae_px") for name, f in figures.items()}
    path = save_checkpoint(
        args.out / f"{NAME}.safetensors",
        model,
        info["arch"],
        info["config"],
        metrics={"mae_px_by_set": headline},
    )
    path.chmod(0o644)  # package data: readable by everyone (atomic writes make 0600)
    index_path = args.out / "models.json"
    index = read_json(index_path) if index_path.is_file() else {}
    index[NAME] = {
        "file": path.name,
        "arch": info["arch"],
        "preset": info.get("preset"),
        "config": info["config"],
        "train": train_recipe(config),
        "data": data_recipe(config["data"]["train"]),
        "test_metrics": figures,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "bytes": path.stat().st_size,
    }
    write_json(index_path, index)
    index_path.chmod(0o644)
    print(f"{path}  {path.stat().st_size} bytes  MAE by set: {headline}")


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "ship_hybrid.py")
