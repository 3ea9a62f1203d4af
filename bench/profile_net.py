"""Where a network's time goes: torch.profiler table of one inference forward or train step.

    PYTHONPATH=. .venv/bin/python bench/profile_net.py --precision bf16            # predict
    PYTHONPATH=. .venv/bin/python bench/profile_net.py --mode train --preset small
    HDFD_DECONV=native PYTHONPATH=. .venv/bin/python bench/profile_net.py          # A/B

infer: the prepared inference copy `predict` uses (BN folded, channels_last, bf16 casts) on
random images at --size (padded to the stride). train: forward under autocast (bf16) with
channels_last, the multi-output MAE loss, backward and a fused-Adam step, as `hdfd train`
does it. One warm-up call, then one profiled call; ops sorted by self CPU time, and the time
per op group (convolutions, their backward, element-wise, copies/layout, the rest).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GROUPS = {
    "conv forward": ("convolution", "conv2d"),
    "conv backward": ("convolution_backward",),
    "copies / layout": ("copy_", "cat", "_to_copy", "contiguous", "clone"),
    "norm / act": ("batch_norm", "prelu", "relu", "threshold", "clamp"),
}


def _group(name: str) -> str:
    for group, keys in (("conv backward", GROUPS["conv backward"]), *GROUPS.items()):
        if any(k in name for k in keys):
            return group
    return "other"


def _workload(args: argparse.Namespace):
    """A zero-argument callable running one forward (infer) or one training step (train)."""
    import torch

    from hdfd_cli.models import INPUTS, build_model
    from hdfd_cli.models.inference import pad_to_multiple, prepare_inference_model
    from hdfd_cli.steps.train import multi_output_loss

    torch.manual_seed(0)
    model = build_model(args.arch, args.preset)
    width, height = (int(v) for v in args.size.split("x"))
    images = {
        n: pad_to_multiple(torch.rand(1, 3, height, width), model.stride) for n in INPUTS[args.arch]
    }
    if args.mode == "infer":
        net = prepare_inference_model(model.eval(), args.precision)
        dtype = torch.bfloat16 if net.precision == "bf16" else torch.float32
        batch = {k: v.to(dtype=dtype, memory_format=torch.channels_last) for k, v in images.items()}
        return lambda: torch.inference_mode()(net)(batch)
    if args.precision == "bf16":
        model = model.to(memory_format=torch.channels_last)
        images = {k: v.contiguous(memory_format=torch.channels_last) for k, v in images.items()}
    model = model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=0.002, fused=True)
    target = torch.rand(1, 1, *next(iter(images.values())).shape[-2:]) * 30

    def step():
        autocast = (
            torch.autocast("cpu", dtype=torch.bfloat16)
            if args.precision == "bf16"
            else contextlib.nullcontext()
        )
        with autocast:
            outputs = model(images)
        loss, _ = multi_output_loss(outputs, target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", default="fusion")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    parser.add_argument("--mode", default="infer", choices=["infer", "train"])
    parser.add_argument("--size", default=None, help="WxH (default 960x540 infer, 512x256 train)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--rows", type=int, default=25)
    args = parser.parse_args()
    args.size = args.size or ("960x540" if args.mode == "infer" else "512x256")
    import torch
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(args.threads)
    run = _workload(args)
    run()
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        run()
    wall = time.perf_counter() - start
    print(
        f"{args.arch}/{args.preset} {args.mode} {args.precision} {args.size}, "
        f"{args.threads} threads, HDFD_DECONV={os.environ.get('HDFD_DECONV', 'auto')}, "
        f"load {os.getloadavg()}: {wall:.2f} s profiled"
    )
    events = prof.key_averages(group_by_input_shape=True)
    print(
        events.table(
            sort_by="self_cpu_time_total",
            row_limit=args.rows,
            max_name_column_width=36,
            max_shapes_column_width=60,
        )
    )
    totals: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        totals[_group(event.key)] += event.self_cpu_time_total / 1e6
    total = sum(totals.values()) or 1.0
    for group, seconds in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"  {group:16s} {seconds:7.3f} s  {100 * seconds / total:5.1f} %")


if __name__ == "__main__":
    main()
