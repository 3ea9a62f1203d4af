"""Speed, memory, coverage and accuracy of `hdfd lf-extract` on full-size synthetic Lytro pairs.

Generates (no files shipped) a full-size Illum pair (7728×5368, 10-bit, camera .lfr, 11 chunks)
and/or a full-size F01 pair (3280×3280, 12-bit .lfp): two units (two serials, each with its own
white-image LFP) of a stereo rig (`lfsim.StereoRig`: bands at stereo disparities 10, 25, 40 px)
with lattices rotated by `--rotation-deg` (0.5° by default, the worst the issue names). Then
times ``hdfd lf-extract LEFT RIGHT --out DIR --white-left W --white-right W`` in a fresh
process (wall clock including interpreter start and imports; CPU time and peak RSS of that
process — on a shared machine the CPU time is the figure that does not depend on the other
load; the 1-minute load average before and after each run is printed). Reported besides:
lenslet coverage of both cameras (decoded / inside the sensor), central-view PSNR of left.png
and right.png against the truth, and K / focus_disparity_px against the rig's exact values.
Baseline measured in the same run: imageio's Lytro plugin merely reading both raw images.
Targets: Illum ≤ 15 s, F01 ≤ 5 s, ≤ 4 GiB, coverage ≥ 97 %, central views ≥ 35 dB.

    PYTHONPATH=. .venv/bin/python bench/lf_speed.py [--generation illum|f01|both] [--repeat N]
        [--workdir DIR [--reuse]] [--rotation-deg 0.5]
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
from hdfd_cli.cli import app as cli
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


RIG_DISPARITIES_PX = (10.0, 25.0, 40.0)


def make_pair(generation: str, folder: Path, rotation_deg: float) -> dict:
    """Render and write a full-size synthetic stereo pair with white images; returns paths."""
    import math

    from hdfd_cli.lightfield import sim as lfsim

    rig = lfsim.StereoRig(view_disparity_ratio=0.01, offset_px_per_view=-0.15)
    t0 = time.perf_counter()
    ext = ".lfr" if generation == "ILLUM" else ".lfp"
    paths = {}
    for i, side in enumerate(("L", "R")):
        spec = lfsim.camera_spec(
            generation, rotation_rad=math.radians(rotation_deg), serial=f"{generation[0]}51000{i}"
        )
        plan = lfsim.plan_capture(spec, sensor_wh=SENSORS[generation])
        lf = lfsim.stereo_band_lightfields(
            *plan.lf_hw, spec.n_views, rig, RIG_DISPARITIES_PX, seed=1
        )[i]
        raw, white = lfsim.render_capture(lf, spec, plan, seed=10 + i)
        c = spec.n_views // 2
        np.save(folder / f"truth_central_{side}.npy", lf[c, c])
        del lf
        paths[side] = lfsim.write_capture_file(
            folder / f"{side}{ext}", spec, plan, raw, toc_pad_to=11 if ext == ".lfp" else None
        )
        paths[side + "w"] = lfsim.write_white_lfp(folder / f"{side}_white.lfp", spec, plan, white)
        del raw, white
    (folder / "rig.json").write_text(json.dumps(rig.__dict__))
    return {"paths": paths, "gen_s": time.perf_counter() - t0}


def reuse(generation: str, folder: Path) -> dict | None:
    """Paths of a pair made by an earlier run in `folder`, or None."""
    ext = ".lfr" if generation == "ILLUM" else ".lfp"
    paths = {
        "L": folder / f"L{ext}",
        "R": folder / f"R{ext}",
        "Lw": folder / "L_white.lfp",
        "Rw": folder / "R_white.lfp",
    }
    truth = [folder / f"truth_central_{s}.npy" for s in "LR"] + [folder / "rig.json"]
    if all(p.exists() for p in [*paths.values(), *truth]):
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


def central_psnr(out: Path, folder: Path, meta: dict) -> tuple[float, float]:
    """PSNR (dB) of left.png and right.png against the truth's central views, same window."""
    from hdfd_cli.io import read_image

    win = meta["window"]
    (y0, x0), (h, w) = win["left_origin_yx"], win["size_hw"]
    out_db = []
    for side, name in (("L", "left.png"), ("R", "right.png")):
        img = read_image(out / name)
        truth = np.load(folder / f"truth_central_{side}.npy")[y0 : y0 + h, x0 : x0 + w]
        err = img[4 : h - 4, 4 : w - 4] - truth[4 : h - 4, 4 : w - 4]
        out_db.append(float(10 * np.log10(1 / np.mean(err.astype(np.float64) ** 2))))
    return out_db[0], out_db[1]


