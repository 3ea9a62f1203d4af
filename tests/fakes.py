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


BOX_ROWS, BOX_COLS = (30, 90), (110, 160)
FLAT_ROWS, FLAT_COLS = (40, 80), (30, 70)
FAR_PX, NEAR_PX = 8, 20


def occlusion_scene(h=120, w=200, seed=0, noise=0.004):
    """A rectified pair: a textured plane (disparity ``FAR_PX``) with a flat grey patch, and a
    nearer textured box (``NEAR_PX``) that hides a band of the plane, left of the box, from
    the right camera. Exact integer disparities, independent noise of ``noise`` per view.

    Returns:
        left, right: float32 (H, W, 3) in [0, 1]; disparity_px: float32 (H, W);
        regions: name -> bool (H, W): ``occluded`` (the band the right view cannot see),
        ``flat`` (the untextured patch), ``outside`` (x − d < 0), ``visible`` (the rest).
    """
    rng = np.random.default_rng(seed)

    def texture(width):
        noise_img = rng.random((h, width, 3)).astype(np.float32)
        return cv2.GaussianBlur(noise_img, (0, 0), 1.0)

    plane, box = texture(w + FAR_PX), texture(w + NEAR_PX)
    (y0, y1), (fx0, fx1) = FLAT_ROWS, FLAT_COLS
    plane[y0:y1, fx0:fx1] = 0.5
    ys, xs = np.mgrid[0:h, 0:w]
    in_box = (ys >= BOX_ROWS[0]) & (ys < BOX_ROWS[1])
    left_box = in_box & (xs >= BOX_COLS[0]) & (xs < BOX_COLS[1])
    right_box = in_box & (xs + NEAR_PX >= BOX_COLS[0]) & (xs + NEAR_PX < BOX_COLS[1])
    left = np.where(left_box[..., None], box[:, :w], plane[:, :w])
    right = np.where(right_box[..., None], box[:, NEAR_PX:], plane[:, FAR_PX:])
    disparity = np.where(left_box, NEAR_PX, FAR_PX).astype(np.float32)
    band = in_box & (xs >= BOX_COLS[0] - (NEAR_PX - FAR_PX)) & (xs < BOX_COLS[0])
    outside = xs - disparity < 0
    flat = (ys >= y0) & (ys < y1) & (xs >= fx0) & (xs < fx1)
    regions = {
        "occluded": band,
        "flat": flat,
        "outside": outside,
        "visible": ~(band | flat | outside),
    }
    views = [
        np.clip(v + rng.normal(0, noise, v.shape), 0, 1).astype(np.float32) for v in (left, right)
    ]
    return views[0], views[1], disparity, regions


def write_occlusion_triplet(folder, seed=0, right=True):
    """`occlusion_scene` as an 8-bit triplet folder (defocus: a blurred left view, ground
    truth included); without ``right`` the folder has no right view. Returns its regions."""
    left, right_view, disparity, regions = occlusion_scene(seed=seed)
    io.write_triplet(
        folder,
        io.Triplet(
            left=left,
            right=right_view if right else None,
            defocus=cv2.GaussianBlur(left, (0, 0), 1.5),
            disparity=disparity,
            meta={"seed": seed},
        ),
        bits=8,
    )
    return regions


def smooth_texture(height: int, width: int, seed: int) -> np.ndarray:
    """float32 (H, W, 3) in [0, 1]: three octaves of cubic-upsampled noise (2, 6, 20 px
    cells), texture at every scale for stereo and blur tests."""
    rng = np.random.default_rng(seed)
    out = np.zeros((height, width, 3), np.float32)
    for cell, weight in ((2, 0.3), (6, 0.4), (20, 0.3)):
        small = rng.random((height // cell + 2, width // cell + 2, 3), dtype=np.float32)
        out += weight * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(out, 0.0, 1.0)


def disk_blurred(image: np.ndarray, radius_px: float) -> np.ndarray:
    """``image`` convolved with the project's uniform disk of ``radius_px`` (reflected
    borders), clipped to [0, 1]."""
    from hdfd_cli.models.hybrid import disk_kernel

    kernel = disk_kernel(radius_px).numpy()
    return np.clip(cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT), 0, 1)
