"""Inference speed of every architecture at 960x540 against OpenCV SGBM, same input, same run.

Each (arch, device, precision) runs in a fresh subprocess so that its peak RSS is its own:
build the network (random He init; or --model CKPT), one warm-up `predict`, then the best and
median of --repeats timed calls (padding to the stride, forward, crop, fp32 output included).
hdfd's SGBM baseline (`hdfd_cli.methods.baselines`, 128 disparities, exactly what `hdfd evaluate
--baseline sgbm` runs) works on the same left/right pair with the same thread count, and
each network time is also given as a ratio to it.

    PYTHONPATH=. .venv/bin/python bench/infer_speed.py                 # all archs, paper preset
    PYTHONPATH=. .venv/bin/python bench/infer_speed.py --archs fusion --repeats 5 --json out.json
    PYTHONPATH=. .venv/bin/python bench/infer_speed.py --archs fusion --deconv auto native  # A/B
    PYTHONPATH=. .venv/bin/python bench/infer_speed.py --archs fusion --baseline ../main

--deconv runs each measurement once per transposed-convolution path (`HDFD_DECONV`: auto =
what hdfd uses, native = torch's ConvTranspose2d, phase); --baseline DIR also runs it with the
hdfd_cli package of another checkout (e.g. the commit before a speed change). The variants are
interleaved per arch and precision, and each one's time is printed as a ratio to the first
(the baseline, when given).
Each worker applies what the `hdfd` CLI of its code version sets before importing torch
(`hdfd_cli.runtime`: huge-page tensors). Besides wall time, the CPU time (user + system) of
the timed call is recorded: on a shared machine, with OMP_WAIT_POLICY=PASSIVE (no spinning
threads), it varies far less than wall time.

The machine is printed (CPU model, bf16 flags, threads, load average before and after):
timings on a shared machine are upper bounds; re-run on a quiet one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# workers import the hdfd_cli of the variant they time (--baseline), the others this checkout's
sys.path.insert(0, os.environ.get("HDFD_BENCH_ROOT", str(REPO)))


def make_inputs(height: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Deterministic textured left/right/defocus images (H, W, 3) float32 in [0, 1]."""
    rng = np.random.default_rng(seed)
    import cv2

    base = rng.random((height // 4 + 1, width // 4 + 1, 3), dtype=np.float32)
    base = cv2.resize(base, (width + 64, height), interpolation=cv2.INTER_CUBIC)
    left = np.clip(base[:, 32 : 32 + width], 0, 1)
    right = np.clip(base[:, 32 + 24 : 32 + 24 + width], 0, 1)  # 24 px disparity plane
    right = np.ascontiguousarray(right) if right.shape[1] == width else left
    defocus = cv2.GaussianBlur(left, (0, 0), 2.0)
    return {"left": left, "right": right, "defocus": defocus}


def cpu_description() -> dict[str, object]:
    """CPU model, relevant ISA flags and core count."""
    model, flags = platform.processor(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    wanted = ("avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    return {"cpu": model, "flags": [f for f in wanted if f in flags], "cores": os.cpu_count()}


def _cpu_seconds() -> float:
    """User + system CPU time of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def time_calls(fn, repeats: int) -> tuple[float, float, float]:
    """(best, median) wall seconds and best CPU seconds of `repeats` calls after a warm-up."""
    fn()
    times, cpu_times = [], []
    for _ in range(repeats):
        cpu_start, start = _cpu_seconds(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
        cpu_times.append(_cpu_seconds() - cpu_start)
    return min(times), statistics.median(times), min(cpu_times)


def apply_cli_runtime() -> None:
    """What the `hdfd` CLI of the timed code version sets before importing torch, if any."""
    try:
        from hdfd_cli.runtime import enable_huge_page_tensors
    except ImportError:  # older checkouts (--baseline) have no process-level settings
        return
    enable_huge_page_tensors()


def worker(args: argparse.Namespace) -> dict[str, object]:
    """One measurement in this (fresh) process; returns a JSON-able record."""
    apply_cli_runtime()
    import torch

    torch.set_num_threads(args.threads)
    from hdfd_cli.models import INPUTS, build_model, count_parameters, predict

    arch, device, precision = args.worker
    if args.model:
        from hdfd_cli.methods.model import shipped_model_path
        from hdfd_cli.models.checkpoint import load_checkpoint

        path = args.model if Path(args.model).exists() else shipped_model_path(args.model)
        model, _ = load_checkpoint(path, map_location=device)
        model = model.eval()
        arch = model.arch
    else:
        from hdfd_cli.models.names import ARCH_SPECS

        torch.manual_seed(0)
        preset = args.preset if args.preset in ARCH_SPECS[arch].presets else None
        model = build_model(arch, preset).eval().to(device)
    images_np = make_inputs(args.height, args.width)
    images = {
        k: torch.from_numpy(images_np[k]).permute(2, 0, 1)[None].to(device) for k in INPUTS[arch]
    }
    if "optics" in getattr(model, "optional_inputs", ()):  # HybridNet: optics given, and the
        from hdfd_cli.methods.model import default_search_range_px  # default range (192 px at 960)

        settings = {
            "optics": torch.tensor([[24.0, 0.1]], device=device),
            "search_range_px": default_search_range_px(args.width),
        }
    else:
        settings = {}

    def run():
        out = predict(model, images, precision, **settings)
        if device == "cuda":
            torch.cuda.synchronize()
        return out

    best, median, cpu = time_calls(run, args.repeats)
    record = {
        "arch": arch,
        "device": device,
        "precision": precision,
        "variant": os.environ.get("HDFD_BENCH_VARIANT", "auto"),
        "package": str(Path(sys.modules["hdfd_cli"].__file__).parent),
        "best_s": best,
        "median_s": median,
        "best_cpu_s": cpu,
        "params": count_parameters(model),
        "gmac": _gmac(model, args),
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    if device == "cuda":
        record["peak_cuda_gib"] = torch.cuda.max_memory_allocated() / 2**30
    if args.compare_fp32 and precision == "bf16":
        diff = (run() - predict(model, images, "fp32", **settings).to(device)).abs()
        record["bf16_vs_fp32_mae_px"] = float(diff.mean())
    return record


def _gmac(model, args: argparse.Namespace) -> float | None:
    """Multiply-accumulates of one forward pass (None where the counter has no rule: the
    hybrid's 3D convolutions and volumes)."""
    from hdfd_cli.models import count_macs

    if getattr(model, "arch", "") == "hybrid":
        return None
    return count_macs(model, *padded(args.height, args.width, model.stride)) / 1e9


def padded(height: int, width: int, stride: int) -> tuple[int, int]:
    """Size after padding to a multiple of the network stride."""
    return -(-height // stride) * stride, -(-width // stride) * stride


def time_sgbm(args: argparse.Namespace) -> dict[str, object]:
    """The project's SGBM baseline (128 disparities) on the same pair, same thread count.

    This is `hdfd evaluate --baseline sgbm` exactly: padding and hole filling included.
    """
    import cv2

    from hdfd_cli.methods.baselines import SGBMBaseline

    cv2.setNumThreads(args.threads)
    images = make_inputs(args.height, args.width)
    sgbm = SGBMBaseline(max_disparity_px=127.0)  # -> numDisparities 128
    best, median, cpu = time_calls(lambda: sgbm.predict(images), args.repeats)
    return {
        "arch": "opencv-sgbm-128",
        "device": "cpu",
        "precision": "-",
        "best_s": best,
        "median_s": median,
        "best_cpu_s": cpu,
    }


def variants(args: argparse.Namespace) -> list[tuple[str, Path, str]]:
    """(label, package root, HDFD_DECONV) of every code variant to time; baseline first."""
    own = [(deconv, REPO, deconv) for deconv in args.deconv]
    return ([("base", args.baseline.resolve(), "auto")] if args.baseline else []) + own


def run_worker(
    args: argparse.Namespace, arch: str, device: str, precision: str, variant: tuple
) -> dict:
    """Run one measurement of one code variant in a subprocess and parse its JSON line."""
    label, root, deconv = variant
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        arch,
        device,
        precision,
        "--threads",
        str(args.threads),
        "--repeats",
        str(args.repeats),
        "--height",
        str(args.height),
        "--width",
        str(args.width),
        "--preset",
        args.preset,
    ]
    if args.model:
        cmd += ["--model", args.model]
    if args.compare_fp32:
        cmd.append("--compare-fp32")
    env = {
        **os.environ,
        "PYTHONPATH": str(root),
        "HDFD_DECONV": deconv,
        "HDFD_BENCH_VARIANT": label,
        "HDFD_BENCH_ROOT": str(root),
    }
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        return {
            "arch": arch,
            "device": device,
            "precision": precision,
            "variant": label,
            "error": done.stderr.strip().splitlines()[-1:] or ["failed"],
        }
    return json.loads(done.stdout.strip().splitlines()[-1])


def print_table(records: list[dict], sgbm_s: float) -> None:
    """Human-readable table with the ratio to SGBM."""
    print(
        f"{'arch':<16} {'dev':<4} {'prec':<5} {'code':<6} {'params':>10} {'GMAC':>7} "
        f"{'best s':>7} {'median s':>8} {'cpu s':>7} {'x SGBM':>7} {'peak RSS GiB':>12} "
        f"{'bf16-fp32 MAE px':>16}"
    )
    for r in records:
        head = f"{r['arch']:<16} {r['device']:<4} {r['precision']:<5} {r['variant']:<6}"
        if "error" in r:
            print(f"{head} ERROR {r['error']}")
            continue
        mae = r.get("bf16_vs_fp32_mae_px")
        print(
            f"{head} {r.get('params', 0):>10,} {r.get('gmac') or math.nan:>7.1f} "
            f"{r['best_s']:>7.3f} "
            f"{r['median_s']:>8.3f} {r['best_cpu_s']:>7.2f} {r['best_s'] / sgbm_s:>7.1f} "
            f"{r.get('peak_rss_gib', 0):>12.2f} {'' if mae is None else f'{mae:.4f}':>16}"
        )


def print_ratios(records: list[dict], labels: list[str]) -> None:
    """Each variant's best wall and CPU time over the first variant's, same arch/precision."""
    if len(labels) < 2:
        return
    first = {
        (r["arch"], r["device"], r["precision"]): r
        for r in records
        if r["variant"] == labels[0] and "error" not in r
    }
    print(f"time ratios to {labels[0]} (same run; < 1 = faster):")
    for r in records:
        base = first.get((r["arch"], r["device"], r["precision"]))
        if r["variant"] == labels[0] or base is None or "error" in r:
            continue
        wall, cpu = r["best_s"] / base["best_s"], r["best_cpu_s"] / base["best_cpu_s"]
        print(
            f"  {r['arch']:<16} {r['device']:<4} {r['precision']:<5} {r['variant']:<6} "
            f"wall {wall:.2f}  cpu {cpu:.2f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--archs", nargs="+", default=None, help="default: all")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--height", type=int, default=540)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--model", help="checkpoint whose weights to time (one arch)")
    parser.add_argument(
        "--compare-fp32",
        action="store_true",
        help="also report the bf16 vs fp32 output MAE (meaningful when trained)",
    )
    parser.add_argument(
        "--deconv",
        nargs="+",
        default=["auto"],
        choices=["auto", "native", "phase"],
        help="transposed-conv paths to time, interleaved (native = before the phase path)",
    )
    parser.add_argument(
        "--baseline",
        type=Path,
        help="also time the hdfd_cli of this checkout (e.g. the main branch), interleaved",
    )
    parser.add_argument("--no-cuda", action="store_true")
    parser.add_argument("--json", type=Path, help="also write the records here")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return
    import torch

    from hdfd_cli.models import ARCHS

    archs = args.archs or list(ARCHS)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() and not args.no_cuda else [])
    machine = {
        **cpu_description(),
        "torch": torch.__version__,
        "threads": args.threads,
        "size": f"{args.width}x{args.height}",
        "preset": args.preset,
        "load_before": os.getloadavg(),
    }
    if "cuda" in devices:
        machine["gpu"] = torch.cuda.get_device_name(0)
    print("machine:", json.dumps(machine))
    sgbm = time_sgbm(args)
    records = [
        run_worker(args, arch, dev, prec, variant)
        for dev in devices
        for arch in archs
        for prec in args.precisions
        for variant in variants(args)
    ]
    machine["load_after"] = os.getloadavg()
    print(
        f"hdfd SGBM baseline (128 disparities, block 5, hole fill): best {sgbm['best_s']:.3f} s, "
        f"median {sgbm['median_s']:.3f} s"
    )
    print_table(records, sgbm["best_s"])
    print_ratios(records, [label for label, _, _ in variants(args)])
    print("load average after:", machine["load_after"])
    if args.json:
        args.json.write_text(
            json.dumps({"machine": machine, "sgbm": sgbm, "records": records}, indent=2)
        )


if __name__ == "__main__":
    main()
