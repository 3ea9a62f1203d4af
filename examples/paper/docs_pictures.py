"""README pictures from the demo / paper outputs, shrunk to stay small (< 400 KB each).

python examples/paper/docs_pictures.py --demo build/demo --paper build/paper --out docs/img
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli.io import read_png, write_png


def shrink(image: np.ndarray, width: int) -> np.ndarray:
    """Area-resample an (H, W, 3) uint8 image to ``width`` columns (never enlarges)."""
    if image.shape[1] <= width:
        return image
    height = round(image.shape[0] * width / image.shape[1])
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)


def lytro_strip(demo: Path, tile_height: int = 200) -> np.ndarray:
    """Left view, defocused view and the predicted disparity preview of the Lytro triplet."""
    tiles = [read_png(demo / "lytro" / "triplet" / f"{n}.png") for n in ("left", "defocus")]
    tiles = [(t / 257).astype(np.uint8) if t.dtype == np.uint16 else t for t in tiles]
    tiles.append(read_png(demo / "infer" / "triplet" / "disparity_color.png"))
    scaled = [
        cv2.resize(
            t[..., :3],
            (round(t.shape[1] * tile_height / t.shape[0]), tile_height),
            interpolation=cv2.INTER_NEAREST,
        )
        for t in tiles
    ]
    gap = np.full((tile_height, 6, 3), 255, np.uint8)
    return np.concatenate([x for t in scaled for x in (t, gap)][:-1], axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", type=Path, required=True)
    ap.add_argument("--paper", type=Path, default=None)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--width", type=int, default=1100)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    pictures = {
        "demo-lytro.png": lytro_strip(args.demo),
        "demo-grid.png": shrink(read_png(args.demo / "grid.png")[..., :3], args.width),
    }
    if args.paper is not None:
        for name in ("fig5b-grid.png", "table1-grid.png", "camera-grid.png"):
            if (args.paper / "figures" / name).is_file():
                grid = read_png(args.paper / "figures" / name)[..., :3]
                pictures[f"paper-{name}"] = shrink(grid, args.width)
    for name, image in pictures.items():
        write_png(args.out / name, np.ascontiguousarray(image))
        print(
            f"{args.out / name}  {image.shape[1]}x{image.shape[0]}  "
            f"{(args.out / name).stat().st_size // 1024} KB"
        )


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "docs_pictures.py")
