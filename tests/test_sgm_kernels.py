"""The compiled volume passes (`hdfd_cli.methods.sgm_kernels`) against plain references.

The SGM recursion itself is checked pixel by pixel in test_classical; here: the census,
the range and prior passes, the selection (winner, sub-pixel, uniqueness, the right view's
winners, with ties) and that the thread count does not change a bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from hdfd_cli.methods import sgm_kernels


def _census_reference(image: np.ndarray, window_px: int) -> np.ndarray:
    half = window_px // 2
    h, w = image.shape
    out = np.zeros((h, w), np.uint64)
    for y in range(h):
        for x in range(w):
            bits = 0
            for dy in range(-half, half + 1):
                for dx in range(-half, half + 1):
                    if dy == dx == 0:
                        continue
                    yy, xx = min(max(y + dy, 0), h - 1), min(max(x + dx, 0), w - 1)
                    bits = (bits << 1) | int(image[yy, xx] < image[y, x])
            out[y, x] = bits
    return out


@pytest.mark.parametrize("window_px", [3, 5, 7])
def test_census_bits_and_hamming_cost_match_a_pixel_loop(window_px):
    rng = np.random.default_rng(1)
    left = rng.integers(0, 6, (7, 12)).astype(np.float32)  # ties: equal is not darker
    right = rng.integers(0, 6, (7, 12)).astype(np.float32)
    bits_l = sgm_kernels.census_bits(left, window_px)
    bits_r = sgm_kernels.census_bits(right, window_px)
    np.testing.assert_array_equal(bits_l, _census_reference(left, window_px))
    count = window_px * window_px - 1
    cost = sgm_kernels.census_hamming(bits_l, bits_r, 5, count)
    for y, x, d in np.ndindex(cost.shape):
        source = bits_r[y, max(x - d, 0)]
        expected = np.float32(bin(int(bits_l[y, x] ^ source)).count("1")) * np.float32(1 / count)
        assert cost[y, x, d] == expected


def test_value_range_and_truncated_prior():
    rng = np.random.default_rng(2)
    volume = rng.random((5, 6, 9), dtype=np.float32)
    np.testing.assert_array_equal(sgm_kernels.value_range(volume), np.ptp(volume, axis=-1))
    centre = rng.uniform(0, 8, (5, 6)).astype(np.float32)
    scale = rng.random((5, 6), dtype=np.float32)
    gap = np.minimum(np.abs(np.arange(9, dtype=np.float32) - centre[..., None]), np.float32(3))
    expected = volume + scale[..., None] * gap
    sgm_kernels.add_truncated_prior(volume, centre, scale, 3.0)
    np.testing.assert_array_equal(volume, expected)
    with pytest.raises(ValueError, match="C-contiguous float32"):
        sgm_kernels.add_truncated_prior(volume[:, ::2], centre[:, ::2], scale[:, ::2], 3.0)


def _select_reference(volume: np.ndarray, margin: float):
    h, w, num = volume.shape
    disparity = np.zeros((h, w), np.float32)
    winner = np.zeros((h, w), np.int64)
    unique = np.zeros((h, w), bool)
    right = np.zeros((h, w), np.int64)
    for y, x in np.ndindex(h, w):
        cell = volume[y, x]
        best = int(np.argmin(cell))  # the first of a tie
        offset = 0.0
        if 0 < best < num - 1:
            cm, c0, cp = (float(v) for v in cell[best - 1 : best + 2])
            denom = cm - 2 * c0 + cp
            if denom > 1e-9:
                offset = float(np.clip((cm - cp) / (2 * denom), -0.5, 0.5))
        winner[y, x], disparity[y, x] = best, best + offset
        others = [cell[d] for d in range(num) if abs(d - best) > 1]
        unique[y, x] = not others or min(others) >= cell[best] * (1 + margin)
        right[y, x] = int(np.argmin([volume[y, x + d, d] for d in range(num) if x + d < w]))
    return disparity, winner, unique, right


def test_select_matches_a_pixel_loop_with_ties():
    rng = np.random.default_rng(3)
    volume = rng.integers(0, 5, (9, 13, 7)).astype(np.float32)  # many ties
    volume[0, 0] = 1.0  # every hypothesis equal: winner 0, not unique
    volume[1] += rng.random((13, 7), dtype=np.float32)  # smooth rows: sub-pixel offsets
    disparity, winner, unique, right = sgm_kernels.select(volume, 0.02)
    expected = _select_reference(volume, 0.02)
    np.testing.assert_allclose(disparity, expected[0], atol=1e-6)
    for got, want in zip((winner, unique, right), expected[1:]):
        np.testing.assert_array_equal(got, want)
    assert winner[0, 0] == 0 and not unique[0, 0]


def test_kernels_give_the_same_bits_on_one_thread_and_on_all():
    import numba

    from hdfd_cli.methods.classical import ClassicalConfig, aggregate

    rng = np.random.default_rng(4)
    cost = rng.random((40, 57, 11), dtype=np.float32)
    left = rng.random((40, 57, 3), dtype=np.float32)
    config = ClassicalConfig()
    before = numba.get_num_threads()
    try:
        sgm_kernels.set_threads(1)
        one = aggregate(cost, left, config), sgm_kernels.select(cost, 0.02)
        sgm_kernels.set_threads(numba.config.NUMBA_NUM_THREADS)
        every = aggregate(cost, left, config), sgm_kernels.select(cost, 0.02)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one[0], every[0])
    for a, b in zip(one[1], every[1]):
        np.testing.assert_array_equal(a, b)


_NETWORK_AFTER_THE_KERNELS = """
import hashlib, sys
import numpy as np
if sys.argv[1] == "kernels-first":
    from hdfd_cli.methods import sgm_kernels
    p2 = np.full((16, 24), 0.4, np.float32)
    steps = np.stack([p2] * 3)
    cost = np.ones((16, 24, 8), np.float32)
    sgm_kernels.aggregate_paths(cost, p2, p2, steps, steps, np.array([-1, 0, 1]), 0.05)
