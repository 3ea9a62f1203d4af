"""How well `infer --min-confidence` separates good points from bad: disparity errors of the
pixels kept and dropped at a few thresholds, on test triplets with ground truth.

    hdfd synth --procedural --size 480x270 --train 0 --test 8 --seed 3 --out /tmp/conf-data
    PYTHONPATH=. .venv/bin/python bench/confidence_filter.py /tmp/conf-data --model sgbm hybrid

Per method: the share of ground-truth-valid pixels kept (confidence >= C), the MAE (px) and
the share of errors above 3 px among the kept and the dropped ones, pooled over the triplets;
also the confidence's time per triplet. The confidence is `hdfd_cli.steps.confidence`'s,
computed from each method's own disparity exactly as `infer --confidence` does.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from hdfd_cli import io
from hdfd_cli.methods.baselines import build_baseline
from hdfd_cli.methods.model import method_predict_with_optics, resolve_model
from hdfd_cli.steps.confidence import confidence_map
from hdfd_cli.triplets import load_triplet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="dataset folder (its test/ triplets)")
    parser.add_argument("--model", nargs="+", default=["sgbm"], help="baselines or models")
    parser.add_argument("--thresholds", nargs="+", type=float, default=[0.3, 0.5, 0.7])
    args = parser.parse_args()
    triplets = io.find_triplets([args.data / "test"])
    print(f"{len(triplets)} triplets under {args.data / 'test'}")
    print(
        "| method | C | kept (%) | MAE kept (px) | MAE dropped (px) "
        "| >3 px kept (%) | >3 px dropped (%) |"
    )
    print("|:---|---:|---:|---:|---:|---:|---:|")
    for name in args.model:
        method = build_baseline(name) if name in ("sgbm", "classical") else resolve_model(name)
        sums = {c: np.zeros(6) for c in args.thresholds}
        seconds = []
        for folder in triplets:
            loaded = load_triplet(folder, ("defocus", "left", "right"), need_disparity=True)
            if getattr(method, "uses_optics", False):
                loaded = loaded.with_optics(None)
            images = {k: loaded.images[k] for k in method.inputs}
            disparity = method_predict_with_optics(method, [images], [loaded.optics])[0][0]
            start = time.perf_counter()
            confidence = confidence_map(loaded.images["left"], loaded.images["right"], disparity)
            seconds.append(time.perf_counter() - start)
            error = np.abs(disparity - loaded.ground_truth_px)
            valid = np.isfinite(error)
            for c in args.thresholds:
                kept, dropped = valid & (confidence >= c), valid & (confidence < c)
                sums[c] += [
                    kept.sum(),
                    error[kept].sum(),
                    (error[kept] > 3).sum(),
                    dropped.sum(),
                    error[dropped].sum(),
                    (error[dropped] > 3).sum(),
                ]
        for c, (nk, ek, bk, nd, ed, bd) in sums.items():
            print(
                f"| {name} | {c:g} | {100 * nk / (nk + nd):.1f} | {ek / nk:.3f} | {ed / nd:.3f} "
                f"| {100 * bk / nk:.1f} | {100 * bd / nd:.1f} |"
            )
        print(f"<!-- {name}: confidence {1000 * np.median(seconds):.0f} ms per triplet -->")


if __name__ == "__main__":
    main()
