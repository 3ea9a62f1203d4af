"""Photographic textures for the procedural scenes: crops of real photographs.

Procedural noise, stripes and checkers do not look like the world, and a network trained on
them alone learns the generator (issue 20). These crops come from the sample photographs
that scikit-image ships inside its package (no download), each released without copyright
restrictions: CC0 (``brick``, ``grass``, ``gravel``: CC0Textures; ``camera``, ``chelsea``,
``coffee``, ``microaneurysms``, ``retina``, ``cell``: CC0 by their photographers) or into the
public domain (``astronaut``, ``hubble_deep_field``: NASA; ``rocket``: SpaceX; ``text``,
``coins``: no known restrictions). The Middlebury *Motorcycle* pair that scikit-image also
ships is the project's validation set and is never used here.

scikit-image is needed only for this texture source (``pip install scikit-image``, in the
``dev`` extra); without it the ``world`` preset says so and stops.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from hdfd_cli.errors import InputError

PHOTOS = (
    "astronaut",
    "brick",
    "camera",
    "chelsea",
    "coffee",
    "coins",
    "grass",
    "gravel",
    "hubble_deep_field",
    "retina",
    "rocket",
    "text",
    "cell",
    "microaneurysms",
)
"""scikit-image sample photographs usable as textures (licences in the module docstring)."""
NEVER = frozenset({"stereo_motorcycle"})
"""Held out: the validation set."""


@functools.cache
def _photo(name: str) -> np.ndarray:
    """One sample photograph as float32 (H, W, 3) sRGB in [0, 1] (grey ones repeated)."""
    if name in NEVER or name not in PHOTOS:
        raise InputError(f"photo textures: {name!r} is not one of the usable photographs")
    try:
        from skimage import data
    except ImportError:
        raise InputError(
            "photographic textures need scikit-image (pip install scikit-image): "
            "its package ships the sample photographs the world preset crops"
        ) from None
    image = np.asarray(getattr(data, name)(), dtype=np.float32)
    if image.max() > 1.0:
        image = image / 255.0
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3], dtype=np.float32)


def photo_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random crop of a random photograph, ``(height, width, 3)`` float32 sRGB in [0, 1].

    The crop is scaled (0.35–1.6×, tiled by mirroring when the photograph is too small),
    rotated in 90° steps, maybe flipped, and its contrast and colour jittered; one in four
    has its contrast cut to 15–40 % (weak texture, as on walls and skies).
    """
    photo = _photo(str(rng.choice(PHOTOS)))
    photo = np.rot90(photo, int(rng.integers(4)))
    if rng.uniform() < 0.5:
        photo = photo[:, ::-1]
    scale = float(np.exp(rng.uniform(np.log(0.35), np.log(1.6))))
    need_h, need_w = int(np.ceil(height / scale)) + 2, int(np.ceil(width / scale)) + 2
    reps = (-(-need_h // photo.shape[0]), -(-need_w // photo.shape[1]))
    if reps != (1, 1):
        photo = _mirror_tile(photo, reps)
    y0 = int(rng.integers(0, photo.shape[0] - need_h + 1))
    x0 = int(rng.integers(0, photo.shape[1] - need_w + 1))
    crop = np.ascontiguousarray(photo[y0 : y0 + need_h, x0 : x0 + need_w])
    out = cv2.resize(
        crop, (width, height), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
    )
    return _jitter(rng, out)


def _mirror_tile(photo: np.ndarray, reps: tuple[int, int]) -> np.ndarray:
    rows = [photo if i % 2 == 0 else photo[::-1] for i in range(reps[0])]
    column = np.concatenate(rows, axis=0)
    tiles = [column if j % 2 == 0 else column[:, ::-1] for j in range(reps[1])]
    return np.concatenate(tiles, axis=1)


def _jitter(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    mean = image.mean(axis=(0, 1), keepdims=True)
    contrast = rng.uniform(0.15, 0.4) if rng.uniform() < 0.25 else rng.uniform(0.7, 1.2)
    gain = rng.uniform(0.8, 1.2, size=3).astype(np.float32)
    level = rng.uniform(-0.1, 0.1)
    out = (mean + contrast * (image - mean)) * gain + level
    return np.clip(out, 0.0, 1.0).astype(np.float32)
