"""Speed and memory of `hdfd lf-extract` on full-size synthetic Lytro pairs.

Generates (no files shipped) a full-size Illum pair (7728×5368, 10-bit, camera .lfr, 11 chunks)
and/or a full-size F01 pair (3280×3280, 12-bit .lfp), each with its own white-image LFP, then
times ``hdfd lf-extract LEFT RIGHT --out DIR --white-left W --white-right W`` in a fresh
process (wall clock including interpreter start and imports; CPU time and peak RSS of that process —
on a shared machine the CPU time is the figure that does not depend on the other load).
Baseline measured in the same run: imageio's Lytro plugin merely reading both raw images
(bit unpacking to float64, no decoding). Targets: Illum ≤ 15 s, F01 ≤ 5 s, ≤ 4 GiB.

    PYTHONPATH=. .venv/bin/python bench/lf_speed.py [--generation illum|f01|both] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SENSORS = {"ILLUM": (7728, 5368), "F01": (3280, 3280)}
TARGET_S = {"ILLUM": 15.0, "F01": 5.0}
TARGET_GIB = 4.0

_CHILD = """
import sys, time
t0 = time.perf_counter()
from hdfd_cli import cli
sys.argv = ["hdfd", "-q", *sys.argv[1:]]
try:
    cli.main()
except SystemExit as e:
    code = e.code
import resource
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0].split()[1]
ru = resource.getrusage(resource.RUSAGE_SELF)
print("BENCH", code, time.perf_counter() - t0, hwm, ru.ru_utime + ru.ru_stime)
"""


def make_pair(generation: str, folder: Path) -> dict:
    """Render and write a full-size synthetic pair with white images; returns paths."""
    from hdfd_cli import lfsim

    spec = lfsim.camera_spec(generation)
    plan = lfsim.plan_capture(spec, sensor_wh=SENSORS[generation])
    t0 = time.perf_counter()
    lf = lfsim.plane_lightfield(*plan.lf_hw, spec.n_views, 0.3, seed=1)
    ext = ".lfr" if generation == "ILLUM" else ".lfp"
    paths = {}
    for i, side in enumerate(("L", "R")):
        raw, white = lfsim.render_capture(lf, spec, plan, seed=10 + i)
        paths[side] = lfsim.write_capture_file(
            folder / f"{side}{ext}", spec, plan, raw, toc_pad_to=11 if ext == ".lfp" else None
        )
        paths[side + "w"] = lfsim.write_white_lfp(folder / f"{side}_white.lfp", spec, plan, white)
        del raw, white
    c = spec.n_views // 2
    np.save(folder / "truth_central.npy", lf[c, c])
    return {"paths": paths, "gen_s": time.perf_counter() - t0, "lf_hw": plan.lf_hw}


def reuse(generation: str, folder: Path) -> dict | None:
    """Paths of a pair made by an earlier run in `folder`, or None."""
    ext = ".lfr" if generation == "ILLUM" else ".lfp"
    paths = {
        "L": folder / f"L{ext}",
        "R": folder / f"R{ext}",
        "Lw": folder / "L_white.lfp",
        "Rw": folder / "R_white.lfp",
    }
    if all(p.exists() for p in paths.values()) and (folder / "truth_central.npy").exists():
        return {"paths": paths, "gen_s": 0.0}
    return None


def run_extract(paths: dict, out: Path) -> tuple[float, float, float, float]:
    """(wall s outside, wall s inside the child, peak RSS GiB, CPU s) of one extraction.

    Peak memory is the child's VmHWM (ru_maxrss would include the parent's RSS at fork).
    """
    args = [
        "lf-extract",
        paths["L"],
        paths["R"],
        "--out",
        out,
        "--overwrite",
        "--white-left",
        paths["Lw"],
        "--white-right",
        paths["Rw"],
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-c", _CHILD, *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    wall = time.perf_counter() - t0
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("BENCH")]
    if not line or line[0].split()[1] != "0":
        raise SystemExit(f"extraction failed:\n{res.stdout}\n{res.stderr}")
    _, _, inner, rss_kib, cpu = line[0].split()
    return wall, float(inner), float(rss_kib) / 2**20, float(cpu)


def imageio_baseline(generation: str, paths: dict) -> float:
    """Seconds for imageio's Lytro plugin to read both raw images."""
    import imageio.v2 as iio

    fmt = "lytro-lfr" if generation == "ILLUM" else "lytro-lfp"
    t0 = time.perf_counter()
    for side in ("L", "R"):
        img = iio.imread(
            paths[side], format=fmt, **({"include_thumbnail": False} if fmt == "lytro-lfr" else {})
        )
        del img
    return time.perf_counter() - t0


