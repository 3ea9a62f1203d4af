"""Defocus quality of the synth renderers against exact light-field defocus.

Scene (scene engine, band-limited textures): a slanted background (d = 8 + 0.01·(x − W/2)),
a slanted disc (d = 30 + 0.05·(x − x_c)) and a foreground bar plus a 6 px thin bar at d = 50.
Three regimes, each with a largest kernel of 23 px: occluder in focus (d_f = 50), occluder
blurred over a sharp background (d_f = 8), both sides blurred (d_f = 30). Second scene
(issue 15), a stripe staircase: full-width fronto-parallel steps textured with horizontal
stripes, d = 14 (top, background), 27 and 40 (bottom, nearest), each continuing behind the
nearer step below it; regimes near step in focus (d_f = 40), far step in focus (d_f = 14),
both blurred (d_f = 33.5). The same staircase with hard-edged stripes (a 0/1 square wave, no
anti-aliasing: the case where an extrapolating continuation overshoots behind the edge) gives
three more regimes at the same focus disparities.

Reported per renderer: PSNR (sRGB, peak 1) over all pixels / the band within r_max + 1 px of
a disparity edge / the interior, and the band's colour-bleeding (attribution) error: the same
scene is rendered with one-hot layer textures through the reference and the renderer, and
half the L1 difference (linear light) is the fraction of a pixel's light given to the wrong
layer. A border of r_max + 2 px is excluded. Targets (issue 3): band PSNR / attribution
≥ 39 dB / ≤ 0.005, ≥ 29 dB / ≤ 0.005, ≥ 31 dB / ≤ 0.03, and ≥ 2 dB above naive gather and
normalised scatter in every band; issue 15 adds, for every regime of both scenes, band PSNR
≥ naive gather − 0.5 dB.

    PYTHONPATH=. python bench/defocus_quality.py [--size 480x270] [--step 0.5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import cv2
import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.synth import defocus, scenes

REGIMES = (("occluder in focus", 50.0), ("occluder blurred", 8.0), ("both blurred", 30.0))
STAIR_REGIMES = (
    ("stairs: near in focus", 40.0),
    ("stairs: far in focus", 14.0),
    ("stairs: both blurred", 33.5),
)
HARD_STAIR_REGIMES = (
    ("hard stairs: near in focus", 40.0),
    ("hard stairs: far in focus", 14.0),
    ("hard stairs: both blurred", 33.5),
)
RENDERERS = ("virtual", "naive", "scatter")
MAX_KERNEL_PX = 23
TARGETS = {
    "occluder in focus": (39.0, 0.005),
    "occluder blurred": (29.0, 0.005),
    "both blurred": (31.0, 0.03),
}
GATHER_SLACK_DB = 0.5  # issue 15: in every band virtual >= naive gather - 0.5 dB
STAIR_STEPS = ((None, 14.0, 9.0), (1 / 3, 27.0, 13.0), (2 / 3, 40.0, 7.0))
"""Stripe staircase: (top as a fraction of the height or None for the background, d px,
stripe period px); every step continues down behind the nearer ones."""


def _disc(radius: float) -> np.ndarray:
    n = int(math.ceil(radius)) * 2 + 3
    ss = 4
    c = (np.arange(n * ss) + 0.5) / ss - n / 2
    yy, xx = np.meshgrid(c, c, indexing="ij")
    inside = (xx**2 + yy**2 <= radius**2).astype(np.float32)
    return inside.reshape(n, ss, n, ss).mean(axis=(1, 3))


TEXTURE = {"sigma_px": 2.5, "contrast": 0.15}
TEXTURE_KIND = {"kind": "sinusoids"}


def sinusoid_texture(seed: int, h: int, w: int, contrast: float) -> np.ndarray:
    """Band-limited sRGB texture: 8 random plane waves per channel, 0.04–0.2 cycles/px."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    chans = []
    for _ in range(3):
        t = np.zeros((h, w))
        for _ in range(8):
            f, th, ph = rng.uniform(0.04, 0.2), rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
            t += np.sin(2 * np.pi * f * (xx * np.cos(th) + yy * np.sin(th)) + ph)
        chans.append(0.5 + contrast * t / 2.0)  # 8 unit waves: std 2
    return np.clip(np.dstack(chans), 0.0, 1.0).astype(np.float32)


