"""The paper's real-scene rig, simulated: two Lytro Illum captures from a translation stage.

Builds a scene with the scene engine, renders the light field the left camera sees and the one
the right camera sees (moved by one stereo baseline), turns each into a camera ``.lfr`` plus a
white-image LFP with `hdfd_cli.lightfield.sim`, runs ``hdfd lf-extract`` on the pair, and
compares the
triplet with the scene engine's exact stereo views and exact defocus.

    PYTHONPATH=. .venv/bin/python examples/lytro_demo.py --out /tmp/lytro-demo
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from hdfd_cli.io import read_image, read_json
from hdfd_cli.lightfield import sim as lfsim
from hdfd_cli.synth import scenes

SPACING = 0.015  # baselines between neighbouring views (per-view disparity = 0.015 × d)


def lightfield_at(scene: scenes.Scene, n_views: int, offset_x: float) -> np.ndarray:
    """(V, U, H, W, 3) views of a camera moved by `offset_x` baselines."""
    c = (n_views - 1) / 2
    out = np.empty((n_views, n_views, scene.height, scene.width, 3), np.float32)
    for v in range(n_views):
        for u in range(n_views):
            out[v, u] = scenes.render_view(scene, offset_x + (u - c) * SPACING, (v - c) * SPACING)[
                0
            ]
    return out


def psnr(a: np.ndarray, b: np.ndarray, border: int = 4) -> float:
    h, w = min(a.shape[0], b.shape[0]), min(a.shape[1], b.shape[1])
    d = a[border : h - border, border : w - border] - b[border : h - border, border : w - border]
    return float(10 * np.log10(1 / np.mean(d.astype(np.float64) ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--lenslets", type=int, nargs=2, default=(120, 100), metavar=("COLS", "ROWS"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    spec = lfsim.camera_spec("ILLUM")
    plan = lfsim.plan_capture(spec, lenslets=tuple(args.lenslets))
    h, w = plan.lf_hw
    config = scenes.SceneConfig("flying", w, h, disparity_min_px=4.0, disparity_max_px=30.0)
    scene = scenes.make_scene(args.seed, config)
    files = {}
    for side, offset, serial in (("left", 0.0, "B5100000001"), ("right", 1.0, "B5100000002")):
        cam = lfsim.camera_spec("ILLUM", serial=serial)
        raw, white = lfsim.render_capture(
            lightfield_at(scene, cam.n_views, offset), cam, plan, seed=args.seed + int(offset)
        )
        files[side] = lfsim.write_capture_file(args.out / f"{side}.lfr", cam, plan, raw)
        files[side + "_white"] = lfsim.write_white_lfp(
            args.out / f"{side}_white.lfp", cam, plan, white
        )
    focus_px = 12.0
    triplet = args.out / "triplet"
    cmd = [
        sys.executable,
        "-m",
        "hdfd_cli",
        "lf-extract",
        files["left"],
        files["right"],
        "--out",
        triplet,
        "--white-left",
        files["left_white"],
        "--white-right",
        files["right_white"],
        "--refocus-disparity",
        str(SPACING * focus_px),
        "--overwrite",
    ]
    subprocess.run([str(c) for c in cmd], check=True)
    meta = read_json(triplet / "meta.json")
    radius = meta["refocus"]["blur_radius_views"]  # the disk the averaged views cover
    stereo = scenes.render_stereo(scene)
    exact = scenes.render_defocus_exact(scene, focus_px, radius * SPACING)
    print(
        f"left  vs exact left view : {psnr(read_image(triplet / 'left.png'), stereo.left):.2f} dB"
    )
    print(
        f"right vs exact right view: {psnr(read_image(triplet / 'right.png'), stereo.right):.2f} dB"
    )
    print(
        f"defocus vs exact defocus (d_f = {focus_px} px, K = {radius * SPACING:.4f}): "
        f"{psnr(read_image(triplet / 'defocus.png'), exact):.2f} dB"
    )
    print(
        f"meta.json: K = {meta['K']} (exact {radius * SPACING:.4f}), focus_disparity_px = "
        f"{meta['focus_disparity_px']} (exact {focus_px}), from {meta['optics']['source']}"
    )


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "lytro_demo.py")
