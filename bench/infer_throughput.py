"""`hdfd infer` throughput against the model's bare forward time, measured in the same run.

Generates N triplets (default 100 of 960×540, 8-bit PNG, random textures), saves a freshly
initialised checkpoint (default: fusion, preset `small`), then measures

1. bare forward: `predict` on pre-decoded, in-memory batches (no file I/O), N images, once
   before and once after step 2 (their mean is the reference, so drifting machine load
   biases neither side);
2. `infer()` (the library call behind `hdfd infer`): decode, forward, encode and write every
   output (PFM, 16-bit PNG, preview, sidecar) for the same N triplets;
3. optionally (`--cli`) the `hdfd infer` command as a subprocess (adds interpreter start-up,
   torch import and checkpoint loading, amortised over N).

and prints images/s and the ratio infer/bare (target: within 10 %, i.e. ratio ≤ 1.10).

    .venv/bin/python bench/infer_throughput.py [--n 100] [--arch fusion] [--preset small]
        [--batch-size 1] [--device auto] [--precision auto] [--cli]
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


def bare_forward_seconds(method: infer.ModelMethod, folders: list[Path], batch: int) -> float:
    """Total forward time over all folders' images, pre-decoded (decode not timed)."""
    decoded = [infer.load_triplet(f, method.inputs).images for f in folders[:4]]
    method.predict_batch(decoded[:batch])  # warm-up
    total = 0.0
    for start in range(0, len(folders), batch):
        items = [decoded[(start + k) % len(decoded)]
                 for k in range(min(batch, len(folders) - start))]
        t0 = time.perf_counter()
        method.predict_batch(items)
        total += time.perf_counter() - t0
    return total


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
    parser.add_argument("--cli", action="store_true", help="also time the hdfd infer command")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="hdfd-bench-") as tmp:
        root = Path(tmp)
        folders = make_triplets(root / "in", args.n, args.height, args.width)
        ckpt = root / "model.pt"
        model = build_model(args.arch, preset=args.preset)
        save_checkpoint(ckpt, model, args.arch, model.config)
        method = infer.resolve_model(str(ckpt), device=args.device, precision=args.precision)
        config = infer.InferConfig(batch_size=args.batch_size, workers=args.workers)

        bare_before = bare_forward_seconds(method, folders, args.batch_size)
        t0 = time.perf_counter()
        written = infer.infer([root / "in"], method, root / "out", config, progress=True)
        pipeline = time.perf_counter() - t0
        assert len(written) == 4 * args.n
        bare_after = bare_forward_seconds(method, folders, args.batch_size)
        cli_s = _time_cli(ckpt, root, args) if args.cli else None

    _report(args, method, (bare_before, bare_after), pipeline, cli_s)


def _time_cli(ckpt: Path, root: Path, args) -> float:
    cmd = [sys.executable, "-m", "hdfd_cli", "-q", "infer", str(root / "in"), "--model",
           str(ckpt), "--out", str(root / "out-cli"), "--batch-size", str(args.batch_size),
           "--device", args.device, "--precision", args.precision]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _report(args, method, bares: tuple[float, float], pipeline: float, cli_s) -> None:
    """Print the figures; the bare time is the mean of the runs before and after infer()."""
    n = args.n
    bare = sum(bares) / 2
    device = (torch.cuda.get_device_name(method.device) if method.device.type == "cuda"
              else f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                   f"torch threads {torch.get_num_threads()}")
    print(f"machine: {device}; torch {torch.__version__}")
    print(f"model: {args.arch}/{args.preset}, precision {method.precision_used}, "
          f"batch {args.batch_size}, {n} triplets of {args.width}x{args.height}")
    print(f"bare forward      {bare:8.2f} s  {n / bare:7.2f} img/s  {bare / n * 1000:8.1f} ms/img"
          f"  (before {bares[0]:.2f} s, after {bares[1]:.2f} s)")
    print(f"infer() pipeline  {pipeline:8.2f} s  {n / pipeline:7.2f} img/s  "
          f"ratio {pipeline / bare:.3f} (target <= 1.10)")
    if cli_s is not None:
        print(f"hdfd infer (CLI)  {cli_s:8.2f} s  {n / cli_s:7.2f} img/s  "
              f"ratio {cli_s / bare:.3f} (includes start-up and checkpoint loading)")


if __name__ == "__main__":
    main()
