"""Training throughput (patches/s) of `hdfd train` at 512×256, fp32 vs bf16, per preset.

Runs the real training path (`hdfd_cli.steps.train.train`: cached patch dataset, DataLoader,
autocast, Adam, checkpointing) on synthetic triplets written to a temporary folder, and
reads the per-step throughput from the run's metrics.jsonl (first steps = warm-up, dropped).
Each run is a fresh subprocess that applies what the `hdfd` CLI sets before importing torch
(`hdfd_cli.runtime`). The baseline is fp32 on the same machine in the same run; the ratio
bf16/fp32 is printed.

    python bench/train_speed.py                       # CPU: small + paper Fusion-Net
    python bench/train_speed.py --device cuda --presets paper --batch-size 8
    python bench/train_speed.py --precisions bf16 --deconv auto native   # A/B of deconv paths
    python bench/train_speed.py --precisions bf16 --baseline ../main     # A/B of code versions

--deconv trains once per transposed-convolution path (`HDFD_DECONV`: auto = what hdfd uses,
native = torch's ConvTranspose2d, phase); --baseline DIR also trains with the hdfd_cli package
of another checkout. Variants are interleaved; each one's rate is printed as a ratio to the
first (the baseline, when given).

Targets (issue 6, 2-core CPU): small ≥ 4 patches/s and paper ≥ 0.5 patches/s in bf16.
The machine is shared: the load average before and after is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# workers import the hdfd_cli of the variant they time (--baseline), the others this checkout's
sys.path.insert(0, os.environ.get("HDFD_BENCH_ROOT", str(REPO)))

DECONV_CHOICES = ("auto", "native", "phase")


def _machine() -> str:
    import torch

    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA"
    return (
        f"{cpu}, {os.cpu_count()} logical CPUs, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), {gpu}"
    )


def _write_triplets(folder: Path, count: int, width: int, height: int) -> Path:
    import numpy as np

    from hdfd_cli.io import Triplet, write_triplet

    rng = np.random.default_rng(0)
    for i in range(count):

        def image():
            return rng.random((height, width, 3), dtype=np.float32)

        disparity = rng.uniform(2, 60, (height, width)).astype(np.float32)
        write_triplet(
            folder / f"t{i:03d}",
            Triplet(left=image(), right=image(), defocus=image(), disparity=disparity),
            bits=8,
        )
    return folder


def _apply_cli_runtime() -> None:
    """What the `hdfd` CLI of the timed code version sets before importing torch, if any."""
    try:
        from hdfd_cli.runtime import enable_huge_page_tensors
    except ImportError:  # older checkouts (--baseline) have no process-level settings
        return
    enable_huge_page_tensors()


def measure(args: argparse.Namespace) -> float:
    """Median patches/s of the timed steps of one short training run (worker process)."""
    _apply_cli_runtime()
    import torch

    from hdfd_cli.steps.train import TrainConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    preset, precision = args.worker
    width, height = (int(v) for v in args.patch.split("x"))
    config = TrainConfig(
        arch=args.arch,
        preset=preset,
        steps=args.warmup + args.steps,
        batch_size=args.batch_size,
        patch_width=width,
        patch_height=height,
        workers=0,
        device=args.device,
        precision=precision,
        log_every=1,
        save_every=0,
        val_every=0,
    )
    train([args.data], args.run_dir, config, progress=False, overwrite=True)
    records = [
        json.loads(line) for line in (args.run_dir / "metrics.jsonl").read_text().splitlines()
    ]
    rates = [r["patches_per_s"] for r in records if r["kind"] == "step"][args.warmup :]
    return statistics.median(rates)


def run_worker(
    args: argparse.Namespace,
    data: Path,
    run_dir: Path,
    preset: str,
    precision: str,
    variant: tuple[str, Path, str],
) -> float | str:
    """patches/s of one (preset, precision, code variant) in a subprocess, or an error line."""
    _, root, deconv = variant
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        preset,
        precision,
        "--data",
        str(data),
        "--run-dir",
        str(run_dir),
        "--arch",
        args.arch,
        "--device",
        args.device,
        "--batch-size",
        str(args.batch_size),
        "--steps",
        str(args.steps),
        "--warmup",
        str(args.warmup),
        "--patch",
        args.patch,
    ]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    env = {
        **os.environ,
        "PYTHONPATH": str(root),
        "HDFD_BENCH_ROOT": str(root),
        "HDFD_DECONV": deconv,
    }
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        return (done.stderr.strip().splitlines() or ["failed"])[-1]
    return float(done.stdout.strip().splitlines()[-1])


def _variants(args: argparse.Namespace) -> list[tuple[str, Path, str]]:
    """(label, package root, HDFD_DECONV) of every code variant; the baseline first."""
    own = [(f"deconv={d}", REPO, d) for d in args.deconv]
    return ([("baseline", args.baseline.resolve(), "auto")] if args.baseline else []) + own


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", default="fusion")
    parser.add_argument("--presets", nargs="+", default=["small", "paper"])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per setting")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--patch", default="512x256")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--deconv",
        nargs="+",
        default=["auto"],
        choices=DECONV_CHOICES,
        help="transposed-conv paths to time (native = torch's ConvTranspose2d)",
    )
    parser.add_argument(
        "--baseline",
        type=Path,
        help="also time the hdfd_cli of this checkout (e.g. main), interleaved",
    )
    parser.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--run-dir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(measure(args))
        return
    width, height = (int(v) for v in args.patch.split("x"))
    variants = _variants(args)
    print(f"machine: {_machine()}")
    print(f"load average at start: {os.getloadavg()}")
    print(
        f"{args.arch} at {width}×{height}, batch {args.batch_size}, device {args.device}, "
        f"median of {args.steps} steps after {args.warmup} warm-up"
    )
    with tempfile.TemporaryDirectory() as tmp:
        count = args.batch_size * (args.steps + args.warmup)
        data = _write_triplets(Path(tmp) / "data", count, width, height)
        for preset in args.presets:
            rates: dict[tuple[str, str], float] = {}
            for precision in args.precisions:
                for label, root, deconv in variants:
                    start = time.perf_counter()
                    rate = run_worker(
                        args, data, Path(tmp) / "run", preset, precision, (label, root, deconv)
                    )
                    took = f"({time.perf_counter() - start:.0f} s incl. start-up)"
                    if isinstance(rate, str):
                        print(f"  {preset:6s} {precision} {label}: ERROR {rate}", flush=True)
                        continue
                    rates[precision, label] = rate
                    first = rates.get((precision, variants[0][0]))
                    ratio = (
                        f", {rate / first:.2f}× {variants[0][0]}"
                        if first and label != variants[0][0]
                        else ""
                    )
                    print(
                        f"  {preset:6s} {precision} {label}: {rate:7.3f} patches/s{ratio} {took}",
                        flush=True,
                    )
            main_label = variants[-len(args.deconv)][0]
            if ("fp32", main_label) in rates and ("bf16", main_label) in rates:
                ratio = rates["bf16", main_label] / rates["fp32", main_label]
                print(f"  {preset:6s} bf16 / fp32 = {ratio:.2f}× ({main_label})")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
