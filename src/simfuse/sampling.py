"""Farthest-point sampling and the fixed-size resampler (docs/method.md §2.1 step 4, §2.2 stage step 1).

FPS, exactly as defined here (fast kernels and ``*_naive`` references agree bit for bit):

- Coordinates are the first three columns of ``points``, converted to float32 (docs/method.md §1).
- The first pick is index 0. ``min_d[i]`` is the running minimum of the squared distance from
  point i to the picked set; each next pick is the point with the largest ``min_d``, ties going to
  the lowest index (the first maximum, as ``np.argmax``).
- The squared distance to the last pick ``l`` is computed in float32, evaluated left to right:
  ``dx = x[i] - x[l]`` (likewise dy, dz), ``d = (dx*dx + dy*dy) + dz*dz``, with every operation
  rounded to float32 (no fused multiply-add: numba runs without ``fastmath``, so LLVM does not
  contract). ``min_d`` starts at +inf and is updated as ``min(min_d, d)`` in float32.
- A point already picked has ``min_d == 0``. So when the crop has fewer distinct positions than
  ``n_samples``, the picks after the last new position are index 0 (lowest index with the maximum
  0); with distinct points (pairwise squared distances > 0 in float32) the picks are unique.

The fast kernel takes the maximum over the int32 bit patterns of ``min_d`` (non-negative float32
values order like their bit patterns), which lets the max vectorise; a second pass finds the
first index holding it. The result is identical to a float comparison.

The fixed-size resampler (docs/method.md §2.1 step 4) maps a crop of n points to ``size`` local indices:
``n > size``: FPS down to ``size``; ``n == size``: ``arange(size)``; ``0 < n < size``:
``arange(size) % n`` (cyclic repeat); ``n == 0``: a row of -1 (such a crop cannot be encoded).

Batches of crops are *packed*: all crops' points concatenated into one ``(N, 3+C)`` array and
``offsets: (B+1,) int64`` with crop b at rows ``offsets[b]:offsets[b+1]``. Returned indices are
local to each crop (``0..n_b-1``). One numba call handles the batch, parallel over crops.
"""

from __future__ import annotations

from typing import Any, Tuple

import numba
import numpy as np

from ._validation import check_array, check_int, check_points, to_numpy

__all__ = [
    "farthest_point_sampling",
    "farthest_point_sampling_packed",
    "fixed_size_indices",
    "farthest_point_sampling_naive",
    "fixed_size_indices_naive",
]


# --------------------------------------------------------------------------------------------
# numba kernels (private, pure)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _fps_kernel(xs, ys, zs, n_samples, out_idx, min_d):
    """Farthest-point sampling of one point set, numba-callable; returns nothing.

    ``_fps_kernel(xs, ys, zs, n_samples, out_idx, min_d) -> None``

    xs, ys, zs: (n,) float32 — the coordinates, structure of arrays (any stride); n = len(xs).
    n_samples: int, 1 <= n_samples <= n (NOT checked: the caller guarantees it).
    out_idx: (>= n_samples,) int64 — output; ``out_idx[:n_samples]`` receives the picks (indices
      into xs), the rest is untouched.
    min_d: (>= n,) float32, C-contiguous — work buffer, overwritten (its int32 view is taken);
      afterwards ``min_d[:n]`` holds each point's float32 squared distance to the nearest of the
      first ``n_samples - 1`` picks (+inf everywhere when n_samples == 1); ``min_d[n:]`` untouched.

    Semantics are the module docstring's (start at 0, first maximum of the float32 running minimum
    squared distance); once every distinct position is picked, the remaining picks are index 0.
    """
    n = xs.shape[0]
    bits = min_d.view(np.int32)
    inf = np.float32(np.inf)
    for i in range(n):
        min_d[i] = inf
    last = 0
    out_idx[0] = 0
    for s in range(1, n_samples):
        lx = xs[last]
        ly = ys[last]
        lz = zs[last]
        best = np.int32(0)
        for i in range(n):
            dx = xs[i] - lx
            dy = ys[i] - ly
            dz = zs[i] - lz
            d = dx * dx + dy * dy + dz * dz
            m = min(min_d[i], d)
            min_d[i] = m
            best = max(best, bits[i])
        last = 0
        for i in range(n):
            if bits[i] == best:
                last = i
                break
        out_idx[s] = last


@numba.njit(cache=True, parallel=True, nogil=True)
def _fps_packed_kernel(xs, ys, zs, offsets, n_samples, out, work, n_threads):
    """FPS of ``n_samples`` per packed crop into ``out: (B, n_samples) int64`` (local indices).

    Every crop has >= n_samples points (checked by the caller). ``work: (N,) float32`` scratch.
    Crops are dealt round-robin to ``n_threads`` prange iterations (one per numba thread), so
    sorted crop sizes still balance.
    """
    n_crops = offsets.shape[0] - 1
    for t in numba.prange(n_threads):
        for b in range(t, n_crops, n_threads):
            a = offsets[b]
            e = offsets[b + 1]
            _fps_kernel(xs[a:e], ys[a:e], zs[a:e], n_samples, out[b], work[a:e])