def central_psnr(out: Path, folder: Path) -> float:
    from hdfd_cli.io import read_image

    left = read_image(out / "left.png")
    truth = np.load(folder / "truth_central.npy")
    h, w = min(left.shape[0], truth.shape[0]), min(left.shape[1], truth.shape[1])
    err = left[4 : h - 4, 4 : w - 4] - truth[4 : h - 4, 4 : w - 4]
    return float(10 * np.log10(1 / np.mean(err.astype(np.float64) ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--generation", choices=["illum", "f01", "both"], default="both")
    ap.add_argument("--repeat", type=int, default=1, help="extractions per generation (best kept)")
    ap.add_argument("--workdir", type=Path, default=None, help="keep files here")
    ap.add_argument("--reuse", action="store_true", help="reuse captures already in --workdir")
    args = ap.parse_args()
    gens = ["ILLUM", "F01"] if args.generation == "both" else [args.generation.upper()]
    print(
        f"machine: {platform.node()} {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} "
        f"(timings include other work sharing the CPU)"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = args.workdir or Path(tmp)
        for gen in gens:
            folder = base / gen.lower()
            folder.mkdir(parents=True, exist_ok=True)
            made = reuse(gen, folder) if args.reuse else None
            made = made or make_pair(gen, folder)
            runs = [run_extract(made["paths"], folder / "out") for _ in range(args.repeat)]
            wall, inner, gib, cpu = min(runs)
            baseline = imageio_baseline(gen, made["paths"])
            meta = json.loads((folder / "out" / "meta.json").read_text())
            rows.append(
                {
                    "generation": gen,
                    "sensor": "x".join(map(str, SENSORS[gen])),
                    "views": f"{meta['n_views']}x{meta['n_views']}",
                    "size_hw": meta["size_hw"],
                    "views_averaged": meta["refocus"]["views_averaged"],
                    "wall_s": round(wall, 2),
                    "in_process_s": round(inner, 2),
                    "cpu_s": round(cpu, 2),
                    "load_average_1min": round(os.getloadavg()[0], 1),
                    "target_s": TARGET_S[gen],
                    "peak_gib": round(gib, 2),
                    "target_gib": TARGET_GIB,
                    "imageio_read_s": round(baseline, 2),
                    "ratio_vs_imageio_read": round(wall / baseline, 2),
                    "central_psnr_db": round(central_psnr(folder / "out", folder), 2),
                    "generation_s": round(made["gen_s"], 1),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    print()
    print(
        f"{'camera':7} {'sensor':10} {'views':6} {'out HxW':9} {'wall s':>7} {'CPU s':>6} "
        f"{'target':>7} {'peak GiB':>9} {'imageio read s':>15} {'ratio':>6} {'central dB':>11}"
    )
    for r in rows:
        fits = r["peak_gib"] <= TARGET_GIB
        ok = "ok" if r["wall_s"] <= r["target_s"] and fits else "MISS"
        if ok == "MISS" and r["cpu_s"] <= r["target_s"] and fits:
            ok = "wall clock over target, CPU time within (CPU shared: see load average)"
        print(
            f"{r['generation']:7} {r['sensor']:10} {r['views']:6} "
            f"{r['size_hw'][0]}x{r['size_hw'][1]:<5} {r['wall_s']:7.2f} {r['cpu_s']:6.2f} "
            f"{r['target_s']:7.1f} {r['peak_gib']:9.2f} {r['imageio_read_s']:15.2f} "
            f"{r['ratio_vs_imageio_read']:6.2f} {r['central_psnr_db']:11.2f}  {ok}"
        )


if __name__ == "__main__":
    main()
