"""Compiled kernels of the semi-global matching (numba): the passes over (H, W, D) volumes.

`classical` and `prior_sgm` spend their time in passes over a float32 cost volume of H × W
pixels and D integer disparity hypotheses (d innermost). In numpy each pass was several
whole-volume temporaries (the SGM recursion alone 1.4 s of the sgm guard's 2.5 s at
960×540); here each is one loop nest that keeps a pixel's D values in cache (the SGM 0.25 s,
`bench/sgm_speed.py`). Every kernel computes exactly what the numpy formulation in its
docstring computes, in float32 and in the same order of operations, so outputs are
bit-identical to it (the tests check each against a pixel-by-pixel reference; the guard's
maps on the validation sets are unchanged bit for bit).

Threads: the kernels run on `numba`'s thread pool, rows or pixels split between threads;
results do not depend on the thread count (no reductions across threads). The pool is as
large as torch's: ``NUMBA_NUM_THREADS`` when set, else torch's thread count when torch is
loaded, else ``OMP_NUM_THREADS``, else one per core (`_match_torch_threads`, at import,
unless numba was imported before).
numba's OpenMP pool sets the OpenMP thread count it shares with torch to its own size when
it starts: a pool of one per core had made torch run on two threads under
``OMP_NUM_THREADS=1``, and torch's bf16 outputs depend on its thread count (up to 0.1 px of
the default model's disparity on the README's triplets) — a network's output must not
depend on whether a guard ran before it. One launch at a time (`_LAUNCH`: numba's own
``workqueue`` pool, used where no OpenMP is found, cannot serve two threads at once).

Compiled on first use and cached on disk (``cache=True``: next to this module when it is
writable, else numba's user cache directory; ``NUMBA_CACHE_DIR`` overrides), so the
compilation (about 15 s on a 2-core EPYC) is paid once per installation; a fresh process
then loads the kernels in about 0.6 s.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Literal

import numpy as np


def _match_torch_threads() -> None:
    """Size numba's pool as torch's threads (module doc): ``NUMBA_NUM_THREADS`` into the
    environment before numba is imported (it sizes the pool from it once)."""
    if "NUMBA_NUM_THREADS" in os.environ or "numba" in sys.modules:
        return
    count = os.environ.get("OMP_NUM_THREADS", "")
    torch = sys.modules.get("torch")
    if torch is not None:
        count = str(torch.get_num_threads())
    if count.isdigit() and int(count) > 0:
        os.environ["NUMBA_NUM_THREADS"] = count


_match_torch_threads()

import numba  # noqa: E402  # after the pool's size is in the environment
from llvmlite import ir  # type: ignore[import-untyped]  # noqa: E402  # llvmlite ships no stubs
from numba import prange, types  # noqa: E402
from numba.extending import intrinsic  # noqa: E402

_LAUNCH = threading.Lock()
"""Held while a parallel kernel runs (module doc: one launch at a time)."""


def _kernel(
    *, parallel: bool = False, inline: Literal["never", "always"] = "never", minmax: bool = False
):
    """``numba.njit``, cached on disk where some cache folder is writable (else compiled in
    each process); ``minmax``: no NaN, no signed zeros, so that min/max compile to vector
    min/max (exact on these costs: finite and ≥ 0)."""
    options = {
        "nogil": True,
        "error_model": "numpy",
        "parallel": parallel,
        "inline": inline,
        "fastmath": {"nnan", "nsz"} if minmax else False,
    }

    def compiled(function):
        try:
            return numba.njit(cache=True, **options)(function)
        except RuntimeError:  # "cannot cache function …: no locator available"
            return numba.njit(cache=False, **options)(function)

    return compiled


def set_threads(count: int) -> None:
    """Use ``count`` threads (at least 1, at most numba's pool size) for the kernels."""
    pool = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]  # set at import
    numba.set_num_threads(max(1, min(int(count), pool)))


# ----------------------------------------------------------------------------- SGM recursion


