"""`hdfd infer` throughput against the model's bare forward time, measured in the same run.

Generates N triplets (default 100 of 960×540, 8-bit PNG, random textures), saves a freshly
initialised checkpoint (default: fusion, preset `small`), then measures

1. bare forward: `predict` on pre-decoded, in-memory inputs (no file I/O), one call per
   batch — what `bench/infer_speed.py` times (its best/median of single calls are printed
   too);
2. `infer()` (the library call behind `hdfd infer`): decode, forward, encode and write every
   output (PFM, 16-bit PNG, preview, sidecar) for the same N triplets.

1 and 2 alternate in `--rounds` chunks (order flipped every round), so drifting load from
other processes hits both alike. Each infer() chunk fills and drains its own pipeline (about
one triplet's decode and one's encode), which counts against it: more rounds follow the load
better but charge infer() more of that. Optionally (`--cli`) the `hdfd infer`
command runs once on all N triplets as a subprocess (adds interpreter start-up, torch import
and checkpoint loading). Prints s/img of both, CPU s/img, the ratio infer/bare (target:
≤ 1.10) and the median of the per-round ratios (less sensitive to load bursts).

    PYTHONPATH=. .venv/bin/python bench/infer_throughput.py [--n 100] [--arch fusion]
        [--preset small] [--batch-size 1] [--device auto] [--precision auto] [--rounds 4]
        [--threads 0] [--cli]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from hdfd_cli import io
from hdfd_cli.methods import model as methods
from hdfd_cli.models import build_model
from hdfd_cli.models.checkpoint import save_checkpoint
from hdfd_cli.steps import infer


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
            io.write_triplet(
                folder,
                io.Triplet(left=left, right=right, defocus=defocus, meta={"bench": i}),
                bits=8,
            )
        else:
            shutil.copytree(folders[i % distinct], folder)
        folders.append(folder)
    return folders


def bare_forward_calls(
    method: methods.ModelMethod, decoded: list[dict], n: int, batch: int
) -> list[float]:
    """Seconds of each forward call over `n` images from pre-decoded, in-memory inputs."""
    calls = []
    for start in range(0, n, batch):
        items = [decoded[(start + k) % len(decoded)] for k in range(min(batch, n - start))]
        t0 = time.perf_counter()
        method.predict_batch(items)
        calls.append(time.perf_counter() - t0)
    return calls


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


@dataclass
class Timings:
    """Wall and CPU seconds of the interleaved rounds (one entry per round)."""

    bare_s: list[float] = field(default_factory=list)
    infer_s: list[float] = field(default_factory=list)
    bare_cpu_s: float = 0.0
    infer_cpu_s: float = 0.0
    bare_calls_s: list[float] = field(default_factory=list)
    images_per_round: list[int] = field(default_factory=list)


def interleaved(method, folders: list[Path], out: Path, config, rounds: int) -> Timings:
    """Alternate bare-forward and infer() chunks (order flipped each round)."""
    decoded = [infer.load_triplet(f, method.inputs).images for f in folders[:4]]
    method.predict_batch(decoded[: config.batch_size])  # warm-up at the real size
    timings = Timings()
    chunk = -(-len(folders) // rounds)
    for index, start in enumerate(range(0, len(folders), chunk)):
        part = folders[start : start + chunk]
        steps = (_bare_step, _infer_step) if index % 2 == 0 else (_infer_step, _bare_step)
        for step in steps:
            step(method, decoded, part, out, config, timings)
        timings.images_per_round.append(len(part))
    return timings


def _bare_step(method, decoded, part, out, config, timings: Timings) -> None:
    c0, t0 = time.process_time(), time.perf_counter()
    timings.bare_calls_s += bare_forward_calls(method, decoded, len(part), config.batch_size)
    timings.bare_s.append(time.perf_counter() - t0)
    timings.bare_cpu_s += time.process_time() - c0


def _infer_step(method, decoded, part, out, config, timings: Timings) -> None:
    c0, t0 = time.process_time(), time.perf_counter()
    written = infer.infer(part, method, out, config, progress=True)
    timings.infer_s.append(time.perf_counter() - t0)
    timings.infer_cpu_s += time.process_time() - c0
    assert len(written) == len(infer.OUTPUT_FILES) * len(part)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100, help="triplets (the issue's case: 100)")
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=540)
    parser.add_argument("--arch", default="fusion")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--rounds", type=int, default=4, help="alternations of bare forward and infer() chunks"
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument(
        "--cli", action="store_true", help="also time the hdfd infer command on all N triplets"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rounds = max(1, min(args.rounds, args.n))
    load_before = os.getloadavg()

    with tempfile.TemporaryDirectory(prefix="hdfd-bench-") as tmp:
        root = Path(tmp)
        folders = make_triplets(root / "in", args.n, args.height, args.width)
        ckpt = root / "model.pt"
        model = build_model(args.arch, preset=args.preset)
        save_checkpoint(ckpt, model, args.arch, model.config)
        method = methods.resolve_model(str(ckpt), device=args.device, precision=args.precision)
        config = infer.InferConfig(batch_size=args.batch_size, workers=args.workers)
        timings = interleaved(method, folders, root / "out", config, rounds)
        io_cpu = io_cpu_seconds(method, folders, root / "io")
        cli_s = _time_cli(ckpt, root, args) if args.cli else None

    _report(args, method, timings, io_cpu, cli_s, load_before)


def _time_cli(ckpt: Path, root: Path, args) -> float:
    cmd = [
        sys.executable,
        "-m",
        "hdfd_cli",
        "-q",
        "infer",
        str(root / "in"),
        "--model",
        str(ckpt),
        "--out",
        str(root / "out-cli"),
        "--batch-size",
        str(args.batch_size),
        "--device",
        args.device,
        "--precision",
        args.precision,
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _report(args, method, t: Timings, io_cpu: float, cli_s: float | None, load_before) -> None:
    n = args.n
    bare, pipe = sum(t.bare_s), sum(t.infer_s)
    device = (
        torch.cuda.get_device_name(method.device)
        if method.device.type == "cuda"
        else f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch threads {torch.get_num_threads()}"
    )
    print(
        f"machine: {device}; torch {torch.__version__}; load average before "
        f"{load_before[0]:.1f}, after {os.getloadavg()[0]:.1f} (other processes share "
        f"the CPU when > cores)"
    )
    print(
        f"model: {args.arch}/{args.preset}, precision {method.precision_used}, "
        f"batch {args.batch_size}, {n} triplets of {args.width}x{args.height}, "
        f"{len(t.bare_s)} interleaved rounds"
    )
    per_call = args.batch_size
    print(
        f"bare forward (bench/infer_speed.py's measure: predict on in-memory images)   "
        f"{bare / n:7.3f} s/img   CPU {t.bare_cpu_s / n:7.3f} s/img   "
        f"single call best {min(t.bare_calls_s) / per_call:.3f}, "
        f"median {statistics.median(t.bare_calls_s) / per_call:.3f} s/img"
    )
    print(
        f"hdfd infer pipeline (infer(): decode, forward, encode, write all 4 outputs) "
        f"{pipe / n:7.3f} s/img   CPU {t.infer_cpu_s / n:7.3f} s/img"
    )
    ratios = [p / b for p, b in zip(t.infer_s, t.bare_s)]
    print(
        f"ratio infer/bare {pipe / bare:.3f} (target <= 1.10); median of per-round ratios "
        f"{statistics.median(ratios):.3f}"
    )
    print(
        f"CPU of the pipeline beyond the forward {(t.infer_cpu_s - t.bare_cpu_s) / n:.3f} "
        f"s/img; decode + encode measured alone {io_cpu:.3f} s/img"
    )
    if cli_s is not None:
        print(
            f"hdfd infer command, one call on all {n} triplets: {cli_s / n:.3f} s/img, "
            f"ratio {cli_s / bare:.3f} (includes start-up and checkpoint loading)"
        )


if __name__ == "__main__":
    main()