@numba.njit(cache=True, parallel=True, nogil=True)
def _fixed_size_kernel(xs, ys, zs, offsets, size, out, work, n_threads):
    """The docs/method.md §2.1 resampler per packed crop into ``out: (B, size) int64``."""
    n_crops = offsets.shape[0] - 1
    for t in numba.prange(n_threads):
        for b in range(t, n_crops, n_threads):
            a = offsets[b]
            e = offsets[b + 1]
            n = e - a
            row = out[b]
            if n > size:
                _fps_kernel(xs[a:e], ys[a:e], zs[a:e], size, row, work[a:e])
            elif n == 0:
                for j in range(size):
                    row[j] = -1
            else:
                for j in range(size):
                    row[j] = j % n


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


def _soa(pts: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
            np.ascontiguousarray(pts[:, 2]))


def _n_threads(n_crops: int) -> int:
    return max(1, min(numba.get_num_threads(), n_crops))


def _check_offsets(offsets: Any, n_points: int) -> np.ndarray:
    """``offsets: (B+1,)`` int64, offsets[0] == 0, non-decreasing, offsets[-1] == n_points."""
    off = check_array(offsets, "offsets", shape=(None,), dtype=np.int64, kind="int")
    if off.shape[0] < 1:
        raise ValueError("offsets: expected shape (B+1,) with B >= 0 (at least one entry), got (0,)")
    if off[0] != 0:
        raise ValueError(f"offsets: expected offsets[0] == 0, got {int(off[0])}")
    if off[-1] != n_points:
        raise ValueError(
            f"offsets: expected offsets[-1] == N == {n_points} (number of points), got {int(off[-1])}"
        )
    steps = np.diff(off)
    if np.any(steps < 0):
        b = int(np.nonzero(steps < 0)[0][0])
        raise ValueError(
            f"offsets: expected non-decreasing values, got offsets[{b}] = {int(off[b])} > "
            f"offsets[{b + 1}] = {int(off[b + 1])}"
        )
    return off


def _check_n_samples(n_samples: Any, n_points: int) -> int:
    k = check_int(n_samples, "n_samples", minimum=1)
    if k > n_points:
        raise ValueError(f"n_samples: expected 1 <= n_samples <= N = {n_points} (number of points), got {k}")
    return k


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def farthest_point_sampling(points: Any, n_samples: int) -> Any:
    """Farthest-point sampling of one crop (docs/method.md §2.1: start at index 0, ties to lowest index).

    points: (N, 3+C) float32 — xyz in metres, then C feature columns (only xyz is used).
    n_samples: int, 1 <= n_samples <= N.
    Returns ``(n_samples,) int64`` indices into ``points`` (numpy, or a torch tensor on the input's
    device for torch input). Semantics and arithmetic: see the module docstring.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]], dtype=np.float32)
    >>> farthest_point_sampling(pts, 3).tolist()
    [0, 3, 2]
    """
    arr, restore = to_numpy(points, "points")
    pts = check_points(arr)
    k = _check_n_samples(n_samples, pts.shape[0])
    xs, ys, zs = _soa(pts)
    out = np.empty(k, dtype=np.int64)
    _fps_kernel(xs, ys, zs, k, out, np.empty(pts.shape[0], dtype=np.float32))
    return restore(out)


def farthest_point_sampling_packed(points: Any, offsets: Any, n_samples: int) -> Any:
    """FPS of ``n_samples`` points in each of B packed crops, in one parallel numba call.

    points: (N, 3+C) float32 — all crops' points concatenated (xyz used).
    offsets: (B+1,) int64 — crop b is ``points[offsets[b]:offsets[b+1]]``; offsets[0] = 0,
      non-decreasing, offsets[-1] = N.
    n_samples: int >= 1; every crop must hold at least n_samples points.
    Returns ``(B, n_samples) int64`` indices LOCAL to each crop (row b equals
    ``farthest_point_sampling(crop_b, n_samples)``). numpy/torch as ``points``.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [5, 5, 0], [5, 6, 0], [5, 9, 0]], dtype=np.float32)
    >>> farthest_point_sampling_packed(pts, np.array([0, 3, 6]), 2).tolist()  # indices local to each crop
    [[0, 2], [0, 2]]
    """
    arr, restore = to_numpy(points, "points")
    pts = check_points(arr)
    off = _check_offsets(offsets, pts.shape[0])
    k = check_int(n_samples, "n_samples", minimum=1)
    sizes = np.diff(off)
    if np.any(sizes < k):
        bad = np.nonzero(sizes < k)[0]
        raise ValueError(
            f"n_samples: every crop needs >= n_samples = {k} points, got {bad.size} smaller crops, e.g. "
            f"crop {int(bad[0])} with {int(sizes[bad[0]])} points (use fixed_size_indices for small crops)"
        )
    out = np.empty((sizes.shape[0], k), dtype=np.int64)
    if sizes.shape[0]:
        xs, ys, zs = _soa(pts)
        _fps_packed_kernel(xs, ys, zs, off, k, out, np.empty(pts.shape[0], dtype=np.float32),
                           _n_threads(out.shape[0]))
    return restore(out)


