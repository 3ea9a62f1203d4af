"""Training throughput (patches/s) of `hdfd train` at 512×256, fp32 vs bf16, per preset.

Runs the real training path (`hdfd_cli.train.train`: cached patch dataset, DataLoader,
autocast, Adam, checkpointing) on synthetic triplets written to a temporary folder, and
reads the per-step throughput from the run's metrics.jsonl (first steps = warm-up, dropped).
The baseline is fp32 on the same machine in the same run; the ratio bf16/fp32 is printed.

    python bench/train_speed.py                       # CPU: small + paper Fusion-Net
    python bench/train_speed.py --device cuda --presets paper --batch-size 8
    python bench/train_speed.py --precisions bf16 --deconv auto native   # A/B of deconv paths

--deconv trains once per transposed-convolution path (auto = what hdfd uses, native = torch's
ConvTranspose2d as before the phase path, phase), interleaved, and prints ratios to the first.

Targets (issue 6, 2-core CPU): small ≥ 4 patches/s and paper ≥ 0.5 patches/s in bf16.
The machine is shared: the load average before and after is printed with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hdfd_cli.io import Triplet, write_triplet
from hdfd_cli.models.blocks import DECONV_IMPLS, set_deconv_impl
from hdfd_cli.train import TrainConfig, train


def _machine() -> str:
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no CUDA"
    return (f"{cpu}, {os.cpu_count()} logical CPUs, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), {gpu}")


def _write_triplets(folder: Path, count: int, width: int, height: int) -> Path:
    rng = np.random.default_rng(0)
    for i in range(count):
        def image():
            return rng.random((height, width, 3), dtype=np.float32)
        disparity = rng.uniform(2, 60, (height, width)).astype(np.float32)
        write_triplet(folder / f"t{i:03d}", Triplet(left=image(), right=image(),
                                                    defocus=image(), disparity=disparity),
                      bits=8)
    return folder


def measure(data: Path, run_dir: Path, arch: str, preset: str, precision: str, device: str,
            batch_size: int, steps: int, warmup: int, width: int, height: int) -> float:
    """Median patches/s of the timed steps of one short training run."""
    config = TrainConfig(arch=arch, preset=preset, steps=warmup + steps, batch_size=batch_size,
                         patch_width=width, patch_height=height, workers=0, device=device,
                         precision=precision, log_every=1, save_every=0, val_every=0)
    train([data], run_dir, config, progress=True, overwrite=True)
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rates = [r["patches_per_s"] for r in records if r["kind"] == "step"][warmup:]
    return statistics.median(rates)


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
    parser.add_argument("--deconv", nargs="+", default=["auto"], choices=DECONV_IMPLS,
                        help="transposed-conv paths to time (native = before the phase path)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.patch.split("x"))
    print(f"machine: {_machine()}")
    print(f"load average at start: {os.getloadavg()}")
    print(f"{args.arch} at {width}×{height}, batch {args.batch_size}, device {args.device}, "
          f"median of {args.steps} steps after {args.warmup} warm-up")
    with tempfile.TemporaryDirectory() as tmp:
        count = args.batch_size * (args.steps + args.warmup)
        data = _write_triplets(Path(tmp) / "data", count, width, height)
        for preset in args.presets:
            rates = {}
            for precision in args.precisions:
                for deconv in args.deconv:
                    set_deconv_impl(deconv)
                    start = time.perf_counter()
                    rates[precision, deconv] = rate = measure(
                        data, Path(tmp) / "run", args.arch, preset, precision, args.device,
                        args.batch_size, args.steps, args.warmup, width, height)
                    print(f"  {preset:6s} {precision} deconv={deconv:6s}: {rate:7.3f} patches/s "
                          f"({time.perf_counter() - start:.0f} s incl. start-up)", flush=True)
                    first = rates[precision, args.deconv[0]]
                    if deconv != args.deconv[0]:
                        print(f"  {preset:6s} {precision} {deconv} / {args.deconv[0]} = "
                              f"{rate / first:.2f}×")
            main_deconv = args.deconv[0]
            if ("fp32", main_deconv) in rates and ("bf16", main_deconv) in rates:
                ratio = rates["bf16", main_deconv] / rates["fp32", main_deconv]
                print(f"  {preset:6s} bf16 / fp32 = {ratio:.2f}× (deconv={main_deconv})")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