@_kernel(inline="always")
def _min_nonnegative(values):  # pragma: no cover - compiled
    """min of a float32 array of non-negative values (path costs are ≥ 0), exact: compared
    as their int32 bit patterns, which order non-negative floats as their values do (a
    reduction LLVM vectorises; the float one it leaves scalar, 4× slower)."""
    bits = values.view(np.int32)
    return _as_float32(_min_bits(bits, 1, bits.shape[0], bits[0]))


@intrinsic
def _as_float32(typingctx, bits):  # pragma: no cover - compiled
    """The float32 whose IEEE bit pattern is the int32 ``bits``."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@_kernel(minmax=True)
def _step(prev, cost, p1, p2, out):  # pragma: no cover - compiled
    """One SGM recursion over d (1-D float32 arrays of length D ≥ 2, ``out`` apart from
    the others): ``out = min(prev, min prev + p2, prev[d ∓ 1] + p1) − min prev + cost``.

    Not inlined: as a function of its own LLVM vectorises its loop over d (inlined into the
    pass loops it stayed scalar, 2× slower)."""
    n = prev.shape[0]
    best = _min_nonnegative(prev)
    jump = best + p2
    out[0] = (min(min(prev[0], jump), prev[1] + p1) - best) + cost[0]
    for d in range(1, n - 1):
        value = min(min(min(prev[d], jump), prev[d - 1] + p1), prev[d + 1] + p1)
        out[d] = (value - best) + cost[d]
    out[n - 1] = (min(min(prev[n - 1], jump), prev[n - 2] + p1) - best) + cost[n - 1]


@_kernel(parallel=True, minmax=True)
def _horizontal(cost, p2_from_left, p2_from_right, p1, total):  # pragma: no cover - compiled
    """Both horizontal paths into ``total`` (overwritten: ``0 + L→R + R→L``), rows in
    parallel. L→R is written into ``total`` itself, its own state."""
    h, w, n = cost.shape
    for y in prange(h):
        total[y, 0] = cost[y, 0]
        for x in range(1, w):
            _step(total[y, x - 1], cost[y, x], p1, p2_from_left[y, x], total[y, x])
        state = np.empty(n, np.float32)
        fresh = np.empty(n, np.float32)
        state[:] = cost[y, w - 1]
        total[y, w - 1] += state
        for x in range(w - 2, -1, -1):
            _step(state, cost[y, x], p1, p2_from_right[y, x], fresh)
            state, fresh = fresh, state
            total[y, x] += state


@_kernel(inline="always", minmax=True)
def _recur(row, d, below, above, jump, best, p1, cost_d):  # pragma: no cover - compiled
    """One hypothesis of `_step`, its neighbours at ``below``/``above`` (d ∓ 1, or d)."""
    return (min(min(min(row[d], jump), row[below] + p1), row[above] + p1) - best) + cost_d


@_kernel(minmax=True)
def _step_three(prev, cost, p1, p2, out, total_cell):  # pragma: no cover - compiled
    """`_step` for three paths at once (``prev``/``out`` tuples of three rows of length
    D ≥ 2, ``p2`` of three values), and ``total_cell += (out0 + out1) + out2``: the cost
    and the total are read once for the three."""
    n = cost.shape[0]
    a, b, c = prev
    oa, ob, oc = out
    best_a, best_b, best_c = _min_nonnegative(a), _min_nonnegative(b), _min_nonnegative(c)
    jump_a, jump_b, jump_c = best_a + p2[0], best_b + p2[1], best_c + p2[2]
    for d, below, above in ((0, 0, 1), (n - 1, n - 2, n - 1)):  # the ends: no d ∓ 1
        oa[d] = _recur(a, d, below, above, jump_a, best_a, p1, cost[d])
        ob[d] = _recur(b, d, below, above, jump_b, best_b, p1, cost[d])
        oc[d] = _recur(c, d, below, above, jump_c, best_c, p1, cost[d])
        total_cell[d] += (oa[d] + ob[d]) + oc[d]
    for d in range(1, n - 1):
        va = _recur(a, d, d - 1, d + 1, jump_a, best_a, p1, cost[d])
        vb = _recur(b, d, d - 1, d + 1, jump_b, best_b, p1, cost[d])
        vc = _recur(c, d, d - 1, d + 1, jump_c, best_c, p1, cost[d])
        oa[d], ob[d], oc[d] = va, vb, vc
        total_cell[d] += (va + vb) + vc


@_kernel(parallel=True, minmax=True)
def _vertical(cost, p2, dxs, downward, p1, total):  # pragma: no cover - compiled
    """The paths that step in y (one per ``dxs`` entry: the predecessor of x is x − dx,
    clamped, in the previous row), one direction, into ``total`` (``+= (s0 + s1) + s2``:
    the paths summed first, in order, as numpy's ``state.sum(axis=0)`` does).
    ``p2``: float32 (len(dxs), H, W) with len(dxs) 1 or 3. The pixels of a row in
    parallel."""
    h, w, n = cost.shape
    paths = dxs.shape[0]
    state = np.empty((paths, w, n), np.float32)
    fresh = np.empty((paths, w, n), np.float32)
    y = 0 if downward else h - 1
    for x in prange(w):
        for k in range(paths):
            state[k, x] = cost[y, x]
        _add_paths(state, x, total[y, x])
    for _ in range(1, h):
        y = y + 1 if downward else y - 1
        for x in prange(w):
            if paths == 3:
                sources = (
                    state[0, min(max(x - dxs[0], 0), w - 1)],
                    state[1, min(max(x - dxs[1], 0), w - 1)],
                    state[2, min(max(x - dxs[2], 0), w - 1)],
                )
                p2_cell = (p2[0, y, x], p2[1, y, x], p2[2, y, x])
                outs = (fresh[0, x], fresh[1, x], fresh[2, x])
                _step_three(sources, cost[y, x], p1, p2_cell, outs, total[y, x])
            else:
                source = min(max(x - dxs[0], 0), w - 1)
                _step(state[0, source], cost[y, x], p1, p2[0, y, x], fresh[0, x])
                _add_one(fresh[0, x], total[y, x])
        state, fresh = fresh, state


@_kernel()
def _add_paths(state, x, total_cell):  # pragma: no cover - compiled
    """``total_cell += (s0[x] + s1[x]) + s2[x]`` over the hypotheses (1 or 3 paths)."""
    if state.shape[0] == 1:
        _add_one(state[0, x], total_cell)
    else:
        _add_three(state[0, x], state[1, x], state[2, x], total_cell)


@_kernel()
def _add_one(first, total_cell):  # pragma: no cover - compiled
    for d in range(total_cell.shape[0]):
        total_cell[d] += first[d]


@_kernel()
def _add_three(first, second, third, total_cell):  # pragma: no cover - compiled
    for d in range(total_cell.shape[0]):
        total_cell[d] += (first[d] + second[d]) + third[d]


def aggregate_paths(
    cost: np.ndarray,
    p2_from_left: np.ndarray,
    p2_from_right: np.ndarray,
    p2_down: np.ndarray,
    p2_up: np.ndarray,
    dxs: np.ndarray,
    p1: float,
) -> np.ndarray:
    """SGM: the sum of the path costs over the horizontal paths and the paths stepping down
    and up with the x-steps ``dxs`` ((−1, 0, 1) for 8 paths, (0,) for 4).

    Args:
        cost: float32 (H, W, D), C-contiguous.
        p2_from_left / p2_from_right: float32 (H, W), P2 of the step from x − 1 / x + 1.
        p2_down / p2_up: float32 (len(dxs), H, W), P2 of the step from (y ∓ 1, x − dx).
        dxs: int64 (K,).
        p1: P1 (as float32).

    Returns:
        float32 (H, W, D).
    """
    cost = np.ascontiguousarray(cost, np.float32)
    total = np.empty_like(cost)
    p1_32 = np.float32(p1)
    steps = np.ascontiguousarray(dxs, np.int64)
    with _LAUNCH:
        _horizontal(cost, _f32(p2_from_left), _f32(p2_from_right), p1_32, total)
        _vertical(cost, _f32(p2_down), steps, True, p1_32, total)
        _vertical(cost, _f32(p2_up), steps, False, p1_32, total)
    return total


def _f32(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, np.float32)


# ----------------------------------------------------------------------------- cost terms


@_kernel(inline="always")
def _popcount(bits):  # pragma: no cover - compiled
    """Set bits of a uint64 (SWAR)."""
    bits = bits - ((bits >> np.uint64(1)) & np.uint64(0x5555555555555555))
    bits = (bits & np.uint64(0x3333333333333333)) + (
        (bits >> np.uint64(2)) & np.uint64(0x3333333333333333)
    )
    bits = (bits + (bits >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (bits * np.uint64(0x0101010101010101)) >> np.uint64(56)


@_kernel()
def _census_bits(grey_img, half, out):  # pragma: no cover - compiled
    h, w = grey_img.shape
    for y in range(h):
        for x in range(w):
            centre = grey_img[y, x]
            bits = np.uint64(0)
            for dy in range(-half, half + 1):
                row = min(max(y + dy, 0), h - 1)
                for dx in range(-half, half + 1):
                    if dy == 0 and dx == 0:
                        continue
                    column = min(max(x + dx, 0), w - 1)
                    bit = np.uint64(1) if grey_img[row, column] < centre else np.uint64(0)
                    bits = (bits << np.uint64(1)) | bit
            out[y, x] = bits


def census_bits(grey_img: np.ndarray, window_px: int) -> np.ndarray:
    """Census transform of a float32 (H, W) image: uint64 (H, W), one bit per neighbour of
    the ``window_px``² window (odd, ≤ 7) in raster order, the first one highest, set where
    the neighbour is darker than the centre; borders replicated."""
    image = _f32(grey_img)
    out = np.empty(image.shape, np.uint64)
    _census_bits(image, window_px // 2, out)
    return out


@_kernel(parallel=True)
def _census_cost(left_bits, right_bits, num_disp, scale, out):  # pragma: no cover - compiled
    h, w = left_bits.shape
    for y in prange(h):
        for x in range(w):
            bits = left_bits[y, x]
            for d in range(num_disp):
                source = x - d if x >= d else 0
                out[y, x, d] = np.float32(_popcount(bits ^ right_bits[y, source])) * scale


def census_hamming(left_bits: np.ndarray, right_bits: np.ndarray, num_disp: int, bits: int):
    """Census cost, float32 (H, W, D) in [0, 1]: Hamming distance of the left bits at x and
    the right bits at x − d (the first column where x − d < 0), divided by ``bits``.

    Args:
        left_bits / right_bits: uint64 (H, W) census bits.
        num_disp: D.
        bits: bits per census word (window² − 1).
    """
    h, w = left_bits.shape
    out = np.empty((h, w, num_disp), np.float32)
    left = np.ascontiguousarray(left_bits, np.uint64)
    right = np.ascontiguousarray(right_bits, np.uint64)
    with _LAUNCH:
        _census_cost(left, right, int(num_disp), np.float32(1.0 / bits), out)
    return out


@_kernel()
def _value_range(volume, out):  # pragma: no cover - compiled
    h, w, n = volume.shape
    for y in range(h):
        for x in range(w):
            low = volume[y, x, 0]
            high = low
            for d in range(1, n):
                value = volume[y, x, d]
                if value < low:
                    low = value
                if value > high:
                    high = value
            out[y, x] = high - low


def value_range(volume: np.ndarray) -> np.ndarray:
    """max − min over the last axis of a float32 (H, W, D) volume: float32 (H, W)."""
    volume = _f32(volume)
    out = np.empty(volume.shape[:2], np.float32)
    _value_range(volume, out)
    return out


@_kernel()
def _add_truncated_prior(cost, centre_px, scale, tau_px):  # pragma: no cover - compiled
    h, w, n = cost.shape
    for y in range(h):
        for x in range(w):
            centre = centre_px[y, x]
            weight = scale[y, x]
            for d in range(n):
                gap = abs(np.float32(d) - centre)
                cost[y, x, d] += weight * min(gap, tau_px)


def add_truncated_prior(
    cost: np.ndarray, centre_px: np.ndarray, scale: np.ndarray, tau_px: float
) -> None:
    """``cost[y, x, d] += scale[y, x] · min(|d − centre_px[y, x]|, tau_px)``, in place.

    Args:
        cost: float32 (H, W, D), C-contiguous (changed in place).
        centre_px: float32 (H, W), px.
        scale: float32 (H, W) per pixel.
        tau_px: truncation, px.
    """
    if cost.dtype != np.float32 or not cost.flags.c_contiguous:
        raise ValueError("cost must be a C-contiguous float32 volume")
    _add_truncated_prior(cost, _f32(centre_px), _f32(scale), np.float32(tau_px))


# ----------------------------------------------------------------------------- selection


@_kernel()
def _min_bits(bits, start, stop, best):  # pragma: no cover - compiled
    """min(best, bits[start:stop]) of int32 bit patterns (a vectorised reduction)."""
    for d in range(start, stop):
        best = min(best, bits[d])
    return best


@_kernel()
def _index_of(bits, value):  # pragma: no cover - compiled
    """The first d with bits[d] == value (value is in bits)."""
    for d in range(bits.shape[0]):
        if bits[d] == value:
            return d
    return 0


@_kernel()
def _right_winners(row, low, index):  # pragma: no cover - compiled
    """The right view's winners of one row: ``low[xr]``/``index[xr]`` = min/argmin over d
    of ``row[xr + d, d]`` (int32 bit patterns, (W, D)); iterating x upwards keeps the
    smallest d of a tie."""
    w, n = row.shape
    low[:] = np.iinfo(np.int32).max
    for x in range(w):
        for d in range(min(n, x + 1)):
            value = row[x, d]
            if value < low[x - d]:
                low[x - d] = value
                index[x - d] = d


@_kernel(parallel=True)
def _select(volume, margin_factor, disparity, best_index, unique, right):  # pragma: no cover
    h, w, n = volume.shape
    tiny = np.float32(1e-9)
    top = np.iinfo(np.int32).max
    bits = volume.view(np.int32)
    for y in prange(h):
        low = np.empty(w, np.int32)
        _right_winners(bits[y], low, right[y])
        for x in range(w):
            cell = volume[y, x]
            cell_bits = bits[y, x]
            best = _index_of(cell_bits, _min_bits(cell_bits, 1, n, cell_bits[0]))
            best_index[y, x] = best
            inner = min(max(best, 1), n - 2)
            offset = np.float32(0.0)
            if inner == best and n >= 3:
                c0, cm, cp = cell[inner], cell[inner - 1], cell[inner + 1]
                denom = (cm - np.float32(2) * c0) + cp
                if denom > tiny:
                    offset = (cm - cp) / (np.float32(2) * max(denom, tiny))
                    offset = min(max(offset, np.float32(-0.5)), np.float32(0.5))
            disparity[y, x] = np.float32(np.float64(best) + np.float64(offset))
            second = _min_bits(cell_bits, 0, max(best - 1, 0), top)
            second = _min_bits(cell_bits, min(best + 2, n), n, second)
            unique[y, x] = second == top or _as_float32(second) >= cell[best] * margin_factor


def select(
    volume: np.ndarray, margin: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Winner-take-all and its checks in one pass over an aggregated float32 (H, W, D) volume
    of non-negative costs (an SGM aggregate; minima are taken on their bit patterns).

    Returns:
        (disparity px float32 (H, W): the winner with parabola sub-pixel refinement, clipped
        to ±0.5 and 0 at the range ends or where the parabola is not convex;
        winner int64 (H, W) (the smallest d on ties);
        unique bool (H, W): the best outside ±1 px of the winner ≥ (1 + margin) × the
        winner's cost;
        right int64 (H, W): the right view's winner, argmin_d volume[y, x + d, d] over
        the hypotheses inside the image (the smallest d on ties)).
    """
    volume = _f32(volume)
    h, w, _ = volume.shape
    disparity = np.empty((h, w), np.float32)
    best = np.empty((h, w), np.int64)
    unique = np.empty((h, w), np.bool_)
    right = np.empty((h, w), np.int64)
    with _LAUNCH:
        _select(volume, np.float32(1.0 + margin), disparity, best, unique, right)
    return disparity, best, unique, right
