"""Patch grid, flips, cache and sampler of hdfd_cli.steps.patches, on triplets in the real
layout."""

from __future__ import annotations

import ast
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from hdfd_cli.errors import InputError
from hdfd_cli.io import Triplet, write_triplet
from hdfd_cli.steps.patches import (
    EpochSampler,
    FlipPolicy,
    PatchDataset,
    TripletStore,
    check_patch_size,
    flip_policy,
    flips_for,
    patch_origins,
)

H, W = 96, 160


def _coded_image(channel_offset: int, height: int = H, width: int = W) -> np.ndarray:
    """An image whose pixels encode (y, x), exactly representable in 16 bits."""
    y, x = np.mgrid[0:height, 0:width]
    code = (y * width + x + channel_offset * 7).astype(np.float64)
    rgb = np.stack([code, code + 1, code + 2], axis=2) / 65535.0
    return rgb.astype(np.float32)


def _write(folder, seed=0, with_right=True, with_disparity=True, height=H, width=W):
    rng = np.random.default_rng(seed)
    disparity = rng.uniform(1, 20, (height, width)).astype(np.float32)
    disparity[0, 0] = np.nan
    triplet = Triplet(
        left=_coded_image(0, height, width),
        right=_coded_image(1, height, width) if with_right else None,
        defocus=_coded_image(2, height, width),
        disparity=disparity if with_disparity else None,
        meta={"seed": seed},
    )
    return write_triplet(folder, triplet)


@pytest.fixture
def triplets(tmp_path):
    return [_write(tmp_path / f"t{i}", seed=i) for i in range(2)]


def test_patch_grid_matches_paper_count():
    origins = patch_origins((540, 960), (256, 512), 64)
    assert len(origins) == 40
    assert origins[0] == (0, 0) and origins[-1] == (256, 448)
    assert patch_origins((256, 512), (256, 512), 64) == [(0, 0)]


def test_patch_size_must_be_multiple_of_network_stride():
    check_patch_size((256, 512), 64, 64)
    with pytest.raises(InputError, match="multiple of the network stride 64"):
        check_patch_size((250, 512), 64, 64)
    with pytest.raises(InputError, match="stride"):
        check_patch_size((64, 64), 0, 64)


def test_patches_are_crops_of_the_decoded_images(triplets):
    store = TripletStore(triplets, ("defocus", "left", "right"), cache_bytes=2**30)
    assert store.cached
    data = PatchDataset(store, (64, 64), 32, FlipPolicy(False, False))
    # 96×160 image, 64×64 patch, stride 32: 2 rows × 4 columns per triplet.
    assert len(data) == 2 * 2 * 4
    triplet, y, x = data.index[5]
    sample = data[5]
    assert set(sample) == {"defocus", "left", "right", "disparity"}
    assert sample["left"].shape == (3, 64, 64) and sample["disparity"].shape == (1, 64, 64)
    expected = _coded_image(0)[y : y + 64, x : x + 64].transpose(2, 0, 1)
    np.testing.assert_allclose(sample["left"].numpy(), expected, atol=1e-7)
    expected_right = _coded_image(1)[y : y + 64, x : x + 64].transpose(2, 0, 1)
    np.testing.assert_allclose(sample["right"].numpy(), expected_right, atol=1e-7)


def test_flip_policy_per_architecture():
    assert flip_policy(("defocus", "left")) == FlipPolicy(True, True)
    assert flip_policy(("left", "right")) == FlipPolicy(False, True)
    assert flip_policy(("defocus", "left", "right"), vertical=False) == FlipPolicy(False, False)
    with pytest.raises(InputError, match="right view's disparity"):
        flip_policy(("left", "right"), horizontal=True)


def _find_key(seed, want):
    for epoch in range(50):
        for index in range(8):
            if flips_for(seed, epoch, index) == want:
                return epoch, index
    raise AssertionError(f"no key with flips {want}")


def test_flips_mirror_images_and_disparity_together(triplets):
    store = TripletStore(triplets, ("defocus", "left"), cache_bytes=2**30)
    plain = PatchDataset(store, (64, 64), 32, FlipPolicy(False, False), seed=3)
    flipping = PatchDataset(store, (64, 64), 32, flip_policy(("defocus", "left")), seed=3)
    key = _find_key(3, (True, True))
    base, flipped = plain[key[1]], flipping[key]
    for name in ("defocus", "left", "disparity"):
        np.testing.assert_array_equal(flipped[name].numpy(), base[name].numpy()[:, ::-1, ::-1])
    key = _find_key(3, (False, True))
    np.testing.assert_array_equal(
        flipping[key]["left"].numpy(), plain[key[1]]["left"].numpy()[:, ::-1, :]
    )


