"""Cue ablation at test time: how much each trained network uses the blur and the parallax cue.

Every model predicts each test triplet three times: with its real inputs; with "no blur" (the
defocused image replaced by the all-focus left view, so the pair says everything is in focus);
and with "no parallax" (the right view replaced by the left, zero disparity everywhere). A
network that ignores a cue scores the same without it; the rise in MAE is what the cue is
worth to it. Scoring as ``hdfd evaluate`` (per image, then mean over images):

    python examples/paper/cue_ablation.py build/paper/data/noisy \\
        --model build/paper/runs/fusion/last.pt --model build/paper/runs/dfd/last.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hdfd_cli import io
from hdfd_cli.methods import model as methods
from hdfd_cli.steps import metrics

# condition name -> (image replaced, image put in its place)
CONDITIONS = {"all cues": None, "no blur": ("defocus", "left"), "no parallax": ("right", "left")}


def ablated(images: dict[str, np.ndarray], condition: str) -> dict[str, np.ndarray] | None:
    """The inputs with one cue removed; None when the model does not read that image."""
    swap = CONDITIONS[condition]
    if swap is None:
        return images
    target, source = swap
    if target not in images:
        return None
    return {**images, target: images[source]}


def cue_maes(method, triplets: list[Path]) -> dict[str, float | None]:
    """Mean per-image MAE (px) of one method under each condition (None: cue not read)."""
    per_condition: dict[str, list] = {c: [] for c in CONDITIONS}
    for folder in triplets:
        triplet = io.read_triplet(folder, method.inputs, need_disparity=True)
        images = {name: getattr(triplet, name) for name in method.inputs}
        for condition, errors in per_condition.items():
            inputs = ablated(images, condition)
            if inputs is not None:
                errors.append(metrics.image_errors(method.predict(inputs), triplet.disparity))
    return {c: (metrics.summarize(e).mae_px if e else None) for c, e in per_condition.items()}


def table(rows: dict[str, dict[str, float | None]], n_triplets: int) -> list[str]:
    """Markdown: MAE with all cues, then each ablation with its rise over all cues."""
    lines = [
        "| Model | MAE all cues (px) | no blur (px) | no parallax (px) |",
        "|:---|---:|---:|---:|",
    ]
    for name, maes in rows.items():
        base = maes["all cues"]
        cells = [f"{base:.3f}"]
        for condition in ("no blur", "no parallax"):
            value = maes[condition]
            cells.append("–" if value is None else f"{value:.3f} ({value - base:+.3f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"{n_triplets} test triplets. No blur: defocus := left; no parallax: "
        "right := left; (+x): the rise over all cues; –: the model does not read it.",
    ]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path, help="dataset (its test split) or triplet folders")
    ap.add_argument("--model", action="append", required=True, help="checkpoint (repeatable)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    triplets = io.find_triplets([args.data], split="test")
    rows = {}
    for spec in args.model:
        method = methods.resolve_model(spec, device=args.device, precision="fp32")
        rows[method.name] = cue_maes(method, triplets)
    print("\n".join(table(rows, len(triplets))))


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "cue_ablation.py")
