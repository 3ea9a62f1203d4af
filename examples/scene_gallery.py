"""Write one PNG mosaic per scene preset: left view | disparity colour preview.

Renders each preset of `hdfd_cli.synth.scenes` at 960x540 (default disparity range 2-96 px),
downsamples both panels to 480x270 and writes docs/img/scene-<preset>.png.

Usage:  python examples/scene_gallery.py [--seed 0] [--out docs/img]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli.io import atomic_path, disparity_preview
from hdfd_cli.synth import scenes


def mosaic(preset: str, seed: int) -> np.ndarray:
    cfg = scenes.SceneConfig(preset=preset)
    views = scenes.render_stereo(scenes.make_scene(seed, cfg))
    left = np.round(views.left * 255).astype(np.uint8)
    value_range = (cfg.disparity_min_px, cfg.disparity_max_px)
    colours = disparity_preview(views.disparity_left, value_range)
    small = [cv2.resize(p, (480, 270), interpolation=cv2.INTER_AREA) for p in (left, colours)]
    return np.hstack(small)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for preset in scenes.PRESETS:
        path = args.out / f"scene-{preset}.png"
        rgb = mosaic(preset, args.seed)
        with atomic_path(path) as tmp:  # PNG level 9 keeps every mosaic < 300 KB
            cv2.imwrite(str(tmp), rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"{path}  {path.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "scene_gallery.py")