def test_stereo_never_flips_horizontally(triplets):
    store = TripletStore(triplets, ("left", "right"), cache_bytes=2**30)
    plain = PatchDataset(store, (64, 64), 32, FlipPolicy(False, False), seed=1)
    stereo = PatchDataset(store, (64, 64), 32, flip_policy(("left", "right")), seed=1)
    key = _find_key(1, (True, False))
    np.testing.assert_array_equal(stereo[key]["right"].numpy(), plain[key[1]]["right"].numpy())
    key = _find_key(1, (True, True))
    np.testing.assert_array_equal(
        stereo[key]["right"].numpy(), plain[key[1]]["right"].numpy()[:, ::-1, :]
    )


def test_flips_depend_on_seed_epoch_index_only():
    """The same flips in another process whose global RNGs and hash seed differ (what a
    DataLoader worker or a resumed run is): nothing but (seed, epoch, index) decides."""
    table = [flips_for(5, e, i) for e in range(4) for i in range(8)]
    code = (
        "import random, numpy, torch\n"
        "random.seed(11); numpy.random.seed(12); torch.manual_seed(13)\n"
        "from hdfd_cli.steps.patches import flips_for\n"
        "print(repr([flips_for(5, e, i) for e in range(4) for i in range(8)]))\n"
    )
    env = {**os.environ, "PYTHONHASHSEED": "7"}
    child = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert ast.literal_eval(child.stdout.strip()) == table
    assert set(table) == {(False, False), (False, True), (True, False), (True, True)}
    assert [flips_for(6, e, i) for e in range(4) for i in range(8)] != table  # the seed counts


def _batches(data, workers, seed=0, epoch=1):
    sampler = EpochSampler(data, seed=seed)
    sampler.set_epoch(epoch)
    loader = DataLoader(data, batch_size=3, sampler=sampler, num_workers=workers, drop_last=True)
    return [b["left"] for b in loader]


def test_same_batches_whatever_the_worker_count(triplets):
    store = TripletStore(triplets, ("defocus", "left"), cache_bytes=2**30)
    data = PatchDataset(store, (64, 64), 32, flip_policy(("defocus", "left")), seed=4)
    serial, parallel = _batches(data, 0), _batches(data, 2)
    assert len(serial) == len(data) // 3
    for a, b in zip(serial, parallel, strict=True):
        assert torch.equal(a, b)
    other_epoch = _batches(data, 0, epoch=2)
    assert not all(torch.equal(a, b) for a, b in zip(serial, other_epoch))


def test_uncached_store_gives_the_same_patches(triplets):
    cached = TripletStore(triplets, ("left", "right"), cache_bytes=2**30)
    uncached = TripletStore(triplets, ("left", "right"), cache_bytes=0)
    assert cached.cached and not uncached.cached
    flips = flip_policy(("left", "right"))
    a, b = PatchDataset(cached, (64, 64), 32, flips), PatchDataset(uncached, (64, 64), 32, flips)
    for key in [(0, 0), (1, 7), (3, 15)]:
        assert torch.equal(a[key]["right"], b[key]["right"])
        assert torch.allclose(a[key]["disparity"], b[key]["disparity"], equal_nan=True)


def test_sampler_shards_match_a_doubled_batch(triplets):
    store = TripletStore(triplets, ("defocus", "left"), cache_bytes=2**30)
    data = PatchDataset(store, (64, 64), 32, FlipPolicy(True, True))
    single = EpochSampler(data, seed=7)
    ranks = [EpochSampler(data, num_replicas=2, rank=r, seed=7) for r in (0, 1)]
    for s in (single, *ranks):
        s.set_epoch(3)
    batch = 2
    single_keys, rank_keys = list(single), [list(r) for r in ranks]
    for step in range(len(data) // (2 * batch)):
        union = (
            rank_keys[0][step * batch : (step + 1) * batch]
            + rank_keys[1][step * batch : (step + 1) * batch]
        )
        assert sorted(union) == sorted(single_keys[step * 2 * batch : (step + 1) * 2 * batch])
    single.set_skip(5)
    assert list(single) == single_keys[5:] and len(single) == len(data) - 5


def test_errors_before_training(tmp_path, triplets):
    with pytest.raises(InputError, match="empty dataset"):
        TripletStore([], ("left", "right"), cache_bytes=0)
    no_gt = _write(tmp_path / "nogt", with_disparity=False)
    with pytest.raises(InputError, match="missing ground truth"):
        TripletStore([triplets[0], no_gt], ("left", "right"), cache_bytes=2**30)
    no_right = _write(tmp_path / "noright", with_right=False)
    with pytest.raises(InputError, match="missing right image"):
        TripletStore([no_right], ("defocus", "left", "right"), cache_bytes=2**30)
    TripletStore([no_right], ("defocus", "left"), cache_bytes=2**30)  # dfd does not need it
    store = TripletStore(triplets, ("left", "right"), cache_bytes=2**30)
    with pytest.raises(InputError, match=r"patch 192×64 is larger than the images \(160×96\)"):
        PatchDataset(store, (64, 192), 64, FlipPolicy(False, True))