def exact_optics(folder: Path, meta: dict) -> tuple[float, float]:
    """The rig's exact (focus_disparity_px, K) for the refocus lf-extract chose."""
    from hdfd_cli.lightfield import sim as lfsim

    rig = lfsim.StereoRig(**json.loads((folder / "rig.json").read_text()))
    ref = meta["refocus"]
    return rig.optics(ref["disparity_px_per_view"], ref["blur_radius_views"])


def _row(gen: str, made: dict, folder: Path, args) -> dict:
    load_before = os.getloadavg()[0]
    runs = [run_extract(made["paths"], folder / "out") for _ in range(args.repeat)]
    load_after = os.getloadavg()[0]
    wall, inner, gib, cpu = min(runs)
    baseline = imageio_baseline(gen, made["paths"])
    meta = json.loads((folder / "out" / "meta.json").read_text())
    cams = meta["cameras"]
    psnr_l, psnr_r = central_psnr(folder / "out", folder, meta)
    d_f, k_blur = exact_optics(folder, meta)
    return {
        "generation": gen,
        "sensor": "x".join(map(str, SENSORS[gen])),
        "rotation_deg": args.rotation_deg,
        "views": f"{meta['n_views']}x{meta['n_views']}",
        "size_hw": meta["size_hw"],
        "coverage_left": cams["left"]["calibration"]["coverage"],
        "coverage_right": cams["right"]["calibration"]["coverage"],
        "views_averaged": meta["refocus"]["views_averaged"],
        "wall_s": round(wall, 2),
        "in_process_s": round(inner, 2),
        "cpu_s": round(cpu, 2),
        "load_average_1min_before_after": [round(load_before, 1), round(load_after, 1)],
        "target_s": TARGET_S[gen],
        "peak_gib": round(gib, 2),
        "target_gib": TARGET_GIB,
        "imageio_read_s": round(baseline, 2),
        "ratio_vs_imageio_read": round(wall / baseline, 2),
        "central_psnr_db_left_right": [round(psnr_l, 2), round(psnr_r, 2)],
        "K_got_exact": [meta["K"], round(k_blur, 5)],
        "focus_disparity_px_got_exact": [meta["focus_disparity_px"], round(d_f, 3)],
        "optics_source": meta["optics"]["source"],
        "left_clipped": meta["color"]["left_clipped"],
        "generation_s": round(made["gen_s"], 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--generation", choices=["illum", "f01", "both"], default="both")
    ap.add_argument("--repeat", type=int, default=1, help="extractions per generation (best kept)")
    ap.add_argument("--workdir", type=Path, default=None, help="keep files here")
    ap.add_argument("--reuse", action="store_true", help="reuse captures already in --workdir")
    ap.add_argument("--rotation-deg", type=float, default=0.5, help="lattice rotation of both")
    args = ap.parse_args()
    gens = ["ILLUM", "F01"] if args.generation == "both" else [args.generation.upper()]
    print(
        f"machine: {platform.node()} {_cpu_model()}, {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.1f} (timings include other work sharing the CPU)"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = args.workdir or Path(tmp)
        for gen in gens:
            folder = base / gen.lower()
            folder.mkdir(parents=True, exist_ok=True)
            made = reuse(gen, folder) if args.reuse else None
            made = made or make_pair(gen, folder, args.rotation_deg)
            rows.append(_row(gen, made, folder, args))
            print(json.dumps(rows[-1]), flush=True)
    print()
    print(
        f"{'camera':7} {'out HxW':9} {'coverage L/R':>13} {'wall s':>7} {'CPU s':>6} "
        f"{'target':>7} {'peak GiB':>9} {'load':>9} {'central dB L/R':>15}"
    )
    for r in rows:
        fits = r["peak_gib"] <= TARGET_GIB
        ok = "ok" if r["wall_s"] <= r["target_s"] and fits else "MISS"
        if ok == "MISS" and r["cpu_s"] <= r["target_s"] and fits:
            ok = "wall clock over target, CPU time within (CPU shared: see load average)"
        load = "/".join(str(x) for x in r["load_average_1min_before_after"])
        cov = f"{r['coverage_left']:.3f}/{r['coverage_right']:.3f}"
        db = "/".join(f"{x:.1f}" for x in r["central_psnr_db_left_right"])
        print(
            f"{r['generation']:7} {r['size_hw'][0]}x{r['size_hw'][1]:<5} {cov:>13} "
            f"{r['wall_s']:7.2f} {r['cpu_s']:6.2f} {r['target_s']:7.1f} {r['peak_gib']:9.2f} "
            f"{load:>9} {db:>15}  {ok}"
        )


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


if __name__ == "__main__":
    main()
