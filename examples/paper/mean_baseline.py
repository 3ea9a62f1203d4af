"""Reference row: the constant predictor (the training split's mean disparity everywhere).

Scored with the same rules as ``hdfd evaluate`` (hdfd_cli.steps.metrics, per-image averaging), so a
network's row can be read against "learnt nothing about the scene":

    python examples/paper/mean_baseline.py build/paper/data/noisy [--test OTHER_DATASET]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hdfd_cli import io
from hdfd_cli.steps import metrics


def mean_disparity_px(train_dir: Path) -> float:
    """Mean of the finite ground truth over every training triplet (pooled pixels)."""
    total, count = 0.0, 0
    for triplet in io.find_triplets([train_dir], split="train"):
        d = io.read_pfm(triplet / "disparity.pfm")
        finite = d[np.isfinite(d)]
        total, count = total + float(finite.sum(dtype=np.float64)), count + finite.size
    return total / count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path, help="dataset whose train split gives the mean")
    ap.add_argument("--test", type=Path, default=None, help="dataset to score (default: data)")
    args = ap.parse_args()
    mean_px = mean_disparity_px(args.data)
    per_image = [
        metrics.image_errors(np.full_like(gt, mean_px), gt)
        for gt in (
            io.read_pfm(t / "disparity.pfm")
            for t in io.find_triplets([args.test or args.data], split="test")
        )
    ]
    s = metrics.summarize(per_image, "image")
    bad = " | ".join(f"{b:.2f}" for b in s.bad_percent)
    print(f"| mean disparity ({mean_px:.2f} px) | {bad} | {s.mae_px:.3f} | – |")


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "mean_baseline.py")
