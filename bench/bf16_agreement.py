"""bf16 against fp32 for every shipped model, on generated sets: the record `auto` trusts.

For each shipped model (`hdfd models`), `hdfd evaluate`'s own path (optics from meta.json,
the model's default range) runs once in fp32 and once in bf16 on:

* ``demo``: the `make demo` test set (procedural 256x128, range 32, 4 triplets, seed 7);
* ``960x540``: 3 procedural 960x540 triplets (seed 11), the size the speed figures use.

It prints each precision's MAE against the ground truth, their difference, the time per
image of each precision (same run, same machine) and whether bf16 agrees (|MAE difference|
<= `names.BF16_TOLERANCE_PX` on every set). With --record it writes that verdict into
``hdfd_cli/pretrained/models.json`` as each entry's ``bf16`` record (with the weights'
sha256, so retrained weights are unverified until measured again); `--precision auto` picks
bf16 only for a verified arch on a device with fast bf16.

    PYTHONPATH=. .venv/bin/python bench/bf16_agreement.py               # measure, print
    PYTHONPATH=. .venv/bin/python bench/bf16_agreement.py --record      # and record

bf16 is slow without AMX / AVX512-BF16 but correct, so the agreement can be measured on any
CPU; the times only mean something where bf16 is native (the CPU is printed).
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

SETS = {
    "demo": {"size": (256, 128), "max_disparity_px": 32.0, "test": 4, "seed": 7},
    "960x540": {"size": (960, 540), "max_disparity_px": None, "test": 3, "seed": 11},
}


def cpu_text() -> str:
    """CPU model and its bf16 flags, from /proc/cpuinfo."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")
    except OSError:
        return "unknown CPU"
    model = next(
        (ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")),
        "unknown CPU",
    )
    flags = next(
        (set(ln.split(":", 1)[1].split()) for ln in text.splitlines() if ln.startswith("flags")),
        set(),
    )
    native = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return f"{model}, bf16 flags: {', '.join(native) or 'none (bf16 emulated, slow)'}"


def build_sets(root: Path) -> dict[str, Path]:
    """Render the sets with `synthesize` (seeded: the same bytes on every run)."""
    from hdfd_cli.synth.datasets import SynthConfig, synthesize

    paths = {}
    for name, spec in SETS.items():
        config = SynthConfig(
            train=0,
            test=spec["test"],
            seed=spec["seed"],
            size=spec["size"],
            max_disparity_px=spec["max_disparity_px"],
        )
        synthesize(None, root / name, config, progress=True)
        paths[name] = root / name
    return paths


def measure(model: str, data: Path) -> dict[str, dict[str, float]]:
    """MAE (px) and s/image of one shipped model in fp32 and in bf16 on one set."""
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.steps.evaluate import EvaluateConfig, evaluate

    out = {}
    for precision in ("fp32", "bf16"):
        method = resolve_model(
            model, device="cpu", precision=precision, label=f"{model}-{precision}"
        )
        method.warm_up()
        start = time.perf_counter()
        rep = evaluate([data], [method], EvaluateConfig(), progress=True)
        result = rep.methods[0]
        out[precision] = {
            "mae_px": float(result.summary.mae_px),
            "seconds_per_image": float(result.seconds_per_image),
            "wall_s": time.perf_counter() - start,
        }
    return out


def verdict(records: dict[str, dict[str, dict[str, float]]], tolerance_px: float) -> dict:
    """The ``bf16`` record of one model: per set fp32/bf16 MAE, and whether all agree."""
    per_set = {}
    for name, rec in records.items():
        per_set[name] = {
            "fp32_mae_px": round(rec["fp32"]["mae_px"], 4),
            "bf16_mae_px": round(rec["bf16"]["mae_px"], 4),
            "fp32_s_per_image": round(rec["fp32"]["seconds_per_image"], 3),
            "bf16_s_per_image": round(rec["bf16"]["seconds_per_image"], 3),
        }
    agrees = all(abs(r["bf16_mae_px"] - r["fp32_mae_px"]) <= tolerance_px for r in per_set.values())
    return {"agrees": agrees, "tolerance_px": tolerance_px, "sets": per_set}


def record(results: dict[str, dict], cpu: str) -> Path:
    """Write each model's verdict into models.json (with the measured weights' sha256)."""
    from hdfd_cli.io import read_json, write_json
    from hdfd_cli.models.names import SHIPPED_INDEX

    index = read_json(SHIPPED_INDEX)
    for model, rec in results.items():
        index[model]["bf16"] = {
            **rec,
            "sha256": index[model]["sha256"],
            "cpu": cpu,
            "measured_by": "bench/bf16_agreement.py --record",
        }
    return write_json(SHIPPED_INDEX, index)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", default=None, help="default: every shipped one")
    parser.add_argument("--record", action="store_true", help="write the verdicts to models.json")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    from hdfd_cli.methods.model import shipped_models
    from hdfd_cli.models.names import BF16_TOLERANCE_PX

    cpu = cpu_text()
    print(f"machine: {cpu}")
    models = args.models or sorted(shipped_models())
    results = {}
    with tempfile.TemporaryDirectory(prefix="hdfd-bf16-") as tmp:
        sets = build_sets(Path(tmp))
        print(
            f"{'model':<8} {'set':<8} {'fp32 MAE':>9} {'bf16 MAE':>9} {'diff':>7} "
            f"{'fp32 s':>7} {'bf16 s':>7} {'bf16/fp32':>9}"
        )
        for model in models:
            per_set = {name: measure(model, path) for name, path in sets.items()}
            results[model] = verdict(per_set, BF16_TOLERANCE_PX)
            for name, rec in results[model]["sets"].items():
                diff = rec["bf16_mae_px"] - rec["fp32_mae_px"]
                ratio = rec["bf16_s_per_image"] / max(rec["fp32_s_per_image"], 1e-9)
                print(
                    f"{model:<8} {name:<8} {rec['fp32_mae_px']:9.4f} {rec['bf16_mae_px']:9.4f} "
                    f"{diff:+7.4f} {rec['fp32_s_per_image']:7.3f} "
                    f"{rec['bf16_s_per_image']:7.3f} {ratio:9.2f}"
                )
            print(
                f"{model}: bf16 {'agrees' if results[model]['agrees'] else 'DISAGREES'} "
                f"(tolerance {BF16_TOLERANCE_PX} px)"
            )
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu, "models": results}, indent=2))
    if args.record:
        print(f"recorded in {record(results, cpu)}")


if __name__ == "__main__":
    main()
