"""Copy trained runs into the package as shipped models (``hdfd_cli/pretrained``).

For each name, ``RUNS/<name>/last.pt`` (the model after the last step) is re-saved as
``OUT/<name>.safetensors`` (weights, arch and net config only; no optimizer state) with the
metrics it reached on the test split
(the rows of an ``hdfd evaluate --format json`` report), and ``OUT/models.json`` indexes them
(entries of other shipped models, such as ``hybrid``, are kept):

    python examples/paper/ship_models.py --runs build/paper/runs \
        --report build/paper/tables/shipped.json --out hdfd_cli/pretrained
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

from hdfd_cli.io import read_json, write_json
from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint

NAMES = ("dfd", "stereo", "fusion")
TRAIN_KEYS = (
    "arch",
    "preset",
    "steps",
    "batch_size",
    "lr",
    "weight_decay",
    "patch_width",
    "patch_height",
    "seed",
    "max_minutes",
)


def test_metrics(report: dict, name: str) -> dict:
    """The report row of method ``name`` plus the data it was measured on."""
    rows = {row["method"]: row for row in report["rows"]}
    if name not in rows:
        raise SystemExit(f"{name}: not in the report (methods: {', '.join(rows)})")
    row = dict(rows[name])
    row.pop("method")
    return {
        **row,
        "triplets": report["triplets"],
        "data": [f"{Path(p).name}/test" for p in report["data"]],
        "averaging": report["policy"].get("averaging"),
    }


def train_recipe(run: Path) -> dict:
    """Training settings from the run folder (config.json, result.json)."""
    config = read_json(run / "config.json")
    recipe = {k: config["train"][k] for k in TRAIN_KEYS if k in config["train"]}
    train = config["data"]["train"]
    recipe["data"] = str(Path(train[0]).parent.parent.name) if train else None
    recipe["train_triplets"] = len(train)
    recipe["precision"] = config.get("precision")
    result = run / "result.json"
    if result.is_file():
        recipe["steps_reached"] = read_json(result).get("steps")
    return recipe


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--report", type=Path, required=True, help="evaluate --format json output")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--names", nargs="+", default=list(NAMES))
    args = ap.parse_args()
    report = read_json(args.report)
    args.out.mkdir(parents=True, exist_ok=True)
    index_path = args.out / "models.json"  # other shipped models' entries (hybrid) are kept
    index = read_json(index_path) if index_path.is_file() else {}
    for name in args.names:
        run = args.runs / name
        model, info = load_checkpoint(run / "last.pt")
        metrics = test_metrics(report, name)
        path = save_checkpoint(
            args.out / f"{name}.safetensors", model, info["arch"], info["config"], metrics=metrics
        )
        path.chmod(0o644)  # package data: readable by everyone (atomic writes make 0600)
        index[name] = {
            "file": path.name,
            "arch": info["arch"],
            "preset": info.get("preset"),
            "config": info["config"],
            "train": train_recipe(run),
            "test_metrics": metrics,
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "bytes": path.stat().st_size,
        }
        print(f"{path}  {path.stat().st_size} bytes  MAE {metrics['mae_px']:.3f} px")
    write_json(args.out / "models.json", index)
    (args.out / "models.json").chmod(0o644)


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "ship_models.py")
