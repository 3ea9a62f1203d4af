"""Speed of the procedural scene engine (hdfd_cli.synth.scenes).

Prints, for the machine it runs on:
  1. make_scene + render_stereo of a 960x540 scene of every preset (left/right views, both
     disparities, occlusion mask), against a baseline of two plain bicubic warps of a
     960x540 RGB frame measured in the same run;
  2. render_defocus_exact of a 480x272 "flying" frame whose largest blur kernel is 23 px
     (radius 11 px, focus at mid-range), with lens samples spaced for <= 0.5 px view steps,
     against a baseline of one 23 px disk convolution (cv2.filter2D) of the same frame.

Usage:  python bench/scene_speed.py [--seed 0] [--repeat 3] [--kernel-px 23]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import cv2
import numpy as np

from hdfd_cli.synth import scenes


def timed(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return (
        f"{platform.system()} {platform.machine()}, processor {cpu!r}, "
        f"{os.cpu_count()} logical cores, OpenCV threads {cv2.getNumThreads()}, "
        f"numpy {np.__version__}, OpenCV {cv2.__version__}"
    )


def bench_stereo(seed: int, repeat: int, preset: str = "flying") -> None:
    cfg = scenes.SceneConfig(preset=preset, width=960, height=540)
    t_make, scene = timed(lambda: scenes.make_scene(seed, cfg), repeat)
    t_stereo, views = timed(lambda: scenes.render_stereo(scene), repeat)
    frame = np.random.default_rng(0).random((540, 960, 3), dtype=np.float32)
    shift = np.array([[1.0, 0.0, 0.3], [0.0, 1.0, 0.0]])

    def two_warps():
        for _ in range(2):
            cv2.warpAffine(frame, shift, (960, 540), flags=cv2.INTER_CUBIC)

    t_base, _ = timed(two_warps, repeat)
    d = views.disparity_left
    print(
        f"stereo 960x540 '{preset}' seed {seed}: {len(scene.layers)} layers, "
        f"disparity {np.nanmin(d):.1f}..{np.nanmax(d):.1f} px"
    )
    print(f"  make_scene      {t_make * 1e3:8.1f} ms")
    print(
        f"  render_stereo   {t_stereo * 1e3:8.1f} ms   "
        f"({t_stereo / t_base:.1f}x two plain 960x540 bicubic warps = {t_base * 1e3:.1f} ms)"
    )


def bench_defocus(seed: int, kernel_px: int) -> None:
    cfg = scenes.SceneConfig(preset="flying", width=480, height=272)
    scene = scenes.make_scene(seed, cfg)
    lo, hi = scene.disparity_bounds(margin_px=4.0)
    focus = 0.5 * (lo + hi)
    radius = (kernel_px - 1) / 2.0
    k = radius / max(hi - focus, focus - lo)
    n_samples = len(scenes.lens_samples(k, max(hi - focus, focus - lo), 0.5)[1])
    t0 = time.perf_counter()
    out = scenes.render_defocus_exact(scene, focus, k, max_step_px=0.5)
    t_exact = time.perf_counter() - t0
    left, _ = scenes.render_view(scene, 0.0, 0.0)
    disk = np.zeros((kernel_px, kernel_px), np.float32)
    cv2.circle(disk, (kernel_px // 2, kernel_px // 2), int(radius), 1.0, -1)
    t_base, _ = timed(lambda: cv2.filter2D(left, -1, disk / disk.sum()), 3)
    print(
        f"exact defocus 480x272 'flying' seed {seed}: {len(scene.layers)} layers, "
        f"disparity {lo:.1f}..{hi:.1f} px, focus {focus:.1f} px, K {k:.4f}, "
        f"max kernel {kernel_px} px, {n_samples} lens samples (<= 0.5 px steps)"
    )
    print(
        f"  render_defocus_exact {t_exact:8.2f} s  ({t_exact / n_samples * 1e3:.2f} ms per view; "
        f"{t_exact / t_base:.0f}x one {kernel_px} px disk filter2D = {t_base * 1e3:.1f} ms); "
        f"mean |defocus - left| {np.abs(out - left).mean():.4f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--kernel-px", type=int, default=23)
    args = parser.parse_args()
    print(f"machine: {machine()}")
    print(f"load average at start: {os.getloadavg()[0]:.2f} (other work may share the CPU)")
    for preset in scenes.PRESETS:
        bench_stereo(args.seed, args.repeat, preset)
    bench_defocus(args.seed, args.kernel_px)


if __name__ == "__main__":
    main()
