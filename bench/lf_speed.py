"""Speed, memory, coverage and accuracy of `hdfd lf-extract` on full-size synthetic Lytro pairs.

Generates (no files shipped) a full-size Illum pair (7728×5368, 10-bit, camera .lfr, 11 chunks)
and/or a full-size F01 pair (3280×3280, 12-bit .lfp) with `lfsim.write_stereo_pair`: two units
(two serials, each with its own white-image LFP, the right unit's lattice 2.3 / −1.1 px
elsewhere on its sensor) of a stereo rig (`lfsim.StereoRig`, bands at `--bands` stereo
disparities, ratio `--ratio` of **either sign** per camera, offset `--offset`) with lattices
rotated by `--rotation-deg`. Then times ``hdfd lf-extract LEFT RIGHT --out DIR --white-left W
--white-right W`` in a fresh process (wall clock including interpreter start and imports; CPU
time and peak RSS of that process — on a shared machine the CPU time is the figure that does
not depend on the other load; the 1-minute load average before and after each run is
printed). Reported besides: lenslet coverage of both cameras (decoded / inside the sensor),
central-view PSNR of left.png and right.png against the truth, the white-vs-capture lattice
check, and K / focus_disparity_px against the rig's exact values. Baseline measured in the
same run: imageio's Lytro plugin merely reading both raw images. Targets: Illum ≤ 15 s,
F01 ≤ 5 s, ≤ 4 GiB, coverage ≥ 97 %, central views ≥ 35 dB, K within 10 %, d_f within 1 px.

    PYTHONPATH=. .venv/bin/python bench/lf_speed.py [--generation illum|f01|both] [--repeat N]
        [--workdir DIR [--reuse]] [--rotation-deg 0.5] [--sign -1|1]
        [--bands 3.3,7.6,13.9]

Pairs live in ``DIR/<generation>_<neg|pos>/`` (``--reuse`` takes them from there).
"""

from __future__ import annotations

import argparse
import json
import math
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


#: per camera: |ratio| and |offset| of the rig (the held-out pairs of issue 22: K ≈ 0.43 / 0.70)
RIG = {"F01": (0.098, -0.7), "ILLUM": (0.113, -0.8)}


def pair_folder(base: Path, generation: str, sign: float) -> Path:
    return base / f"{generation.lower()}_{'neg' if sign < 0 else 'pos'}"


def make_pair(generation: str, folder: Path, rotation_deg: float, sign: float, bands) -> dict:
    """Render and write a full-size synthetic stereo pair with white images; returns paths."""

    from hdfd_cli.lightfield import sim as lfsim

    ratio, offset = (sign * v for v in RIG[generation])
    rig = lfsim.StereoRig(view_disparity_ratio=ratio, offset_px_per_view=offset)
    t0 = time.perf_counter()
    pair = lfsim.write_stereo_pair(
        folder,
        generation,
        rig,
        tuple(bands),
        sensor_wh=SENSORS[generation],
        seed=5,
        right_offset_px=(2.3, -1.1),
        rotation_rad=math.radians(rotation_deg),
    )
    for side in "LR":
        np.save(folder / f"central_{side}.npy", pair.central[side])
    np.save(folder / "disparity.npy", pair.disparity)
    (folder / "rig.json").write_text(
        json.dumps({"ratio": ratio, "offset": offset, "stereo_px": pair.stereo_px})
    )
    return {"paths": pair.paths, "gen_s": time.perf_counter() - t0}


def reuse(generation: str, folder: Path) -> dict | None:
    """Paths of a pair made by an earlier run in `folder`, or None."""
    ext = ".lfr" if generation == "ILLUM" else ".lfp"
    paths = {
        "L": folder / f"L{ext}",
        "R": folder / f"R{ext}",
        "Lw": folder / "L_white.lfp",
        "Rw": folder / "R_white.lfp",
    }
    truth = [folder / f"central_{s}.npy" for s in "LR"] + [folder / "rig.json"]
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
    """Seconds for imageio's Lytro plugin to read both raw images (NaN if it cannot: its F01
    reader needs exactly 5 padding bytes after the table of contents)."""
    import imageio.v2 as iio

    fmt = "lytro-lfr" if generation == "ILLUM" else "lytro-lfp"
    t0 = time.perf_counter()
    for side in ("L", "R"):
        try:
            img = iio.imread(
                paths[side],
                format=fmt,
                **({"include_thumbnail": False} if fmt == "lytro-lfr" else {}),
            )
        except RuntimeError:
            return float("nan")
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
        truth = np.load(folder / f"central_{side}.npy")[y0 : y0 + h, x0 : x0 + w]
        err = img[4 : h - 4, 4 : w - 4] - truth[4 : h - 4, 4 : w - 4]
        out_db.append(float(10 * np.log10(1 / np.mean(err.astype(np.float64) ** 2))))
    return out_db[0], out_db[1]


def exact_optics(folder: Path, meta: dict) -> tuple[float, float]:
    """The rig's exact (focus_disparity_px, K) for the refocus lf-extract chose."""
    from hdfd_cli.lightfield import sim as lfsim

    spec = json.loads((folder / "rig.json").read_text())
    rig = lfsim.StereoRig(spec["ratio"], spec["offset"])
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
        "rotation_deg": round(math.degrees(cams["left"]["calibration"]["rotation_rad"]), 3),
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
        "slope_got_exact": [
            meta["stereo_relation"]["slope"],
            json.loads((folder / "rig.json").read_text())["ratio"],
        ],
        "white_vs_capture_px_left_right": [
            cams[s]["calibration"].get("white_vs_capture_px") for s in ("left", "right")
        ],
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
    ap.add_argument("--sign", type=float, choices=[-1.0, 1.0], default=-1.0, help="rig ratio sign")
    ap.add_argument("--bands", default="3.3,7.6,13.9", help="stereo disparities of the bands, px")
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
            folder = pair_folder(base, gen, args.sign)
            folder.mkdir(parents=True, exist_ok=True)
            made = reuse(gen, folder) if args.reuse else None
            bands = [float(b) for b in args.bands.split(",")]
            made = made or make_pair(gen, folder, args.rotation_deg, args.sign, bands)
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
