"""Bit-identity of the shipped models' predictions across a refactor (issue 25).

Run once on the code before the change (``--save``) and once after (``--compare``): every
case must give max |Δ| = 0 (bitwise equal float32 maps, NaNs in the same places). Every run
also prints the sha256 of each case's ``disparity.pfm`` (of the float32 map for the library
case), so two runs can be compared by their printed lines alone.

    python bench/refactor_identity.py --data build/identity/data --save build/identity/before
    python bench/refactor_identity.py --data build/identity/data --compare build/identity/before
    python bench/refactor_identity.py --data build/identity/data    # hashes only

The triplets are made by ``hdfd synth`` when missing (a 960×540 and a 256×128 test triplet).
The cases run ``hdfd infer`` (the CLI, as a user does) on each triplet: the shipped hybrid
with the optics given (meta.json), always estimated (``--optics estimate``), partly missing
(K removed from a copy's meta.json, so d_f is given and K estimated), off, with a given
``--max-disparity``, and the paper's dfd/stereo/fusion; and, through the library, the hybrid
without its stereo hint (the ablation's condition).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

SIZES = {
    "960x540": ["--size", "960x540", "--seed", "3"],
    "256x128": ["--size", "256x128", "--max-disparity", "32", "--seed", "3"],
}
CLI_CASES = {
    "hybrid-given": ["--model", "hybrid"],
    "hybrid-estimated": ["--model", "hybrid", "--optics", "estimate"],
    "hybrid-off": ["--model", "hybrid", "--optics", "off"],
    "hybrid-range40": ["--model", "hybrid", "--max-disparity", "40"],
    "hybrid-flags": ["--model", "hybrid", "--focus-disparity", "10", "--aperture-k", "0.05"],
    "dfd": ["--model", "dfd"],
    "stereo": ["--model", "stereo"],
    "fusion": ["--model", "fusion"],
}


def hdfd(*args: str) -> None:
    subprocess.run(
        [sys.executable, "-m", "hdfd_cli", "--quiet", *args], check=True, stdout=subprocess.DEVNULL
    )


def make_data(data: Path) -> dict[str, Path]:
    """Triplet folder per case name prefix (size, and the partly-missing-optics copy)."""
    triplets = {}
    for size, flags in SIZES.items():
        root = data / size
        if not (root / "manifest.json").is_file():
            hdfd("synth", "--procedural", "--train", "0", "--test", "1", *flags, "--out", str(root))
        triplet = next(p for p in sorted((root / "test").iterdir()) if p.is_dir())
        triplets[size] = triplet
        partial = data / f"{size}-no-k" / triplet.name
        if not partial.is_dir():
            shutil.copytree(triplet, partial)
            meta = json.loads((partial / "meta.json").read_text())
            meta.pop("K")
            (partial / "meta.json").write_text(json.dumps(meta))
        triplets[f"{size}-no-k"] = partial
    return triplets


def library_no_hint(triplet: Path) -> np.ndarray:
    """The hybrid without its stereo hint, optics given (meta.json), through the library."""
    from hdfd_cli.methods import resolve_model

    method = resolve_model("hybrid", device="cpu")
    try:
        from hdfd_cli.triplets import load_triplet
    except ImportError:  # before issue 25: a module attribute copied onto the inference copy
        from hdfd_cli.infer import load_triplet

        from hdfd_cli.optics import triplet_optics

        loaded = load_triplet(triplet, method.inputs)
        method.model.use_stereo_hint = False
        return method.predict({**loaded.images, "optics": triplet_optics(triplet)})
    loaded = load_triplet(triplet, method.inputs).with_optics(None)
    method.use_stereo_hint = False
    return method.predict_batch([loaded.method_inputs()])[0]


def predictions(data: Path, work: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The disparity maps and the sha256 of each ``disparity.pfm`` (library case: of the map)."""
    from hdfd_cli import io

    out = {}
    digests = {}
    for key, triplet in make_data(data).items():
        cases = CLI_CASES if "no-k" not in key else {"hybrid-given": CLI_CASES["hybrid-given"]}
        for case, flags in cases.items():
            folder = work / key / case
            shutil.rmtree(folder, ignore_errors=True)
            hdfd("infer", str(triplet), "--out", str(folder), "--device", "cpu", *flags)
            pfm = folder / triplet.name / "disparity.pfm"
            out[f"{key}/{case}"] = io.read_pfm(pfm)
            digests[f"{key}/{case}"] = hashlib.sha256(pfm.read_bytes()).hexdigest()
            print(f"{key}/{case}", file=sys.stderr)
        if "no-k" not in key:
            value = np.ascontiguousarray(library_no_hint(triplet), dtype=np.float32)
            out[f"{key}/hybrid-no-hint"] = value
            digests[f"{key}/hybrid-no-hint"] = hashlib.sha256(value.tobytes()).hexdigest()
    return out, digests


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--save", type=Path)
    group.add_argument("--compare", type=Path)
    args = parser.parse_args()
    base = args.save or args.compare or args.data.with_name(args.data.name + "-hashes")
    work = base.with_name(base.name + "-work")
    got, digests = predictions(args.data, work)
    for key, digest in digests.items():
        print(f"{digest}  {key}")
    if not (args.save or args.compare):
        return 0
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
        np.savez(args.save / "predictions.npz", **{k.replace("/", "__"): v for k, v in got.items()})
        print(f"saved {len(got)} predictions to {args.save}")
        return 0
    before = dict(np.load(args.compare / "predictions.npz"))
    failed = 0
    for key, value in got.items():
        old = before.get(key.replace("/", "__"))
        if old is None:
            print(f"{key}: missing in {args.compare}")
            failed += 1
            continue
        same = old.shape == value.shape and np.array_equal(old, value, equal_nan=True)
        delta = float(np.nanmax(np.abs(old - value))) if old.shape == value.shape else np.inf
        print(
            f"{key:40s} {value.shape[1]}x{value.shape[0]}  max|Δ| = {delta:g}"
            f"{'' if same else '  DIFFERS'}"
        )
        failed += not same
    print(f"{len(got) - failed}/{len(got)} bit-identical")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
