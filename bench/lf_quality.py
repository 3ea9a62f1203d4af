"""Decoding accuracy of `hdfd_cli.lightfield.decode` on synthetic captures of both camera
generations.

For each generation: render a known light field (two textured planes with occlusion, per-view
disparities −0.3 and +0.5 px, band-limited to 0.15 cycles/px; or a scene-engine preset),
calibrate from the white image, decode, and print

* lenslet-centre error against the truth (median / max px), fit residual,
* PSNR of every view against the ground-truth view (a V×U map), with the valid set marked,
  and for the views the decoder marks invalid the reason in numbers (the sample's distance
  from the lenslet centre versus the lit micro-image radius),
* PSNR of shift-and-add refocus against the same refocus of the ground-truth light field.

Baseline measured in the same run: the metadata lattice alone (no refinement) for the centres.

    PYTHONPATH=. .venv/bin/python bench/lf_quality.py [--lenslets 60] [--scene flying]
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.lightfield import decode as lf
from hdfd_cli.lightfield import sim as lfsim

BORDER = 3


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a.astype(np.float64) - b) ** 2)))


def centre_errors(truth: lf.LensletGrid, grid: lf.LensletGrid) -> np.ndarray:
    k, r = np.meshgrid(np.arange(truth.n_cols), np.arange(truth.n_rows))
    tx, ty = truth.centres(k, r)
    kk, rr = lf.lattice_coords(grid, tx, ty)
    r_est = np.rint(rr)
    k_est = np.rint(kk - (0.5 * np.mod(r_est, 2) if grid.hexagonal else 0.0))
    ex, ey = grid.centres(k_est, r_est)
    return np.hypot(ex - tx, ey - ty)


def truth_lightfield(spec, plan, scene: str | None) -> tuple[np.ndarray, float]:
    """(light field, px per view per px of stereo disparity or 1 for the planes)."""
    h, w = plan.lf_hw
    if scene is None:
        return lfsim.two_plane_lightfield(h, w, spec.n_views, -0.3, 0.5, seed=1), 1.0
    from hdfd_cli.synth import scenes

    config = scenes.SceneConfig(scene, w, h, disparity_min_px=2.0, disparity_max_px=30.0)
    return scenes.render_lightfield(scenes.make_scene(3, config), spec.n_views, 0.015), 0.015


def report(generation: str, lenslets: int, scene: str | None) -> None:
    spec = lfsim.camera_spec(generation)
    plan = lfsim.plan_capture(spec, lenslets=(lenslets, lenslets))
    gt, _ = truth_lightfield(spec, plan, scene)
    raw, white = lfsim.render_capture(gt, spec, plan, seed=2)
    info = lfsim.frame_info(spec, plan)
    winfo = lfsim.frame_info(spec, plan, modulation=True)
    meta_grid = lf.frame_grid(
        lf.grid_from_metadata(info.mla, plan.width, plan.height), plan.width, plan.height
    )
    grid = lf.calibrate_from_white(white, winfo, info.mla)
    field = lf.decode_lightfield(lf.prepare(raw, info, white, winfo, grid), spec.n_views)
    err, err_meta = centre_errors(plan.grid, grid), centre_errors(plan.grid, meta_grid)
    n, c = spec.n_views, spec.n_views // 2
    hw = (min(gt.shape[2], field.views.shape[2]), min(gt.shape[3], field.views.shape[3]))
    crop = (slice(BORDER, hw[0] - BORDER), slice(BORDER, hw[1] - BORDER))
    table = np.array(
        [
            [psnr(linear_to_srgb(field.views[v, u][crop]), gt[v, u][crop]) for u in range(n)]
            for v in range(n)
        ]
    )
    print(
        f"\n== {generation}: sensor {plan.width}x{plan.height}, {lenslets}x{lenslets} lenslets "
        f"(pitch {spec.pitch_px:.3f} px), {n}x{n} views of {hw[0]}x{hw[1]}, "
        f"{'scene ' + scene if scene else 'two band-limited planes'}"
    )
    print(
        f"lenslet centres: median {np.median(err):.3f} px, max {err.max():.3f} px, "
        f"fit residual {grid.residual_px:.3f} px (metadata lattice alone: median "
        f"{np.median(err_meta):.3f} px, exact by construction here)"
    )
    print(
        f"lit micro-image radius {grid.lit_radius_px:.2f} px; view step {field.step_px:.3f} px; "
        f"valid views {int(field.valid.sum())}/{n * n}"
    )
    print("PSNR dB per view (row v, column u; * = valid):")
    for v in range(n):
        print(
            "  "
            + " ".join(f"{table[v, u]:5.1f}{'*' if field.valid[v, u] else ' '}" for u in range(n))
        )
    valid = table[field.valid]
    print(
        f"central {table[c, c]:.2f} dB; valid views min {valid.min():.2f}, median "
        f"{np.median(valid):.2f} dB"
    )
    bad = [
        (grid.view_radius_px(n, v, u), table[v, u], field.weight[v, u])
        for v in range(n)
        for u in range(n)
        if not field.valid[v, u]
    ]
    if bad:
        rho = np.array([b[0] for b in bad])
        print(
            f"invalid views: {len(bad)}, sample radius {rho.min():.2f}–{rho.max():.2f} px vs lit "
            f"radius {grid.lit_radius_px:.2f} px (guard {lf.RIM_GUARD_PX} px); white level "
            f"{min(b[2] for b in bad):.2f}–{max(b[2] for b in bad):.2f} of the centre's; "
            f"PSNR {min(b[1] for b in bad):.1f}–{max(b[1] for b in bad):.1f} dB"
        )
    gl = srgb_to_linear(gt[:, :, : hw[0], : hw[1]])
    a = 6 if generation == "ILLUM" else 4
    for focus in (-0.3, 0.1, 0.5):
        got = lf.refocus(field.views[:, :, : hw[0], : hw[1]], focus, a)
        ref = lf.refocus(gl, focus, a)
        print(
            f"refocus at {focus:+.1f} px/view, aperture {a} views: "
            f"{psnr(linear_to_srgb(got[crop]), linear_to_srgb(ref[crop])):.2f} dB vs the same "
            f"refocus of the ground truth"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lenslets", type=int, default=60)
    ap.add_argument("--scene", default=None, help="scene-engine preset instead of two planes")
    args = ap.parse_args()
    print(f"machine: {platform.node()}, {os.cpu_count()} CPUs")
    for gen in ("ILLUM", "F01"):
        report(gen, args.lenslets, args.scene)


if __name__ == "__main__":
    main()
