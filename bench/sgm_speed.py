"""Time of the default model and its guard (``--guard-mode sgm``), by part, against OpenCV SGBM.

One procedural 960×540 test triplet (``hdfd synth``, seed 420) is rendered once; each code
version (this checkout, and ``--baseline DIR`` for another checkout, e.g. the commit before a
speed change) is timed in fresh subprocesses on it, ``--rounds`` of them per version with the
versions interleaved (on a shared machine only such A/Bs are to be trusted), each part the
best of ``--repeats`` calls after a warm-up, the best over the rounds reported:

* ``default``: what ``hdfd infer`` runs per triplet with the default model (`hybrid`, its
  default precision): the defocused image aligned, the network, the guard;
* ``network``: the network alone (``guard`` off);
* ``guard``: `prior_sgm.prior_sgm_disparity` as a whole (evidence, volume, SGM, checks,
  fill, conflicts), with the ground truth plus 1 px of seeded noise standing in for the
  network's map;
* its parts: ``evidence`` (`guard.measure_evidence`: SGBM, texture, blur check), ``volume``
  (`classical.cost_volume`: census + blur term), ``aggregate`` (the 8-path SGM),
  ``select`` (winner, sub-pixel, uniqueness and the right view's winners);
* ``sgbm``: hdfd's SGBM baseline (128 disparities, what ``hdfd evaluate --baseline sgbm``
  runs), the reference of the ratios.

``--threads`` (default 1) is given to torch, OpenCV and numba (``NUMBA_NUM_THREADS``) alike;
OpenCV's SGBM uses them too (0.15 s on one, 0.09–0.12 s on two at 960×540 on the 2-core EPYC).

    PYTHONPATH=. .venv/bin/python bench/sgm_speed.py
    PYTHONPATH=. .venv/bin/python bench/sgm_speed.py --baseline ../old-checkout --rounds 3
    PYTHONPATH=. .venv/bin/python bench/sgm_speed.py --threads 2

The machine is printed; timings on a shared machine are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTS = ("default", "network", "guard", "evidence", "volume", "aggregate", "select", "sgbm")


def render(folder: Path) -> Path:
    """One procedural 960×540 test triplet; returns its folder."""
    sys.path.insert(0, str(REPO))
    from hdfd_cli.synth.datasets import SynthConfig, synthesize

    synthesize(None, folder, SynthConfig(train=0, test=1, seed=420, size=(960, 540)))
    return next(p for p in sorted((folder / "test").iterdir()) if p.is_dir())


def worker(triplet: Path, repeats: int, threads: int) -> dict[str, float]:
    """Best wall seconds of each part, in this process (the variant's hdfd_cli on sys.path)."""
    import cv2
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    from hdfd_cli import io
    from hdfd_cli.methods import classical, guard, prior_sgm
    from hdfd_cli.methods.baselines import SGBMBaseline
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.optics import Optics

    images = {n: io.read_image(triplet / f"{n}.png") for n in ("left", "right", "defocus")}
    meta = io.read_json(triplet / "meta.json")
    optics = np.float32([meta["focus_disparity_px"], meta["K"]])
    truth = io.read_pfm(triplet / "disparity.pfm")
    network_px = (truth + np.random.default_rng(0).normal(0, 1, truth.shape)).astype(np.float32)
    range_px = 1.25 * float(np.nanmax(truth)) + 8
    config = classical.ClassicalConfig()
    num_disp = int(range_px) + 2
    with_optics = {**images, "optics": optics}
    cost, _ = classical.cost_volume(with_optics, num_disp, config)
    volume = classical.aggregate(cost, images["left"], config)
    model = resolve_model("hybrid")
    model.warm_up()
    unguarded = resolve_model("hybrid", guard=False)
    unguarded.warm_up()
    stated = [Optics.from_array(optics)]
    sgbm = SGBMBaseline(max_disparity_px=127.0)
    calls = {
        "default": lambda: model.predict_with_optics([images], stated),
        "network": lambda: unguarded.predict_with_optics([images], stated),
        "guard": lambda: prior_sgm.prior_sgm_disparity(images, optics, network_px, range_px),
        "evidence": lambda: guard.measure_evidence(images, optics, network_px, range_px),
        "volume": lambda: classical.cost_volume(with_optics, num_disp, config),
        "aggregate": lambda: classical.aggregate(cost, images["left"], config),
        "select": _select_call(classical, volume, config),
        "sgbm": lambda: sgbm.predict(images),
    }
    best = {}
    for name, call in calls.items():
        call()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
        best[name] = min(times)
    return best


def _select_call(classical, volume, config):
    """The winner-take-all and its checks: `sgm_kernels.select` (one pass), or, in checkouts
    from before it (0.2.1), the numpy passes it replaced."""
    try:
        from hdfd_cli.methods.sgm_kernels import select
    except ImportError:  # a baseline checkout from before the compiled kernels

        def numpy_passes():
            _, best = classical.subpixel_wta(volume)
            classical.unique_mask(volume, best, config.uniqueness)
            classical.right_disparity(volume)

        return numpy_passes
    return lambda: select(volume, config.uniqueness)


def run_variant(root: Path, triplet: Path, repeats: int, threads: int) -> dict[str, float]:
    """Time ``root``'s hdfd_cli in a fresh process."""
    count = str(threads)
    env = {
        **os.environ,
        "PYTHONPATH": str(root),
        "OMP_NUM_THREADS": count,
        "MKL_NUM_THREADS": count,
        "NUMBA_NUM_THREADS": count,
    }
    code = (
        f"import json, sys, pathlib; sys.path.insert(0, {str(REPO / 'bench')!r}); "
        f"import sgm_speed; triplet = pathlib.Path({str(triplet)!r}); "
        f"print(json.dumps(sgm_speed.worker(triplet, {repeats}, {threads})))"
    )
    # -P: no current directory on sys.path, so the variant's hdfd_cli (PYTHONPATH) is the one
    out = subprocess.run(
        [sys.executable, "-P", "-c", code], env=env, capture_output=True, text=True
    )
    if out.returncode != 0:
        raise SystemExit(f"{root}: the timing worker failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to time too")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per part and process")
    ap.add_argument(
        "--rounds", type=int, default=2, help="fresh processes per variant, interleaved"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch, OpenCV and numba threads")
    args = ap.parse_args()
    from bf16_agreement import cpu_text  # bench/ is on sys.path: this script's folder

    print(f"CPU: {cpu_text()}; {args.threads} thread(s); load {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        triplet = render(Path(tmp) / "scene")
        variants = {"this checkout": REPO}
        if args.baseline is not None:
            variants = {"baseline": args.baseline.resolve(), **variants}
        results: dict[str, dict[str, float]] = {}
        for _ in range(args.rounds):
            for name, root in variants.items():
                best = run_variant(root, triplet, args.repeats, args.threads)
                known = results.setdefault(name, best)
                results[name] = {p: min(known[p], best[p]) for p in PARTS}
    print(
        f"load after {os.getloadavg()[0]:.2f}; best of {args.repeats} calls × {args.rounds} "
        "processes, seconds (× SGBM)"
    )
    print("| variant | " + " | ".join(PARTS) + " |")
    print("|---|" + "---:|" * len(PARTS))
    for name, best in results.items():
        cells = [f"{best[p]:.3f} ({best[p] / best['sgbm']:.1f}×)" for p in PARTS]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.baseline is not None:
        ratios = [results["this checkout"][p] / results["baseline"][p] for p in PARTS]
        print("| this / baseline | " + " | ".join(f"{r:.2f}" for r in ratios) + " |")


if __name__ == "__main__":
    main()