def build_layers(width: int, height: int, onehot: bool) -> list:
    """The three layers; one-hot textures (layer i → colour e_i) for the attribution test."""

    def tex(i: int, h: int, w: int) -> np.ndarray:
        if onehot:
            t = np.zeros((h, w, 3), np.float32)
            t[:, :, i] = 1.0
            return t
        if TEXTURE_KIND["kind"] == "sinusoids":
            return sinusoid_texture(11 + i, h, w, TEXTURE["contrast"])
        return scenes.band_limited_texture(11 + i, h, w, **TEXTURE)

    bg = scenes.make_layer(
        tex(0, height, width), (0.01, 0.0, 8.0 - 0.01 * width / 2), extend=True, name="background"
    )
    radius = 0.26 * height
    cov = _disc(radius)
    n = cov.shape[0]
    xc, yc = 0.6 * width, 0.5 * height
    disc = scenes.make_layer(
        tex(1, n, n),
        (0.05, 0.0, 30.0 - 0.05 * xc),
        origin=(xc - n / 2 + 0.5, yc - n / 2 + 0.5),
        coverage=cov,
        name="disc",
    )
    bars = np.zeros((height, width), np.float32)
    x0 = int(0.2 * width)
    bars[:, x0 : x0 + int(50 * width / 480)] = 1.0
    x1 = int(0.36 * width)
    bars[:, x1 : x1 + 6] = 1.0
    fg = scenes.make_layer(tex(2, height, width), (0.0, 0.0, 50.0), coverage=bars, name="bars")
    return [bg, disc, fg]


def stripes_texture(seed: int, h: int, w: int, period_px: float, hard: bool = False) -> np.ndarray:
    """Horizontal stripes (constant along every row) between two random sRGB colours,
    ``(h, w, 3)``: a soft square wave, or with ``hard`` a 0/1 one (no anti-aliasing)."""
    rng = np.random.default_rng(seed)
    y = np.arange(h, dtype=np.float64)[:, None]
    arg = np.sin(2 * np.pi * y / period_px + rng.uniform(0, 6.3))
    wave = (arg > 0).astype(np.float64) if hard else 0.5 + 0.5 * np.tanh(2.0 * arg)
    c0, c1 = rng.uniform(0.1, 0.9, (2, 3))
    rows = np.clip(c0 + wave[..., None] * (c1 - c0), 0.0, 1.0).astype(np.float32)
    return np.repeat(rows, w, axis=1)


def build_stairs(width: int, height: int, onehot: bool, hard: bool = False) -> list:
    """The stripe staircase of issue 15: fronto-parallel full-width steps, nearest at the
    bottom, each in front of the step above it (an occlusion edge across the whole width);
    ``hard``: hard-edged stripes."""
    m = 40  # hidden rows below each step and margin around the frame, px
    layers = []
    for i, (top, d, period) in enumerate(STAIR_STEPS):
        if top is None:
            h, w, y0 = height + 2 * m, width + 2 * m, -m
        else:
            y_top = top * height
            y0 = int(math.floor(y_top)) - 2
            h, w = height + m - y0, width + 2 * m
        if onehot:
            tex = np.zeros((h, w, 3), np.float32)
            tex[:, :, i] = 1.0
        else:
            tex = stripes_texture(31 + i, h, w, period, hard)
        if top is None:
            layers.append(
                scenes.make_layer(
                    tex, (0.0, 0.0, d), origin=(-m, y0), extend=True, name="stairs background"
                )
            )
            continue
        yy = y0 + np.arange(h, dtype=np.float64)
        cov = np.clip(np.minimum(yy + 0.5, height + m) - np.maximum(yy - 0.5, y_top), 0, 1)
        cov = np.repeat(cov[:, None], w, axis=1).astype(np.float32)
        layers.append(
            scenes.make_layer(tex, (0.0, 0.0, d), origin=(-m, y0), coverage=cov, name=f"step {i}")
        )
    return layers


def build_hard_stairs(width: int, height: int, onehot: bool) -> list:
    return build_stairs(width, height, onehot, hard=True)