from hdfd_cli.methods.model import resolve_model
rng = np.random.default_rng(0)
left = rng.random((128, 256, 3), dtype=np.float32)
images = {"left": left, "right": np.roll(left, -6, axis=1), "defocus": left}
out = resolve_model("hybrid", precision="bf16", guard=False).predict(images)
print(hashlib.sha256(out.tobytes()).hexdigest())
"""


def test_the_kernels_thread_pool_leaves_the_network_unchanged():
    """numba's OpenMP pool, sized one per core, made torch run on two threads under
    OMP_NUM_THREADS=1 once it started (its bf16 outputs then differed, module doc): the
    network gives the same bits with or without the kernels having run first."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env["OMP_NUM_THREADS"] = "1"

    def digest(order: str) -> str:
        command = [sys.executable, "-c", _NETWORK_AFTER_THE_KERNELS, order]
        out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
        return out.stdout.split()[-1]

    assert digest("kernels-first") == digest("network-alone")


_THREADS_AFTER_A_LAUNCH = """
import numpy as np, torch
torch.set_num_threads(1)
from hdfd_cli.methods import sgm_kernels
p2 = np.full((16, 24), 0.4, np.float32)
steps = np.stack([p2] * 3)
sgm_kernels.aggregate_paths(np.ones((16, 24, 8), np.float32), p2, p2, steps, steps,
                            np.array([-1, 0, 1]), 0.05)
print(torch.get_num_threads())
"""


def test_a_launch_keeps_the_thread_count_torch_was_given():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_", "OMP_"))}
    command = [sys.executable, "-c", _THREADS_AFTER_A_LAUNCH]
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split()[-1] == "1", out.stdout + out.stderr


def test_kernels_compile_where_no_cache_folder_is_writable(monkeypatch):
    """numba refuses ``cache=True`` where it finds no writable cache folder (a read-only
    install, no home): the kernels then compile in each process instead of failing."""
    import numba

    real = numba.njit

    def njit(**options):
        if options.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'f.py'")
        return real(**options)

    monkeypatch.setattr(sgm_kernels.numba, "njit", njit)

    @sgm_kernels._kernel()
    def add_one(x):
        return x + 1

    assert add_one(1.5) == 2.5
