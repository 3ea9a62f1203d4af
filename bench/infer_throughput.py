"""`hdfd infer` throughput against the model's bare forward time, measured in the same run.

Generates N triplets (default 100 of 960×540, 8-bit PNG, random textures), saves a freshly
initialised checkpoint (default: fusion, preset `small`), then measures

1. bare forward: `predict` on pre-decoded, in-memory batches (no file I/O), N images;
2. `infer()` (the library call behind `hdfd infer`): decode, forward, encode and write every
   output (PFM, 16-bit PNG, preview, sidecar) for the same N triplets — 1 and 2 alternate
   in `--rounds` chunks, so drifting load from other processes hits both alike;
3. optionally (`--cli`) the `hdfd infer` command as a subprocess (adds interpreter start-up,
   torch import and checkpoint loading, amortised over N).

and prints images/s, CPU time per image and the ratio infer/bare (target: ratio ≤ 1.10).

    .venv/bin/python bench/infer_throughput.py [--n 100] [--arch fusion] [--preset small]
        [--batch-size 1] [--device auto] [--precision auto] [--rounds 4] [--threads 0] [--cli]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from hdfd_cli import infer, io
from hdfd_cli.checkpoint import save_checkpoint
from hdfd_cli.models import build_model


def make_triplets(root: Path, n: int, height: int, width: int, distinct: int = 4) -> list[Path]:
    """N triplet folders; `distinct` different ones, the rest byte copies (same decode cost)."""
    rng = np.random.default_rng(0)
    folders = []
    for i in range(n):
        folder = root / f"{i:04d}"
        if i < distinct:
            base = rng.random((height // 4, width // 4, 3)).astype(np.float32)
            left = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC).clip(0, 1)
            right = np.roll(left, -8, axis=1)
            defocus = cv2.GaussianBlur(left, (0, 0), 3.0)
            io.write_triplet(folder, io.Triplet(left=left, right=right, defocus=defocus,
                                                meta={"bench": i}), bits=8)
        else:
            shutil.copytree(folders[i % distinct], folder)
        folders.append(folder)
    return folders


def bare_forward_seconds(method: infer.ModelMethod, decoded: list[dict], n: int,
                         batch: int) -> float:
    """Forward time of `n` images from pre-decoded, in-memory inputs (no file I/O)."""
    total = 0.0
    for start in range(0, n, batch):
        items = [decoded[(start + k) % len(decoded)] for k in range(min(batch, n - start))]
        t0 = time.perf_counter()
        method.predict_batch(items)
        total += time.perf_counter() - t0
    return total


def io_cpu_seconds(method, folders: list[Path], out: Path) -> float:
    """CPU seconds per triplet of decoding its inputs and writing its outputs, serially."""
    run = infer.RunInfo(method.describe(), 1, "auto")
    loaded = infer.load_triplet(folders[0], method.inputs)
    h, w = loaded.size_hw
    disparity = np.tile(np.linspace(2.0, 90.0, w, dtype=np.float32), (h, 1))
    c0 = time.process_time()
    for i, folder in enumerate(folders[:4]):
        item = infer.load_triplet(folder, method.inputs)
        infer.write_outputs(out / f"io{i}", item, disparity, 0.0, run, None)
    return (time.process_time() - c0) / min(4, len(folders))


def interleaved(method, folders: list[Path], out: Path, config, rounds: int):
    """Alternate bare-forward and infer() chunks so that drifting machine load hits both.

    Returns (bare seconds, infer seconds, bare CPU seconds, infer CPU seconds) over all
    folders. Each infer() chunk fills and drains its own pipeline, which counts against it.
    """
    decoded = [infer.load_triplet(f, method.inputs).images for f in folders[:4]]
    method.predict_batch(decoded[: config.batch_size])  # warm-up
    bare = pipe = bare_cpu = pipe_cpu = 0.0
    chunk = -(-len(folders) // rounds)
    for start in range(0, len(folders), chunk):
        part = folders[start : start + chunk]
        c0 = time.process_time()
        bare += bare_forward_seconds(method, decoded, len(part), config.batch_size)
        c1 = time.process_time()
        t0 = time.perf_counter()
        written = infer.infer(part, method, out, config, progress=True)
        pipe += time.perf_counter() - t0
        pipe_cpu += time.process_time() - c1
        bare_cpu += c1 - c0
        assert len(written) == 4 * len(part)
    return bare, pipe, bare_cpu, pipe_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=100)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=540)
    parser.add_argument("--arch", default="fusion")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=4,
                        help="alternations of bare forward and infer() chunks")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads (0: torch's default)")
    parser.add_argument("--cli", action="store_true", help="also time the hdfd infer command")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory(prefix="hdfd-bench-") as tmp:
        root = Path(tmp)
        folders = make_triplets(root / "in", args.n, args.height, args.width)
        ckpt = root / "model.pt"
        model = build_model(args.arch, preset=args.preset)
        save_checkpoint(ckpt, model, args.arch, model.config)
        method = infer.resolve_model(str(ckpt), device=args.device, precision=args.precision)
        config = infer.InferConfig(batch_size=args.batch_size, workers=args.workers)
        figures = interleaved(method, folders, root / "out", config, args.rounds)
        figures += (io_cpu_seconds(method, folders, root / "io"),)
        cli_s = _time_cli(ckpt, root, args) if args.cli else None

    _report(args, method, figures, cli_s)


def _time_cli(ckpt: Path, root: Path, args) -> float:
    cmd = [sys.executable, "-m", "hdfd_cli", "-q", "infer", str(root / "in"), "--model",
           str(ckpt), "--out", str(root / "out-cli"), "--batch-size", str(args.batch_size),
           "--device", args.device, "--precision", args.precision]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _report(args, method, figures, cli_s: float | None) -> None:
    bare, pipe, bare_cpu, pipe_cpu, io_cpu = figures
    n = args.n
    device = (torch.cuda.get_device_name(method.device) if method.device.type == "cuda"
              else f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                   f"torch threads {torch.get_num_threads()}")
    print(f"machine: {device}; torch {torch.__version__}; load average "
          f"{os.getloadavg()[0]:.1f} (other processes share the CPU when > cores)")
    print(f"model: {args.arch}/{args.preset}, precision {method.precision_used}, "
          f"batch {args.batch_size}, {n} triplets of {args.width}x{args.height}, "
          f"{args.rounds} interleaved rounds")
    print(f"bare forward      {bare:8.2f} s  {n / bare:7.3f} img/s  {bare / n * 1000:8.1f} ms/img"
          f"  CPU {bare_cpu / n * 1000:7.1f} ms/img")
    print(f"infer() pipeline  {pipe:8.2f} s  {n / pipe:7.3f} img/s  {pipe / n * 1000:8.1f} ms/img"
          f"  CPU {pipe_cpu / n * 1000:7.1f} ms/img")
    print(f"ratio infer/bare  {pipe / bare:.3f}  (target <= 1.10)")
    print(f"CPU overhead of the pipeline {(pipe_cpu - bare_cpu) / n * 1000:.1f} ms/img vs decode + "
          f"encode measured alone {io_cpu * 1000:.1f} ms/img (equal = no waste beyond the I/O)")
    if cli_s is not None:
        print(f"hdfd infer (CLI)  {cli_s:8.2f} s  {n / cli_s:7.3f} img/s  "
              f"ratio {cli_s / bare:.3f} (includes start-up and checkpoint loading)")


if __name__ == "__main__":
    main()
