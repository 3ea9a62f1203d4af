"""Per-row G values around an in-focus occlusion edge (issue 15, item 8: the "dark band").

Builds a two-step stripe staircase with the scene engine (far step d = 27 px on top, near
step d = 40 px below, the edge at row ``--edge``; optional farther background that sets the
largest kernel), renders it the way ``hdfd synth --image`` does (``--path cli``: the
all-focus view written as an 8-bit sRGB PNG and its disparity as a PFM written by OpenCV,
then `hdfd_cli.synth.datasets.synthesize_image`, which derives K from ``--max-kernel``) or straight
through the renderer (``--path direct``), and prints, for the rows around the edge, the mean G
(sRGB) of the virtual renderer, naive gather and the scene engine's exact light-field defocus,
with each row's PSNR against the exact render. A border of r_max + 2 px is left out.

    PYTHONPATH=. python bench/defocus_edge_rows.py [--hard] [--phase 6] [--background 2]
        [--hidden 0] [--shared] [--disparity-edge mix] [--path direct]
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli import io
from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.synth import datasets, defocus, scene_presets, scenes

MARGIN_PX = 40  # raster margin around the frame, and hidden rows behind the near step
FAR_COLOURS = ((0.05, 0.06, 0.07), (0.55, 0.60, 0.50))  # sRGB dark, light
NEAR_COLOURS = ((0.55, 0.60, 0.50), (0.05, 0.06, 0.07))
CONTRAST_COLOURS = ((0.03, 0.03, 0.03), (0.95, 0.95, 0.95))


def stripe_rows(
    n_rows: int, width: int, period_px: float, phase_px: float, hard: bool, colours
) -> np.ndarray:
    """Horizontal stripes ``(n_rows, width, 3)`` sRGB: row i has phase ``i + phase_px``.

    ``hard``: a 0/1 square wave (no anti-aliasing); else the bench's soft square wave
    ``0.5 + 0.5·tanh(2·sin)``.
    """
    y = np.arange(n_rows, dtype=np.float64) + phase_px
    if hard:
        wave = ((y % period_px) < period_px / 2).astype(np.float64)
    else:
        wave = 0.5 + 0.5 * np.tanh(2.0 * np.sin(2 * np.pi * y / period_px))
    c0, c1 = (np.asarray(c, dtype=np.float64) for c in colours)
    rows = np.clip(c0 + wave[:, None] * (c1 - c0), 0.0, 1.0)
    return np.repeat(rows[:, None, :], width, axis=1).astype(np.float32)


def band_layer(width: int, top_px: float | None, bottom_px: float, d_px: float, texture, name: str):
    """A full-width fronto-parallel band [top, bottom] (top None: from above the frame).

    ``texture(n_rows, y0)`` gives the sRGB raster for rows y0 … y0 + n_rows − 1.
    """
    y0 = -MARGIN_PX if top_px is None else int(math.floor(top_px)) - 2
    n_rows = int(math.ceil(bottom_px)) + 3 - y0
    cov = scene_presets._band_coverage(y0, n_rows, -1e9 if top_px is None else top_px, bottom_px)
    cov = np.repeat(cov[:, None], width, axis=1).astype(np.float32)
    return scenes.make_layer(
        texture(n_rows, y0), (0.0, 0.0, d_px), origin=(-MARGIN_PX, y0), coverage=cov, name=name
    )


def build_edge_scene(width: int, height: int, args) -> scenes.Scene:
    """Background (optional), far step above the edge, near step below it."""
    w = width + 2 * MARGIN_PX
    edge = args.edge
    far_c = CONTRAST_COLOURS if args.contrast else FAR_COLOURS
    near_c = far_c[::-1] if args.contrast else NEAR_COLOURS
    layers = []
    if args.background is not None:
        tex = stripe_rows(height + 2 * MARGIN_PX, w, 11.0, 0.0, args.hard, far_c)
        layers.append(
            scenes.make_layer(
                tex,
                (0.0, 0.0, args.background),
                origin=(-MARGIN_PX, -MARGIN_PX),
                extend=True,
                name="background",
            )
        )

    def far_tex(n, y0):
        return stripe_rows(n, w, args.period, y0 - edge + args.phase, args.hard, far_c)

    def near_tex(n, y0):
        if args.shared:  # the near step carries the far step's stripes (same image rows)
            return far_tex(n, y0)
        return stripe_rows(n, w, args.near_period, y0 - edge, args.hard, near_c)

    far_top = None if args.background is None else 0.4 * edge
    far_bottom = edge + (MARGIN_PX if args.hidden else 0.0)
    layers.append(band_layer(w, far_top, far_bottom, args.far, far_tex, "far step"))
    layers.append(band_layer(w, edge, height + MARGIN_PX, args.near, near_tex, "near step"))
    return scenes.scene_from_layers(width, height, layers)


def edge_disparity(disparity_px: np.ndarray, args) -> np.ndarray:
    """The disparity a user might have at the edge: as rendered, or the edge row's value
    replaced by the coverage-weighted mean of the two steps (an area-resampled map)."""
    d = disparity_px.copy()
    if args.disparity_edge == "mix":
        row = int(math.floor(args.edge + 0.5))
        near_share = float(np.clip(row + 0.5 - args.edge, 0.0, 1.0))
        d[row] = near_share * args.near + (1 - near_share) * args.far
    return d


def render_cli(aif_srgb: np.ndarray, disparity_px: np.ndarray, args) -> np.ndarray:
    """``synth --image`` on an 8-bit PNG and an OpenCV PFM; returns the sRGB result."""
    with tempfile.TemporaryDirectory() as tmp:
        image, disp, out = Path(tmp, "aif.png"), Path(tmp, "d.pfm"), Path(tmp, "out.png")
        io.write_image(image, aif_srgb, bits=8)
        cv2.imwrite(str(disp), disparity_px.astype(np.float32))
        datasets.synthesize_image(image, disp, out, args.focus, args.max_kernel)
        return io.read_image(out)


def render_direct(aif_srgb, disparity_px, aperture_k, renderer, args) -> np.ndarray:
    lin = defocus.defocus_linear(
        srgb_to_linear(aif_srgb), disparity_px, args.focus, aperture_k, renderer
    )
    return linear_to_srgb(np.clip(lin, 0.0, 1.0))


def row_psnr(a: np.ndarray, b: np.ndarray) -> float:
    err = float(np.mean((a - b) ** 2))
    return 10.0 * math.log10(1.0 / max(err, 1e-12))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="120x80")
    ap.add_argument("--edge", type=float, default=44.0, help="edge position, px (row)")
    ap.add_argument("--far", type=float, default=27.0)
    ap.add_argument("--near", type=float, default=40.0)
    ap.add_argument("--focus", type=float, default=40.0)
    ap.add_argument(
        "--background",
        type=float,
        default=None,
        help="disparity of a farther background (sets the largest kernel)",
    )
    ap.add_argument("--max-kernel", type=int, default=23)
    ap.add_argument("--period", type=float, default=12.0, help="far step's stripe period")
    ap.add_argument("--near-period", type=float, default=9.0)
    ap.add_argument("--phase", type=float, default=0.0, help="far stripes' phase at the edge")
    ap.add_argument("--hard", action="store_true", help="hard-edged stripes")
    ap.add_argument("--contrast", action="store_true", help="black/white stripes")
    ap.add_argument("--shared", action="store_true", help="near step has the far stripes")
    ap.add_argument(
        "--hidden",
        type=int,
        default=1,
        help="1: the far step continues behind the near step; 0: it stops",
    )
    ap.add_argument("--disparity-edge", choices=("rendered", "mix"), default="rendered")
    ap.add_argument("--path", choices=("cli", "direct"), default="cli")
    ap.add_argument("--step", type=float, default=1.0, help="exact render's view spacing, px")
    ap.add_argument("--rows", type=int, default=10, help="rows above the edge to print")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    scene = build_edge_scene(width, height, args)
    aif, disp = scenes.render_view(scene, 0.0, 0.0)
    disp = edge_disparity(disp, args)
    k = defocus.aperture_from_max_kernel(disp, args.focus, args.max_kernel)
    exact = scenes.render_defocus_exact(scene, args.focus, k, args.step)
    naive = render_direct(aif, disp, k, "naive", args)
    virtual = (
        render_cli(aif, disp, args)
        if args.path == "cli"
        else render_direct(aif, disp, k, "virtual", args)
    )
    border = int(math.ceil((args.max_kernel - 1) / 2)) + 2
    cols = slice(border, width - border)
    print(
        f"K = {k:.4f}, far step blur radius {k * abs(args.far - args.focus):.2f} px, "
        f"path {args.path}"
    )
    print(" row  disp    aif  virtual  naive  exact | PSNR virtual naive")
    row_edge = int(math.floor(args.edge + 0.5))
    for y in range(row_edge - args.rows, row_edge + 3):
        g = [x[y, cols, 1].mean() for x in (aif, virtual, naive, exact)]
        print(
            f"{y:4d} {disp[y, width // 2]:5.2f}  {g[0]:.3f}  {g[1]:.3f}   {g[2]:.3f}  "
            f"{g[3]:.3f} | {row_psnr(virtual[y, cols], exact[y, cols]):5.1f} "
            f"{row_psnr(naive[y, cols], exact[y, cols]):5.1f}"
        )


if __name__ == "__main__":
    main()
