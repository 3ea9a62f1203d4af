"""MAE of `hdfd infer` on an `lf-extract` triplet of a simulated rig: the optics lf-extract
wrote, the rig's exact optics, no optics, and SGBM.

PAIR is a folder written by `bench/lf_speed.py` (``disparity.npy``, ``rig.json``), TRIPLET
the `lf-extract` output of its pair, WORK a scratch folder:

    PYTHONPATH=. .venv/bin/python bench/lf_chain.py PAIR TRIPLET WORK

Prints one JSON line: K and d_f written / exact, and the MAE (px, 8 px border left out) of
each variant.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from hdfd_cli.io import read_pfm


def main() -> None:
    pair, trip, work = (Path(a) for a in sys.argv[1:4])
    meta = json.loads((trip / "meta.json").read_text())
    rig = json.loads((pair / "rig.json").read_text())
    ref, a, b = meta["refocus"], rig["ratio"], rig["offset"]
    d_f = (ref["disparity_px_per_view"] - b) / a
    k_blur = ref["blur_radius_views"] * abs(a)
    (y0, x0), (h, w) = meta["window"]["left_origin_yx"], meta["window"]["size_hw"]
    truth = np.load(pair / "disparity.npy")[y0 : y0 + h, x0 : x0 + w]
    variants = {
        "written": [],
        "exact": ["--focus-disparity", f"{d_f:.5f}", "--aperture-k", f"{k_blur:.6f}"],
        "off": ["--optics", "off"],
        "sgbm": ["--model", "sgbm"],
    }
    out = {
        "K_written_exact": [meta["K"], round(k_blur, 5)],
        "d_f_written_exact": [meta["focus_disparity_px"], round(d_f, 3)],
    }
    for name, extra in variants.items():
        cmd = [sys.executable, "-m", "hdfd_cli", "-q", "infer", str(trip), "--out"]
        subprocess.run([*cmd, str(work / name), "--overwrite", *extra], check=True)
        pred = read_pfm(work / name / trip.name / "disparity.pfm")
        out[name] = round(float(np.nanmean(np.abs(pred - truth)[8:-8, 8:-8])), 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