def regions(disparity: np.ndarray, r_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Band (within r_max + 1 px of a disparity edge) and interior masks, border excluded."""
    gy, gx = np.gradient(disparity)
    edge = ((np.abs(gx) > 1) | (np.abs(gy) > 1)).astype(np.uint8)
    rr = int(math.ceil(r_max + 1))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rr + 1, 2 * rr + 1))
    band = cv2.dilate(edge, kernel) > 0
    valid = np.zeros_like(band)
    b = int(math.ceil(r_max)) + 2
    valid[b:-b, b:-b] = True
    return band & valid, ~band & valid


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    err = float(np.mean((a[mask] - b[mask]) ** 2))
    return 10.0 * math.log10(1.0 / max(err, 1e-12))


def run_regime(size, focus, step, spacing, build=None):
    w, h = size
    build = build or build_layers
    scene = scenes.scene_from_layers(w, h, build(w, h, False))
    onehot = scenes.scene_from_layers(w, h, build(w, h, True))
    aif, disp = scenes.render_view(scene, 0.0, 0.0)
    aif_1h, _ = scenes.render_view(onehot, 0.0, 0.0)
    K = defocus.aperture_from_max_kernel(disp, focus, MAX_KERNEL_PX)
    r_max = (MAX_KERNEL_PX - 1) / 2
    t0 = time.perf_counter()
    ref = scenes.render_defocus_exact(scene, focus, K, step)
    ref_1h = srgb_to_linear(scenes.render_defocus_exact(onehot, focus, K, step))
    t_ref = (time.perf_counter() - t0) / 2
    band, inner = regions(disp, r_max)
    valid = band | inner
    rows = {}
    for name in RENDERERS:
        t0 = time.perf_counter()
        out = defocus.defocus_linear(srgb_to_linear(aif), disp, focus, K, name, spacing)
        dt = time.perf_counter() - t0
        out = linear_to_srgb(np.clip(out, 0, 1))
        out_1h = defocus.defocus_linear(srgb_to_linear(aif_1h), disp, focus, K, name, spacing)
        attribution = 0.5 * np.abs(out_1h - ref_1h).sum(axis=2)
        rows[name] = {
            "psnr_all": psnr(out, ref, valid),
            "psnr_band": psnr(out, ref, band),
            "psnr_interior": psnr(out, ref, inner),
            "attribution_band": float(attribution[band].mean()),
            "seconds": dt,
        }
    return {"focus_disparity_px": focus, "K": K, "reference_seconds": t_ref, "renderers": rows}


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else the platform's processor."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="480x270")
    ap.add_argument("--step", type=float, default=0.5, help="reference view spacing, px")
    ap.add_argument(
        "--spacing",
        type=float,
        default=defocus.DEFAULT_VIEW_SPACING_PX,
        help="virtual renderer view spacing, px",
    )
    ap.add_argument(
        "--texture",
        choices=("sinusoids", "lowpass"),
        default="sinusoids",
        help="sinusoids: plane waves 0.04-0.2 cycles/px; lowpass: the scene "
        "engine's Gaussian-filtered noise (most power below 0.06 cycles/px)",
    )
    ap.add_argument(
        "--texture-sigma",
        type=float,
        default=TEXTURE["sigma_px"],
        help="texture low-pass sigma, px (band limit)",
    )
    ap.add_argument(
        "--contrast", type=float, default=TEXTURE["contrast"], help="texture standard deviation"
    )
    ap.add_argument("--only", default=None, help="run the regimes whose name holds this")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    TEXTURE.update(sigma_px=args.texture_sigma, contrast=args.contrast)
    TEXTURE_KIND["kind"] = args.texture
    print(
        f"machine: {platform.node()} {cpu_model()}, "
        f"numpy {np.__version__}; size {size[0]}x{size[1]}, reference step {args.step} px, "
        f"virtual view spacing {args.spacing} px; texture {args.texture} {TEXTURE}"
    )
    results, ok = {}, True
    chosen = (
        [(r, f, None) for r, f in REGIMES]
        + [(r, f, build_stairs) for r, f in STAIR_REGIMES]
        + [(r, f, build_hard_stairs) for r, f in HARD_STAIR_REGIMES]
    )
    if args.only:
        chosen = [c for c in chosen if args.only in c[0]]
    for regime, focus, build in chosen:
        res = run_regime(size, focus, args.step, args.spacing, build)
        results[regime] = res
        print(
            f"\n{regime} (d_f = {focus:g}, K = {res['K']:.4f}, reference "
            f"{res['reference_seconds']:.1f} s)"
        )
        print(f"  {'renderer':8s} {'all':>6s} {'band':>6s} {'inner':>6s} {'attrib':>7s} {'s':>6s}")
        for name, r in res["renderers"].items():
            print(
                f"  {name:8s} {r['psnr_all']:6.1f} {r['psnr_band']:6.1f} "
                f"{r['psnr_interior']:6.1f} {r['attribution_band']:7.4f} {r['seconds']:6.2f}"
            )
        v = res["renderers"]["virtual"]
        gather = v["psnr_band"] - res["renderers"]["naive"]["psnr_band"]
        met = gather >= -GATHER_SLACK_DB
        if regime in TARGETS:
            t_psnr, t_att = TARGETS[regime]
            margin = v["psnr_band"] - max(
                res["renderers"][n]["psnr_band"] for n in ("naive", "scatter")
            )
            met &= v["psnr_band"] >= t_psnr and v["attribution_band"] <= t_att and margin >= 2
            print(
                f"  target band ≥ {t_psnr} dB, attribution ≤ {t_att}, ≥ 2 dB over "
                f"baselines: {'met' if met else 'NOT met'} (margin {margin:+.1f} dB)"
            )
        else:
            print(
                f"  target band ≥ naive gather − {GATHER_SLACK_DB} dB: "
                f"{'met' if met else 'NOT met'} ({gather:+.1f} dB)"
            )
        ok &= met
    print(f"\nall targets {'met' if ok else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
