"""Ablations of a trained HybridNet at test time, on fresh-seed test sets, against SGBM.

Each test triplet is predicted under five conditions:

* ``optics given``: (d_f, K) from the triplet's meta.json (what ``hdfd infer`` does);
* ``optics estimated``: meta.json ignored, the optics fit from the triplet itself;
* ``no defocus volume``: no optics and no estimate, so the defocus evidence volume is empty
  (the stereo cost volume alone);
* ``no blur``: the defocused image replaced by the all-focus left (the blur says "all in
  focus"), optics given;
* ``no SGBM hint``: a network with the stereo hint (``stereo_hint``) run with an empty one,
  optics given (how much it leans on SGBM; it never trained that way);
* SGBM (OpenCV, disparity range from the ground truth as in ``hdfd evaluate``);
* and a constant: the median ground-truth disparity of the whole set everywhere (an oracle
  constant, a sanity floor that any method must beat).

Scores as ``hdfd evaluate`` (per image, then mean over images): MAE px and > 3 px %.

    python examples/hybrid/ablation.py --model build/hybrid/runs/hybrid/last.pt \\
        build/hybrid/eval/stripes build/hybrid/eval/repetitive --out ablation.md
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from hdfd_cli import io
from hdfd_cli.methods import baselines
from hdfd_cli.methods.model import OPTICS_KEY, resolve_model
from hdfd_cli.optics import OpticsOverride, triplet_optics
from hdfd_cli.steps import metrics

CONDITIONS = ("optics given", "optics estimated", "no defocus volume", "no blur", "no SGBM hint")


def condition_inputs(images: dict[str, np.ndarray], folder: Path, condition: str):
    """(inputs, estimate_optics) of one triplet under one condition."""
    if condition == "optics given":
        return {**images, OPTICS_KEY: triplet_optics(folder)}, True
    if condition == "optics estimated":
        return {**images, OPTICS_KEY: triplet_optics(folder, OpticsOverride(mode="estimate"))}, True
    if condition == "no defocus volume":
        return {**images, OPTICS_KEY: np.full(2, np.nan, np.float32)}, False
    if condition == "no SGBM hint":
        return {**images, OPTICS_KEY: triplet_optics(folder)}, True
    return {**images, "defocus": images["left"], OPTICS_KEY: triplet_optics(folder)}, True


def score_set(model_path: str, data: Path) -> dict[str, metrics.Summary]:
    """Summary per condition (and ``sgbm``) over a set's test triplets."""
    method = resolve_model(model_path)
    hinted = bool(getattr(method.model.config, "stereo_hint", False))
    conditions = [c for c in CONDITIONS if hinted or c != "no SGBM hint"]
    triplets = io.find_triplets([data], split="test")
    errors: dict[str, list] = {c: [] for c in (*conditions, "sgbm", "constant")}
    truths = [io.read_triplet(f, (), need_disparity=True).disparity for f in triplets]
    constant_px = float(np.median(np.concatenate([t[np.isfinite(t)] for t in truths])))
    for folder in triplets:
        triplet = io.read_triplet(folder, ("defocus", "left", "right"), need_disparity=True)
        images = {n: triplet.image(n) for n in ("defocus", "left", "right")}
        truth = triplet.disparity
        for condition in conditions:
            inputs, estimate = condition_inputs(images, folder, condition)
            method.estimate_optics = estimate
            method.use_stereo_hint = condition != "no SGBM hint"
            errors[condition].append(metrics.image_errors(method.predict(inputs), truth))
        method.use_stereo_hint = True
        finite = truth[np.isfinite(truth)]
        sgbm = baselines.build_baseline("sgbm", float(finite.max()) + 1.0)
        errors["sgbm"].append(metrics.image_errors(sgbm.predict(images), truth))
        errors["constant"].append(metrics.image_errors(np.full_like(truth, constant_px), truth))
    return {name: metrics.summarize(e) for name, e in errors.items()}


def table(results: dict[str, dict[str, metrics.Summary]]) -> list[str]:
    first = next(iter(results.values()))
    columns = (*(c for c in CONDITIONS if c in first), "sgbm", "constant")
    lines = ["| set | " + " | ".join(columns) + " |", "|:---|" + "---:|" * len(columns)]
    for name, summaries in results.items():
        cells = []
        for column in columns:
            s = summaries[column]
            cells.append(f"{s.mae_px:.2f} ({s.bad_percent[1]:.1f} %)")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("MAE px (> 3 px %), per image then mean over images.")
    for name, summaries in results.items():
        given, blurless = summaries["optics given"].mae_px, summaries["no blur"].mae_px
        novolume = summaries["no defocus volume"].mae_px
        if math.isfinite(given) and given > 0:
            lines.append(
                f"- {name}: removing the blur raises the MAE by "
                f"{100 * (blurless / given - 1):+.0f} %; without the defocus volume by "
                f"{100 * (novolume / given - 1):+.0f} %; estimated optics "
                f"{100 * (summaries['optics estimated'].mae_px / given - 1):+.0f} %; "
                f"MAE / SGBM {given / summaries['sgbm'].mae_px:.2f}"
                + (
                    f"; an empty SGBM hint "
                    f"{100 * (summaries['no SGBM hint'].mae_px / given - 1):+.0f} %"
                    if "no SGBM hint" in summaries
                    else ""
                )
                + "."
            )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="+", type=Path, help="synth dataset folders (test split)")
    ap.add_argument("--model", required=True, help="checkpoint or shipped name")
    ap.add_argument("--out", type=Path, required=True, help="markdown table")
    args = ap.parse_args()
    results = {d.name: score_set(args.model, d) for d in args.data}
    text = "\n".join(table(results)) + "\n"
    args.out.write_text(text, encoding="utf-8")
    print(text, end="")


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "ablation.py")
