"""Fake triplets for the tests (a helper module, not a test module): two textured planes
with exact integer disparities, and a blurred copy of the left view as the defocused one."""

from __future__ import annotations

import cv2
import numpy as np

from hdfd_cli import io


def _pair(h, w, seed, near=21.0, far=6.0):
    """Two fronto-parallel planes (top rows far, bottom rows near), exact integer shifts."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.random((h, w + 64, 3)).astype(np.float32), (0, 0), 1.0)
    disparity = np.where(np.arange(h)[:, None] < h // 2, far, near) * np.ones((1, w))
    cols = np.arange(w)[None, :]
    left = texture[np.arange(h)[:, None], (64 + cols - disparity).astype(int)]
    return left.astype(np.float32), texture[:, 64 : 64 + w].copy(), disparity.astype(np.float32)


def make_triplet(folder, h=48, w=96, seed=0, gt=True):
    left, right, disparity = _pair(h, w, seed)
    defocus = cv2.GaussianBlur(left, (0, 0), 1.5)
    io.write_triplet(
        folder,
        io.Triplet(
            left=left,
            right=right,
            defocus=defocus,
            disparity=disparity if gt else None,
            meta={"seed": seed},
        ),
        bits=8,
    )
    return folder


def tiny_train_config(**changes):
    """A TrainConfig for the tiny preset on 64×64 patches, two steps, no workers."""
    from hdfd_cli.steps.train import TrainConfig

    base = dict(
        arch="fusion",
        preset="tiny",
        steps=2,
        batch_size=2,
        patch_width=64,
        patch_height=64,
        patch_stride=64,
        workers=0,
        save_every=1,
        log_every=1,
        precision="fp32",
    )
    return TrainConfig(**{**base, **changes})


def write_shifted_dataset(root, meta=None, n_train=2, n_test=1, shift_px=3):
    """A dataset folder (train/, test/) of random 128×64 triplets whose right view is the left
    shifted by ``shift_px`` (disparity ``shift_px`` everywhere); ``meta`` goes to each
    meta.json. Returns ``root``."""
    rng = np.random.default_rng(0)
    for split, count in (("train", n_train), ("test", n_test)):
        for i in range(count):
            image = rng.random((64, 128, 3), dtype=np.float32)
            io.write_triplet(
                root / split / f"s{i}",
                io.Triplet(
                    left=image,
                    right=np.roll(image, -shift_px, axis=1),
                    defocus=image,
                    disparity=np.full((64, 128), float(shift_px), np.float32),
                    meta=dict(meta or {}),
                ),
            )
    return root


def write_random_dataset(root, n_train=2, n_test=1, h=64, w=64):
    """A dataset folder (train/, test/) of random h×w triplets, disparity 2-10 px (no
    structure: for run-folder and lock tests, not for accuracy). Returns ``root``."""
    rng = np.random.default_rng(0)
    for split, count in (("train", n_train), ("test", n_test)):
        for i in range(count):
            io.write_triplet(
                root / split / f"s{i}",
                io.Triplet(
                    left=rng.random((h, w, 3), dtype=np.float32),
                    right=rng.random((h, w, 3), dtype=np.float32),
                    defocus=rng.random((h, w, 3), dtype=np.float32),
                    disparity=rng.uniform(2, 10, (h, w)).astype(np.float32),
                    meta={},
                ),
            )
    return root
