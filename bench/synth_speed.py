"""Seconds per 960×540 synth sample: virtual renderer, naive gather, exact light-field reference.

One procedural frame (scene engine, preset ``flying``) with the worst-case kernel of the
paper's range (23 px); for the two synthesizers the time is a whole sample — defocus
rendering, Poisson noise on the three images, writing the 16-bit triplet — and for the
exact reference it is the defocus alone (light-field integration over the scene's layers,
0.5 px view spacing). Median of ``--repeat`` runs, single process; then one more virtual
sample split into stages (render, Poisson noise, PNG writes, the rest).

    PYTHONPATH=. python bench/synth_speed.py [--size 960x540] [--repeat 3] [--kernel 23]

Target (issue 3): ≤ 1.0 s per sample on a 2-core CPU, so the 910-sample paper set takes
< 20 min with ``--workers 2``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from hdfd_cli import io
from hdfd_cli.synth import datasets, scenes
from hdfd_cli.synth.defocus import DEFAULT_VIEW_SPACING_PX


def time_sample(frame, renderer: str, kernel: int, out: Path, repeat: int) -> tuple[float, float]:
    cfg = datasets.SynthConfig(renderer=renderer)
    filled = datasets.fill_invalid_disparity(frame.disparity_px)
    params = datasets.sample_parameters(cfg, "train", 0, filled)
    lo, hi = float(filled.min()), float(filled.max())
    focus = lo + 0.25 * (hi - lo)
    params.update(
        focus_disparity_px=focus,
        max_kernel_px=kernel,
        K=(kernel - 1) / 2 / max(hi - focus, focus - lo),
        noise_peak_photons=1000.0,
    )
    walls, cpus = [], []
    for i in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        triplet = datasets.render_sample(frame, params, cfg, "train", 0)
        triplet.meta = {"bench": renderer}
        io.write_triplet(out / f"{renderer}-{i}", triplet)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


@contextlib.contextmanager
def stage_timer(totals: dict[str, float]):
    """Accumulate the CPU time of the sample's stages (patched module functions) in totals."""
    from hdfd_cli.synth import defocus

    patched = [
        (defocus, "defocus_linear", "render"),
        (defocus, "add_poisson_noise", "noise"),
        (io, "write_image", "PNG writes"),
    ]
    originals = [getattr(mod, name) for mod, name, _ in patched]

    def timed(fn, label):
        def run(*args, **kwargs):
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                totals[label] = totals.get(label, 0.0) + time.process_time() - c0

        return run

    for (mod, name, label), fn in zip(patched, originals, strict=True):
        setattr(mod, name, timed(fn, label))
    try:
        yield totals
    finally:
        for (mod, name, _), fn in zip(patched, originals, strict=True):
            setattr(mod, name, fn)


def stage_breakdown(frame, kernel: int, out: Path) -> dict[str, float]:
    """CPU seconds of render / noise (3 images) / PNG writes / the rest, one more sample."""
    totals: dict[str, float] = {}
    c0 = time.process_time()
    with stage_timer(totals):
        time_sample(frame, "virtual", kernel, out, 1)
    totals["rest (sRGB, PFM, JSON)"] = time.process_time() - c0 - sum(totals.values())
    return totals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--kernel", type=int, default=23, help="largest kernel diameter, px")
    ap.add_argument("--reference-step", type=float, default=0.5)
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    print(
        f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs "
        f"(load average {os.getloadavg()[0]:.1f}), numpy {np.__version__}; "
        f"{width}x{height}, kernel {args.kernel} px, view spacing {DEFAULT_VIEW_SPACING_PX} px"
    )
    scene = scenes.make_scene(1, scenes.SceneConfig(width=width, height=height))
    views = scenes.render_stereo(scene)
    frame = datasets.Frame(views.left, views.right, views.disparity_left.astype(np.float32))
    with tempfile.TemporaryDirectory() as tmp:
        virtual = time_sample(frame, "virtual", args.kernel, Path(tmp), args.repeat)
        naive = time_sample(frame, "naive", args.kernel, Path(tmp), args.repeat)
        stages = stage_breakdown(frame, args.kernel, Path(tmp))
    d = frame.disparity_px
    lo, hi = float(d.min()), float(d.max())
    focus = lo + 0.25 * (hi - lo)
    k = (args.kernel - 1) / 2 / max(hi - focus, focus - lo)
    t0, c0 = time.perf_counter(), time.process_time()
    scenes.render_defocus_exact(scene, focus, k, args.reference_step)
    exact = (time.perf_counter() - t0, time.process_time() - c0)
    print("\nseconds per sample: wall (CPU time of this process; equal on a quiet machine)")
    print(f"{'method':28s} {'wall':>7s} {'cpu':>7s} {'cpu vs exact':>13s}")
    for name, (wall, cpu) in (
        ("virtual (render+noise+write)", virtual),
        ("naive gather (same)", naive),
        ("exact light field (render)", exact),
    ):
        print(f"{name:28s} {wall:7.2f} {cpu:7.2f} {exact[1] / cpu:12.1f}x")
    print(
        "virtual, one more sample, CPU s by stage: "
        + ", ".join(f"{k} {v:.2f}" for k, v in stages.items())
    )
    cpu = virtual[1]
    print(
        f"\n910 samples with --workers 2 on 2 free cores at {cpu:.2f} CPU-s/sample: "
        f"{910 * cpu / 2 / 60:.1f} min (target < 20 min); per-sample target <= 1.0 s: "
        f"{'met' if cpu <= 1.0 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
