"""bf16 vs fp32 disparity agreement of a (briefly) trained network, at 960x540.

Trains a network for --steps Adam steps on synthetic layered scenes (textured fronto-parallel
layers, exact integer-disparity stereo shift with occlusion, Gaussian defocus of sigma
proportional to |d - d_focus|), or loads --model CKPT, then runs `predict` in fp32 and in
bf16 on held-out 960x540 scenes and reports the MAE between the two outputs and each
output's MAE against the ground truth. The issue's target: bf16 within 0.05 px of fp32.

    PYTHONPATH=. .venv/bin/python bench/precision_agreement.py --arch fusion --preset paper

Timings and loss are printed; the CPU may be shared (say so when quoting figures).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Multi-scale random texture (H, W, 3) float32 in [0, 1]."""
    import cv2

    out = np.zeros((height, width, 3), np.float32)
    for cell, weight in ((4, 0.25), (16, 0.35), (64, 0.4)):
        small = rng.random((height // cell + 2, width // cell + 2, 3), dtype=np.float32)
        out += weight * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(out, 0.0, 1.0)


def layered_scene(
    rng: np.random.Generator,
    height: int,
    width: int,
    max_disp: int = 48,
    n_layers: int = 4,
    blur_per_px: float = 0.12,
):
    """Left, right, defocused-left images and left disparity of a random layered scene."""
    import cv2

    disps = np.sort(rng.integers(2, max_disp, n_layers))  # back (small d) to front
    focus = float(rng.uniform(2, max_disp))
    pad = max_disp + 1
    left = np.zeros((height, width, 3), np.float32)
    right = np.zeros_like(left)
    defocus = np.zeros_like(left)
    disparity = np.zeros((height, width), np.float32)
    for i, d in enumerate(disps):
        tex = texture(rng, height, width + pad)
        mask = np.ones((height, width + pad), np.float32)
        if i > 0:  # a random rectangle or ellipse
            mask[:] = 0
            cy, cx = rng.integers(0, height), rng.integers(0, width + pad)
            ry, rx = rng.integers(height // 10, height // 3), rng.integers(width // 10, width // 3)
            cv2.ellipse(mask, (int(cx), int(cy)), (int(rx), int(ry)), 0, 0, 360, 1.0, -1)
        m_left, t_left = mask[:, :width], tex[:, :width]
        m_right, t_right = mask[:, d : d + width], tex[:, d : d + width]  # x_r = x_l - d
        left = left * (1 - m_left[..., None]) + t_left * m_left[..., None]
        right = right * (1 - m_right[..., None]) + t_right * m_right[..., None]
        disparity = np.where(m_left > 0, float(d), disparity)
        sigma = max(blur_per_px * abs(d - focus), 0.3)
        blurred_t = cv2.GaussianBlur(t_left, (0, 0), sigma)
        blurred_m = cv2.GaussianBlur(m_left, (0, 0), sigma)[..., None]
        defocus = defocus * (1 - blurred_m) + blurred_t * blurred_m
    return {"left": left, "right": right, "defocus": defocus}, disparity


def to_batch(samples: list[dict[str, np.ndarray]], names):
    """Stack numpy images into (B, 3, H, W) tensors per name."""
    import torch

    return {
        n: torch.from_numpy(np.stack([s[n] for s in samples])).permute(0, 3, 1, 2) for n in names
    }


def train(model, names, steps: int, batch: int, height: int, width: int, seed: int):
    """Adam (lr 1e-3, L2 0.002 as the paper) with equal-weight L1 on every output."""
    import torch

    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=0.002)
    rng = np.random.default_rng(seed)
    model.train()
    start = time.perf_counter()
    for step in range(steps):
        scenes = [layered_scene(rng, height, width) for _ in range(batch)]
        images = to_batch([s[0] for s in scenes], names)
        target = torch.from_numpy(np.stack([s[1] for s in scenes]))[:, None]
        loss = sum((out - target).abs().mean() for out in model(images))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 25 == 0 or step == steps - 1:
            print(
                f"step {step:4d} loss {loss.item():8.3f} ({time.perf_counter() - start:.0f} s)",
                flush=True,
            )
    return model.eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", default="fusion")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--model", help="use this checkpoint instead of training")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--patch", default="256x128", help="training patch WxH")
    parser.add_argument("--scenes", type=int, default=2, help="960x540 test scenes")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--save", type=Path, help="save the trained model here (.pt)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from hdfd_cli.models import INPUTS, build_model, predict
    from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint

    if args.model:
        model, _ = load_checkpoint(args.model)
    else:
        torch.manual_seed(0)
        model = build_model(args.arch, args.preset)
        width, height = (int(v) for v in args.patch.split("x"))
        train(model, INPUTS[args.arch], args.steps, args.batch, height, width, seed=0)
        if args.save:
            save_checkpoint(args.save, model, args.arch, model.config)
    rng = np.random.default_rng(12345)
    rows = []
    for i in range(args.scenes):
        images_np, gt = layered_scene(rng, 540, 960)
        images = to_batch([images_np], model.input_names)
        gt_t = torch.from_numpy(gt)[None, None]
        t0 = time.perf_counter()
        d32 = predict(model, images, "fp32")
        t1 = time.perf_counter()
        d16 = predict(model, images, "bf16")
        t2 = time.perf_counter()
        rows.append(
            {
                "scene": i,
                "bf16_vs_fp32_mae_px": float((d16 - d32).abs().mean()),
                "bf16_vs_fp32_max_px": float((d16 - d32).abs().max()),
                "fp32_vs_gt_mae_px": float((d32 - gt_t).abs().mean()),
                "bf16_vs_gt_mae_px": float((d16 - gt_t).abs().mean()),
                "fp32_s_incl_prepare": t1 - t0,
                "bf16_s_incl_prepare": t2 - t1,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    mean = float(np.mean([r["bf16_vs_fp32_mae_px"] for r in rows]))
    print(
        f"{getattr(model, 'arch', args.arch)} / {args.preset}: bf16 vs fp32 MAE {mean:.4f} px "
        f"over {len(rows)} scenes at 960x540 (target <= 0.05 px)"
    )
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "mean_bf16_vs_fp32_mae_px": mean}, indent=2))


if __name__ == "__main__":
    main()
