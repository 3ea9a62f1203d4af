"""Training patches from triplet folders: a deterministic patch grid, in-memory cache, flips.

The paper (Sec. 5, "Data Preparation and Augmentation") stacks the images of a sample,
cuts patches of 512×256 with a stride of 64 (sizes multiples of the network stride) and flips
them horizontally and vertically on the fly.

* **Grid.** Each training image contributes every patch whose top-left corner lies on the
  stride grid and that fits inside the image: a 960×540 image gives 8 × 5 = 40 patches of
  512×256. The grid is fixed; only the order (the sampler) and the flips change per epoch.
* **Flips.** A vertical flip (rows reversed) is valid for every architecture: the epipolar
  lines stay horizontal and the left disparity stays the left disparity. A horizontal flip
  is valid for DfD (defocused + all-focus left): blur does not depend on direction. For a
  stereo pair a horizontal flip must also swap the views (mirrored right becomes the new
  left) and then needs the *right* view's disparity as ground truth, which the triplet
  layout does not carry (``disparity.pfm`` is the left one). So **horizontal flips are on
  for ``dfd`` and off for every architecture that sees the right image** (stereo and all
  fusion variants); asking for them there is refused.
* **Determinism.** The flips of a sample are drawn from ``(seed, epoch, index)`` alone, so
  the same seed gives the same batches whatever the number of DataLoader workers, and a
  resumed run sees exactly the patches an uninterrupted one would.
* **Cache.** Every triplet is decoded once when the dataset is built (which also validates
  all of them before training starts). The decoded arrays stay in memory when the whole set
  fits under a byte budget (forked DataLoader workers share them copy-on-write); otherwise
  a triplet is re-read when one of its patches is asked for.

* **Scale and crop augmentation** (``scale_range``, for HybridNet). Each item becomes a
  random crop, anywhere in its image, of ``patch / s`` px resized to the patch by area
  averaging, with ``s`` drawn from ``scale_range`` by ``(seed, epoch, index)``. Resizing an
  image and its disparity by ``s`` scales every blur radius by ``s`` too, so the sample stays
  physically consistent when the disparity and the focus disparity are scaled with it and
  the aperture ``K`` (radius per px of disparity) is kept.
* **Optics.** With ``optics=True`` the store also reads ``(focus_disparity_px, K)`` from each
  triplet's ``meta.json`` (NaN when absent) as ``"optics"`` (2,).

Tensors returned per sample: one ``(3, h, w)`` float32 [0, 1] RGB tensor per image name,
``"disparity"`` ``(1, h, w)`` float32 px (NaN where there is no ground truth) and, when
asked for, ``"optics"`` ``(2,)`` float32 (px, px/px).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from hdfd_cli.errors import InputError
from hdfd_cli.io import check_disparity_within_width, read_triplet
from hdfd_cli.optics import OPTICS_KEY as OPTICS_KEY
from hdfd_cli.optics import optics_from_meta
from hdfd_cli.steps.camera_effects import CameraEffects, apply_camera_effects

logger = logging.getLogger(__name__)

DISPARITY_KEY = "disparity"


@dataclass(frozen=True)
class FlipPolicy:
    """Which random flips are applied (each with probability 1/2)."""

    horizontal: bool
    vertical: bool


def flip_policy(
    image_names: Sequence[str], horizontal: bool | None = None, vertical: bool = True
) -> FlipPolicy:
    """The flips allowed for a network's inputs.

    Args:
        image_names: the network's inputs (``INPUTS[arch]``).
        horizontal: ``None`` = on exactly when safe (no right image among the inputs).
        vertical: vertical flips (always safe).

    Raises:
        InputError: a horizontal flip is asked for with a right image among the inputs.
    """
    has_right = "right" in image_names
    if horizontal and has_right:
        raise InputError(
            "horizontal flips of a stereo pair need the right view's disparity, which "
            "triplets do not carry; they are available for dfd only (vertical flips are on)"
        )
    return FlipPolicy(
        horizontal=not has_right if horizontal is None else horizontal, vertical=vertical
    )


def check_patch_size(patch_hw: tuple[int, int], stride: int, multiple: int) -> None:
    """Refuse patch sizes that are not positive multiples of the network stride.

    Raises:
        InputError: a size is not a positive multiple of ``multiple`` or stride < 1.
    """
    height, width = patch_hw
    if height <= 0 or width <= 0 or height % multiple or width % multiple:
        raise InputError(
            f"patch {width}×{height} must be a positive multiple of the network stride "
            f"{multiple} in both directions"
        )
    if stride < 1:
        raise InputError(f"patch stride must be >= 1 px, got {stride}")


def patch_origins(
    image_hw: tuple[int, int], patch_hw: tuple[int, int], stride: int
) -> list[tuple[int, int]]:
    """Top-left corners ``(y, x)`` of the grid patches that fit inside an image.

    Args:
        image_hw: image (H, W), px.
        patch_hw: patch (h, w), px; must not exceed the image.
        stride: grid step, px, in both directions.

    Returns:
        Row-major list of corners; a 540×960 image with 256×512 patches and stride 64 gives 40.
    """
    ys = range(0, image_hw[0] - patch_hw[0] + 1, stride)
    xs = range(0, image_hw[1] - patch_hw[1] + 1, stride)
    return [(y, x) for y in ys for x in xs]


def _triplet_arrays(
    folder: Path, image_names: Sequence[str], optics: bool = False
) -> dict[str, np.ndarray]:
    """Decode one triplet into CHW float32 arrays (images (3,H,W), disparity (1,H,W)) and,
    with ``optics``, its (2,) optics."""
    triplet = read_triplet(folder, images=tuple(image_names), need_disparity=True)
    arrays = {
        name: np.ascontiguousarray(triplet.image(name).transpose(2, 0, 1), dtype=np.float32)
        for name in image_names
    }
    disparity = triplet.disparity.astype(np.float32, copy=False)
    check_disparity_within_width(folder / "disparity.pfm", disparity)
    disparity = np.where(np.isfinite(disparity), disparity, np.nan).astype(np.float32)
    arrays[DISPARITY_KEY] = disparity[None]
    if optics:
        arrays[OPTICS_KEY] = optics_from_meta(triplet.meta)
    return arrays


class TripletStore:
    """Decoded triplets, kept in memory when they fit under a byte budget.

    Every triplet is read once at construction: missing images, missing ground truth,
    ground truth above the image width, unequal sizes and undecodable files raise here,
    before any training step. ``max_disparity_px`` is the largest ground truth of all.

    Args:
        folders: triplet folders.
        image_names: the images to load (``INPUTS[arch]``); ground truth is always required.
        cache_bytes: keep decoded arrays when the whole set is at most this many bytes.
        optics: also read each triplet's (focus disparity, K) from meta.json.
    """

    def __init__(
        self,
        folders: Sequence[Path],
        image_names: Sequence[str],
        cache_bytes: int,
        optics: bool = False,
    ) -> None:
        if not folders:
            raise InputError("no triplets to train or validate on (empty dataset)")
        self.folders = [Path(f) for f in folders]
        self.image_names = tuple(image_names)
        self.optics = optics
        self.sizes_hw: list[tuple[int, int]] = []
        self.max_disparity_px = 0.0
        self._cache: list[dict[str, np.ndarray]] | None = []
        total = 0
        for folder in self.folders:
            arrays = _triplet_arrays(folder, self.image_names, optics)
            self.sizes_hw.append(arrays[DISPARITY_KEY].shape[1:])
            top = float(np.nanmax(arrays[DISPARITY_KEY], initial=0.0))
            self.max_disparity_px = max(self.max_disparity_px, top)
            total += sum(a.nbytes for a in arrays.values())
            if self._cache is not None:
                self._cache.append(arrays)
                if total > cache_bytes:
                    self._cache = None
        self.cached = self._cache is not None
        if not self.cached:
            logger.warning(
                "%d triplets (%.1f GiB decoded) exceed the cache budget of %.1f GiB;"
                " decoding on demand",
                len(self.folders),
                total / 2**30,
                cache_bytes / 2**30,
            )

    def __len__(self) -> int:
        return len(self.folders)

    def arrays(self, index: int) -> dict[str, np.ndarray]:
        """CHW float32 arrays of triplet ``index`` (images and ``"disparity"``)."""
        if self._cache is not None:
            return self._cache[index]
        return _triplet_arrays(self.folders[index], self.image_names, self.optics)

    def tensors(self, index: int) -> dict[str, torch.Tensor]:
        """Triplet ``index`` as (1, C, H, W) tensors (images and ``"disparity"``)."""
        return {k: torch.from_numpy(a)[None] for k, a in self.arrays(index).items()}


def flips_for(seed: int, epoch: int, index: int) -> tuple[bool, bool]:
    """(horizontal, vertical) coin flips of one sample, from (seed, epoch, index) only."""
    coins = np.random.default_rng((seed, epoch, index)).integers(0, 2, size=2)
    return bool(coins[0]), bool(coins[1])


class PatchDataset(Dataset):
    """Grid patches of a :class:`TripletStore` with deterministic random flips.

    Items are addressed by ``(epoch, index)`` keys (see :class:`EpochSampler`); a plain int
    means epoch 0. Each item is a dict of tensors: image names → (3, h, w) float32 RGB [0, 1],
    ``"disparity"`` → (1, h, w) float32 px, NaN where unknown.

    Args:
        store: decoded triplets.
        patch_hw: patch (h, w), px.
        stride: grid step, px.
        flips: which flips to draw.
        seed: seed of the flips.
        scale_range: (min, max) resize factors of the scale and crop augmentation (None:
            grid patches as they are).
        camera: real-camera effects drawn per patch (`hdfd_cli.steps.camera_effects`; None: the
            rendered triplet as it is).

    Raises:
        InputError: the patch is larger than one of the images.
    """

    def __init__(
        self,
        store: TripletStore,
        patch_hw: tuple[int, int],
        stride: int,
        flips: FlipPolicy,
        seed: int = 0,
        scale_range: tuple[float, float] | None = None,
        camera: CameraEffects | None = None,
    ) -> None:
        self.store, self.patch_hw, self.flips, self.seed = store, tuple(patch_hw), flips, seed
        self.scale_range = scale_range
        self.camera = camera
        rows = []
        for i, size_hw in enumerate(store.sizes_hw):
            if size_hw[0] < patch_hw[0] or size_hw[1] < patch_hw[1]:
                raise InputError(
                    f"{store.folders[i]}: patch {patch_hw[1]}×{patch_hw[0]} is larger than the "
                    f"images ({size_hw[1]}×{size_hw[0]})"
                )
            rows += [(i, y, x) for y, x in patch_origins(size_hw, self.patch_hw, stride)]
        self.index = np.asarray(rows, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        epoch, index = (0, key) if isinstance(key, int | np.integer) else key
        sample = self._patch(int(epoch), int(index))
        if self.camera is None or self.camera.rate <= 0.0:
            return sample
        rng = np.random.default_rng((self.seed, int(epoch), int(index), 2))
        arrays = {name: t.numpy() for name, t in sample.items()}
        changed = apply_camera_effects(arrays, self.camera, rng)
        return {name: torch.from_numpy(np.ascontiguousarray(a)) for name, a in changed.items()}

    def _patch(self, epoch: int, index: int) -> dict[str, torch.Tensor]:
        """The patch of item ``(epoch, index)`` before camera effects."""
        triplet, y, x = (int(v) for v in self.index[index])
        flip_h, flip_v = flips_for(self.seed, epoch, int(index))
        flip_h &= self.flips.horizontal
        flip_v &= self.flips.vertical
        h, w = self.patch_hw
        arrays = self.store.arrays(triplet)
        if self.scale_range is not None:
            return self._scaled_crop(arrays, epoch, int(index), flip_v)
        sample = {}
        for name, array in arrays.items():
            if name == OPTICS_KEY:
                sample[name] = torch.from_numpy(array.copy())
                continue
            patch = array[:, y : y + h, x : x + w]
            if flip_h:
                patch = patch[:, :, ::-1]
            if flip_v:
                patch = patch[:, ::-1, :]
            sample[name] = torch.from_numpy(np.ascontiguousarray(patch))
        return sample

    def _scaled_crop(
        self, arrays: dict[str, np.ndarray], epoch: int, index: int, flip_v: bool
    ) -> dict[str, torch.Tensor]:
        """A random crop of patch/s px resized to the patch (see the module docstring)."""
        h, w = self.patch_hw
        full_h, full_w = arrays[DISPARITY_KEY].shape[1:]
        rng = np.random.default_rng((self.seed, epoch, index, 1))
        low = max(self.scale_range[0], h / full_h, w / full_w)
        scale = float(rng.uniform(low, max(low, self.scale_range[1])))
        src_h, src_w = min(full_h, round(h / scale)), min(full_w, round(w / scale))
        y = int(rng.integers(0, full_h - src_h + 1))
        x = int(rng.integers(0, full_w - src_w + 1))
        scale_x = w / src_w
        sample = {}
        for name, array in arrays.items():
            if name == OPTICS_KEY:
                sample[name] = torch.from_numpy(array * np.float32([scale_x, 1.0]))
                continue
            region = array[:, y : y + src_h, x : x + src_w].transpose(1, 2, 0)
            if name == DISPARITY_KEY:
                region = _resize_disparity(region[..., 0], (h, w)) * np.float32(scale_x)
                region = region[..., None]
            elif (src_h, src_w) != (h, w):
                region = cv2.resize(region, (w, h), interpolation=cv2.INTER_AREA)
            patch = region.reshape(h, w, -1).transpose(2, 0, 1)
            if flip_v:
                patch = patch[:, ::-1, :]
            sample[name] = torch.from_numpy(np.ascontiguousarray(patch, dtype=np.float32))
        return sample


def _resize_disparity(disparity_px: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Area-resize a disparity map (values unchanged); nearest where it has NaN."""
    if disparity_px.shape == tuple(size_hw):
        return disparity_px.copy()
    interp = cv2.INTER_AREA if np.isfinite(disparity_px).all() else cv2.INTER_NEAREST
    return cv2.resize(disparity_px, (size_hw[1], size_hw[0]), interpolation=interp)


class EpochSampler(DistributedSampler):
    """torch's DistributedSampler (per-epoch permutation seeded by seed + epoch, rank shards)
    that yields ``(epoch, index)`` keys and can skip the first samples of an epoch (resume).

    With one replica it yields the same permutation as a ``world_size``-replica run's union,
    so a 2-process run with batch b sees, step by step, the samples of a 1-process run with
    batch 2b.
    """

    def __init__(
        self,
        dataset: Dataset,
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 0,
        shuffle: bool = True,
    ) -> None:
        super().__init__(
            dataset,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=False,
        )
        self.skip = 0

    def set_skip(self, samples: int) -> None:
        """Skip this rank's first ``samples`` samples of the current epoch (mid-epoch resume)."""
        self.skip = int(samples)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for position, index in enumerate(super().__iter__()):
            if position >= self.skip:
                yield (self.epoch, int(index))

    def __len__(self) -> int:
        return max(super().__len__() - self.skip, 0)