def fixed_size_indices(points: Any, offsets: Any, size: int = 256) -> Any:
    """The fixed-size resampler of docs/method.md §2.1 step 4, per packed crop, in one numba call.

    points: (N, 3+C) float32 — all crops' points concatenated (xyz used).
    offsets: (B+1,) int64 — crop b is ``points[offsets[b]:offsets[b+1]]`` (empty crops allowed).
    size: int >= 1 — points per crop after resampling (docs/method.md §2.1: 256).
    Returns ``(B, size) int64`` LOCAL indices: n > size -> FPS down to size; n == size -> arange;
    0 < n < size -> ``arange(size) % n``; n == 0 -> all -1 (the crop cannot be encoded).

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0], [5, 5, 0]], dtype=np.float32)
    >>> fixed_size_indices(pts, np.array([0, 3, 4, 4]), size=2).tolist()  # FPS, repeat, empty crop
    [[0, 2], [0, 0], [-1, -1]]
    """
    arr, restore = to_numpy(points, "points")
    pts = check_points(arr)
    off = _check_offsets(offsets, pts.shape[0])
    size = check_int(size, "size", minimum=1)
    out = np.empty((off.shape[0] - 1, size), dtype=np.int64)
    if out.shape[0]:
        xs, ys, zs = _soa(pts)
        _fixed_size_kernel(xs, ys, zs, off, size, out, np.empty(pts.shape[0], dtype=np.float32),
                           _n_threads(out.shape[0]))
    return restore(out)


# --------------------------------------------------------------------------------------------
# plain numpy references
# --------------------------------------------------------------------------------------------


def _fps_naive_np(xyz: np.ndarray, k: int) -> np.ndarray:
    out = np.zeros(k, dtype=np.int64)
    min_d = np.full(xyz.shape[0], np.inf, dtype=np.float32)
    last = 0
    for s in range(1, k):
        diff = xyz - xyz[last]  # float32
        d = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
        np.minimum(min_d, d, out=min_d)
        last = int(np.argmax(min_d))  # first maximum
        out[s] = last
    return out


def farthest_point_sampling_naive(points: Any, n_samples: int) -> Any:
    """Plain numpy reference for :func:`farthest_point_sampling` (same arguments, same result).

    points: (N, 3+C) float32 — xyz in metres, then C feature columns (only xyz is used).
    Returns (n_samples,) int64 indices into ``points``.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]], dtype=np.float32)
    >>> farthest_point_sampling_naive(pts, 3).tolist()
    [0, 3, 2]
    """
    arr, restore = to_numpy(points, "points")
    pts = check_points(arr)
    k = _check_n_samples(n_samples, pts.shape[0])
    return restore(_fps_naive_np(np.ascontiguousarray(pts[:, :3]), k))


def fixed_size_indices_naive(points: Any, offsets: Any, size: int = 256) -> Any:
    """Plain numpy/Python reference for :func:`fixed_size_indices` (one crop at a time).

    points: (N, 3+C) float32 — all crops' points concatenated (xyz used).
    offsets: (B+1,) int64 — crop b is ``points[offsets[b]:offsets[b+1]]`` (empty crops allowed).
    Returns (B, size) int64 LOCAL indices, -1 rows for empty crops.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [10, 0, 0]], dtype=np.float32)
    >>> fixed_size_indices_naive(pts, np.array([0, 3, 3]), size=4).tolist()
    [[0, 1, 2, 0], [-1, -1, -1, -1]]
    """
    arr, restore = to_numpy(points, "points")
    pts = check_points(arr)
    off = _check_offsets(offsets, pts.shape[0])
    size = check_int(size, "size", minimum=1)
    out = np.empty((off.shape[0] - 1, size), dtype=np.int64)
    for b in range(out.shape[0]):
        crop = np.ascontiguousarray(pts[off[b]:off[b + 1], :3])
        n = crop.shape[0]
        if n == 0:
            out[b] = -1
        elif n > size:
            out[b] = _fps_naive_np(crop, size)
        else:
            out[b] = np.arange(size) % n
    return restore(out)
