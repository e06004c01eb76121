"""Tests for simfuse.sampling: FPS (method.md §2.1) and the fixed-size resampler.

The fast numba kernels must return exactly the indices of the plain numpy references.
"""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.sampling import (
    _fps_kernel,
    farthest_point_sampling,
    farthest_point_sampling_naive,
    farthest_point_sampling_packed,
    fixed_size_indices,
    fixed_size_indices_naive,
)


def _cloud(rng, n, kind, c=0):
    if kind == "normal":
        xyz = rng.normal(size=(n, 3))
    elif kind == "wide":  # a LiDAR-like range of magnitudes
        xyz = rng.uniform(-80.0, 80.0, size=(n, 3))
    elif kind == "clustered":
        centres = rng.normal(scale=5.0, size=(4, 3))
        xyz = centres[rng.integers(0, 4, size=n)] + rng.normal(scale=0.05, size=(n, 3))
    elif kind == "flat":  # ground-like: z nearly constant
        xyz = np.c_[rng.uniform(-2, 2, size=(n, 2)), rng.normal(scale=1e-3, size=n)]
    else:
        raise AssertionError(kind)
    return np.c_[xyz, rng.uniform(size=(n, c))].astype(np.float32)


def _packed(rng, sizes, kind="normal"):
    offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    return _cloud(rng, int(offsets[-1]), kind, c=1), offsets


# ------------------------------------------------------------------------------------------
# fast == naive
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 10, 255, 256, 257, 1000, 3000])
@pytest.mark.parametrize("kind", ["normal", "wide", "clustered", "flat"])
def test_fps_matches_naive_random(n, kind):
    rng = np.random.default_rng(1000 * n + len(kind))
    for rep in range(3):
        pts = _cloud(rng, n, kind, c=rep)
        for k in sorted({1, min(n, 2), min(n, 256), n if n <= 300 else 300}):
            fast = farthest_point_sampling(pts, k)
            naive = farthest_point_sampling_naive(pts, k)
            assert fast.dtype == np.int64 and fast.shape == (k,)
            np.testing.assert_array_equal(fast, naive)


def test_fps_matches_naive_many_seeds():
    # Many independent crops: an FMA contraction or a reordered sum would show up as a flipped
    # near-tie somewhere.
    for seed in range(150):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(257, 800))
        pts = (rng.normal(size=(n, 3)) * rng.uniform(0.01, 50.0)).astype(np.float32)
        np.testing.assert_array_equal(farthest_point_sampling(pts, 256), farthest_point_sampling_naive(pts, 256))


def _tie_cases():
    rng = np.random.default_rng(7)
    base = rng.normal(size=(40, 3)).astype(np.float32)
    dup = np.repeat(base, 3, axis=0)[rng.permutation(120)]
    g = np.arange(6, dtype=np.float32)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    grid_shuffled = grid[rng.permutation(len(grid))]
    half_grid = grid * np.float32(0.5) - np.float32(1.25)
    same = np.full((50, 3), 3.25, dtype=np.float32)
    two = np.repeat(np.array([[0, 0, 0], [1, 2, 3]], dtype=np.float32), 20, axis=0)
    ring = np.c_[np.cos(np.arange(12) * np.pi / 6), np.sin(np.arange(12) * np.pi / 6), np.zeros(12)]
    return {
        "duplicated": dup,
        "grid": grid,
        "grid_shuffled": grid_shuffled,
        "half_grid": half_grid,
        "identical": same,
        "two_positions": two,
        "ring": ring.astype(np.float32),
        "line": np.c_[np.arange(30), np.zeros(30), np.zeros(30)].astype(np.float32),
    }


@pytest.mark.parametrize("name", sorted(_tie_cases()))
def test_fps_matches_naive_ties(name):
    pts = _tie_cases()[name]
    for k in sorted({1, 2, 5, len(pts) // 2, len(pts)}):
        np.testing.assert_array_equal(farthest_point_sampling(pts, k), farthest_point_sampling_naive(pts, k))


# ------------------------------------------------------------------------------------------
# hand cases with known answers
# ------------------------------------------------------------------------------------------


def test_fps_hand_line_with_tie():
    # x = 0, 1, 4, 9, 10: start 0 -> far end (10) -> 4 -> tie between 1 and 9 (min sq dist 1 each)
    # goes to the lower index (x = 1), then x = 9.
    pts = np.array([[0, 0, 0], [1, 0, 0], [4, 0, 0], [9, 0, 0], [10, 0, 0]], dtype=np.float32)
    expected = [0, 4, 2, 1, 3]
    np.testing.assert_array_equal(farthest_point_sampling(pts, 5), expected)
    np.testing.assert_array_equal(farthest_point_sampling_naive(pts, 5), expected)


def test_fps_hand_even_line():
    # 0..10 on a line: 0, far end 10, middle 5, then ties (2 vs 3, 7 vs 8) go to the lower index.
    pts = np.c_[np.arange(11), np.zeros(11), np.zeros(11)].astype(np.float32)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 5), [0, 10, 5, 2, 7])


def test_fps_hand_square_ties():
    # Unit square corners listed in order (0,0), (1,0), (0,1), (1,1): the opposite corner is
    # farthest, then (1,0) and (0,1) tie -> index 1, then index 2.
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=np.float32)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 4), [0, 3, 1, 2])


def test_fps_uses_xyz_only_and_repeats_index_zero_when_exhausted():
    # Two positions, each duplicated; feature column differs wildly but is ignored.
    pts = np.array([[0, 0, 0, 9], [0, 0, 0, -9], [2, 0, 0, 5], [2, 0, 0, 1e6]], dtype=np.float32)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 4), [0, 2, 0, 0])
    same = np.zeros((5, 3), dtype=np.float32)
    np.testing.assert_array_equal(farthest_point_sampling(same, 5), [0, 0, 0, 0, 0])


def test_fps_coordinates_rounded_to_float32_first():
    # 1 + 1e-9 is 1.0 in float32: the two points coincide, so the third pick is index 0 again.
    pts = np.array([[0, 0, 0], [1.0, 0, 0], [1.0 + 1e-9, 0, 0]], dtype=np.float64)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 3), [0, 1, 0])


def test_fps_all_points():
    rng = np.random.default_rng(3)
    pts = _cloud(rng, 64, "normal")
    idx = farthest_point_sampling(pts, 64)
    np.testing.assert_array_equal(np.sort(idx), np.arange(64))


# ------------------------------------------------------------------------------------------
# packed batches and the fixed-size resampler
# ------------------------------------------------------------------------------------------


def test_packed_matches_one_at_a_time():
    rng = np.random.default_rng(11)
    sizes = np.r_[rng.integers(32, 700, size=37), [32, 33, 1000]]
    pts, off = _packed(rng, sizes)
    for k in (1, 32):
        out = farthest_point_sampling_packed(pts, off, k)
        assert out.shape == (len(sizes), k) and out.dtype == np.int64
        for b in range(len(sizes)):
            crop = pts[off[b]:off[b + 1]]
            np.testing.assert_array_equal(out[b], farthest_point_sampling_naive(crop, k))
            np.testing.assert_array_equal(out[b], farthest_point_sampling(crop, k))


def test_packed_sorted_sizes_and_single_crop():
    rng = np.random.default_rng(12)
    sizes = np.sort(rng.integers(256, 1200, size=9))[::-1]
    pts, off = _packed(rng, sizes, "clustered")
    out = farthest_point_sampling_packed(pts, off, 256)
    for b in range(len(sizes)):
        np.testing.assert_array_equal(out[b], farthest_point_sampling_naive(pts[off[b]:off[b + 1]], 256))
    one = farthest_point_sampling_packed(pts[:sizes[0]], [0, sizes[0]], 256)
    np.testing.assert_array_equal(one[0], out[0])


def test_packed_empty_batch():
    pts = np.zeros((0, 3), dtype=np.float32)
    assert farthest_point_sampling_packed(pts, [0], 5).shape == (0, 5)
    assert fixed_size_indices(pts, [0], 7).shape == (0, 7)
    assert fixed_size_indices_naive(pts, [0], 7).shape == (0, 7)


def test_fixed_size_mixed_batch_matches_naive_and_spec():
    rng = np.random.default_rng(13)
    sizes = np.r_[[0, 1, 2, 3, 255, 256, 257, 0, 0, 1000], rng.integers(0, 600, size=40), [0]]
    pts, off = _packed(rng, sizes)
    out = fixed_size_indices(pts, off)
    assert out.shape == (len(sizes), 256) and out.dtype == np.int64
    np.testing.assert_array_equal(out, fixed_size_indices_naive(pts, off))
    for b, n in enumerate(sizes):
        crop = pts[off[b]:off[b + 1]]
        if n == 0:
            assert np.all(out[b] == -1)
        elif n <= 256:
            np.testing.assert_array_equal(out[b], np.arange(256) % n)
        else:
            np.testing.assert_array_equal(out[b], farthest_point_sampling(crop, 256))
            assert len(np.unique(out[b])) == 256


def test_fixed_size_other_sizes_and_ties():
    cases = _tie_cases()
    crops = [cases["grid"], cases["identical"], cases["duplicated"], cases["two_positions"]]
    pts = np.concatenate(crops)
    off = np.r_[0, np.cumsum([len(c) for c in crops])]
    for size in (1, 2, 17, 50, 216, 300):
        np.testing.assert_array_equal(fixed_size_indices(pts, off, size), fixed_size_indices_naive(pts, off, size))
    np.testing.assert_array_equal(fixed_size_indices(pts, off, 1), np.zeros((4, 1)))


# ------------------------------------------------------------------------------------------
# the private numba kernel, called from another numba function (the descriptor's use)
# ------------------------------------------------------------------------------------------


@numba.njit
def _call_kernel_from_numba(xyz, k):
    n = xyz.shape[0]
    xs = np.empty(n, np.float32)
    ys = np.empty(n, np.float32)
    zs = np.empty(n, np.float32)
    for i in range(n):
        xs[i] = xyz[i, 0]
        ys[i] = xyz[i, 1]
        zs[i] = xyz[i, 2]
    out = np.full(k + 3, -7, np.int64)  # longer than needed: the tail must stay untouched
    work = np.empty(n + 5, np.float32)  # longer than needed
    _fps_kernel(xs, ys, zs, k, out, work)
    return out


def test_private_kernel_contract():
    rng = np.random.default_rng(21)
    xyz = _cloud(rng, 300, "wide")
    out = _call_kernel_from_numba(xyz, 128)
    np.testing.assert_array_equal(out[:128], farthest_point_sampling_naive(xyz, 128))
    np.testing.assert_array_equal(out[128:], [-7, -7, -7])
    # strided coordinate views work too (only min_d must be contiguous)
    out2 = np.empty(128, np.int64)
    _fps_kernel(xyz[:, 0], xyz[:, 1], xyz[:, 2], 128, out2, np.empty(300, np.float32))
    np.testing.assert_array_equal(out2, out[:128])


def test_private_kernel_min_d_bitwise():
    # The running minimum itself must match numpy's float32 arithmetic bit for bit: this catches
    # an FMA contraction or a reordered sum even where no pick happens to flip.
    for seed in range(20):
        rng = np.random.default_rng(500 + seed)
        n = int(rng.integers(2, 700))
        pts = (rng.normal(size=(n, 3)) * rng.uniform(0.1, 30.0)).astype(np.float32)
        k = int(rng.integers(1, min(n, 64) + 1))
        out = np.empty(k, np.int64)
        min_d = np.empty(n, np.float32)
        _fps_kernel(pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), k, out, min_d)
        ref = np.full(n, np.inf, np.float32)
        for last in out[:-1]:
            d = pts - pts[last]
            ref = np.minimum(ref, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        np.testing.assert_array_equal(min_d.view(np.int32), ref.view(np.int32))
        np.testing.assert_array_equal(out, farthest_point_sampling_naive(pts, k))


# ------------------------------------------------------------------------------------------
# input kinds, no mutation, errors
# ------------------------------------------------------------------------------------------


def test_inputs_not_modified_and_readonly_accepted():
    rng = np.random.default_rng(31)
    sizes = np.array([300, 0, 10, 256])
    pts, off = _packed(rng, sizes)
    pts_copy, off_copy = pts.copy(), off.copy()
    pts.setflags(write=False)
    off.setflags(write=False)
    farthest_point_sampling(pts, 50)
    farthest_point_sampling_naive(pts, 50)
    farthest_point_sampling_packed(pts[:300], off[:2], 50)
    fixed_size_indices(pts, off)
    fixed_size_indices_naive(pts, off)
    np.testing.assert_array_equal(pts, pts_copy)
    np.testing.assert_array_equal(off, off_copy)


def test_dtypes_and_layouts():
    rng = np.random.default_rng(32)
    pts = _cloud(rng, 600, "normal", c=2)
    ref = farthest_point_sampling_naive(pts, 100)
    np.testing.assert_array_equal(farthest_point_sampling(pts.astype(np.float64), 100), ref)
    np.testing.assert_array_equal(farthest_point_sampling(np.asfortranarray(pts), 100), ref)
    np.testing.assert_array_equal(farthest_point_sampling(pts[:, :3], 100), ref)
    strided = np.repeat(pts, 2, axis=0)[::2]
    np.testing.assert_array_equal(farthest_point_sampling(strided, 100), ref)
    ints = np.arange(30).reshape(10, 3)
    np.testing.assert_array_equal(farthest_point_sampling(ints, 3), [0, 9, 4])
    np.testing.assert_array_equal(farthest_point_sampling(pts, np.int32(100)), ref)
    off = np.array([0, 300, 600], dtype=np.int32)
    np.testing.assert_array_equal(fixed_size_indices(pts, off, 100), fixed_size_indices_naive(pts, [0, 300, 600], 100))


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(33)
    sizes = np.array([400, 0, 5, 300])
    pts, off = _packed(rng, sizes)
    tp, toff = torch.from_numpy(pts.copy()), torch.from_numpy(off.copy())
    r = farthest_point_sampling(tp, 64)
    assert isinstance(r, torch.Tensor) and r.dtype == torch.int64 and r.device == tp.device
    np.testing.assert_array_equal(r.numpy(), farthest_point_sampling(pts, 64))
    r = fixed_size_indices(tp, toff, 256)
    assert isinstance(r, torch.Tensor) and r.dtype == torch.int64 and r.shape == (4, 256)
    np.testing.assert_array_equal(r.numpy(), fixed_size_indices(pts, off, 256))
    r = farthest_point_sampling_packed(tp[:400], torch.tensor([0, 100, 400]), 64)
    assert isinstance(r, torch.Tensor) and r.shape == (2, 64)
    r = farthest_point_sampling_naive(tp, 64)
    assert isinstance(r, torch.Tensor)
    np.testing.assert_array_equal(tp.numpy(), pts)


_P = np.zeros((10, 3), dtype=np.float32)


@pytest.mark.parametrize(
    "fn, args, exc, match",
    [
        (farthest_point_sampling, (_P, 0), ValueError, "n_samples"),
        (farthest_point_sampling, (_P, 11), ValueError, "n_samples"),
        (farthest_point_sampling, (_P, 3.0), TypeError, "n_samples"),
        (farthest_point_sampling, (_P, True), TypeError, "n_samples"),
        (farthest_point_sampling, (np.zeros((0, 3)), 1), ValueError, "n_samples"),
        (farthest_point_sampling, (np.zeros((10, 2)), 1), ValueError, "points"),
        (farthest_point_sampling, (np.zeros(30), 1), ValueError, "points"),
        (farthest_point_sampling, (np.zeros((2, 5, 3)), 1), ValueError, "points"),
        (farthest_point_sampling, (np.array([[0, 0, np.nan]] * 3), 1), ValueError, "points"),
        (farthest_point_sampling, (np.array([[0, np.inf, 0]] * 3), 1), ValueError, "points"),
        (farthest_point_sampling, (np.array([["a", "b", "c"]]), 1), TypeError, "points"),
        (farthest_point_sampling, ("points", 1), TypeError, "points"),
        (farthest_point_sampling_naive, (_P, 11), ValueError, "n_samples"),
        (farthest_point_sampling_packed, (_P, [0, 4, 10], 5), ValueError, "crop 0 with 4 points"),
        (farthest_point_sampling_packed, (_P, [0, 4, 10], 0), ValueError, "n_samples"),
        (farthest_point_sampling_packed, (_P, [1, 4, 10], 1), ValueError, r"offsets\[0\]"),
        (farthest_point_sampling_packed, (_P, [0, 4, 9], 1), ValueError, r"offsets\[-1\]"),
        (farthest_point_sampling_packed, (_P, [0, 6, 4, 10], 1), ValueError, "non-decreasing"),
        (farthest_point_sampling_packed, (_P, [], 1), ValueError, "offsets"),
        (farthest_point_sampling_packed, (_P, [[0, 10]], 1), ValueError, "offsets"),
        (farthest_point_sampling_packed, (_P, [0, 4.5, 10], 1), TypeError, "offsets"),
        (fixed_size_indices, (_P, [0, 10], 0), ValueError, "size"),
        (fixed_size_indices, (_P, [0, 10], 2.5), TypeError, "size"),
        (fixed_size_indices, (_P, [0, 11]), ValueError, "offsets"),
        (fixed_size_indices, (_P, [0, -1, 10]), ValueError, "non-decreasing"),
        (fixed_size_indices_naive, (_P, [0, 11]), ValueError, "offsets"),
    ],
)
def test_bad_inputs(fn, args, exc, match):
    with pytest.raises(exc, match=match):
        fn(*args)


# ------------------------------------------------------------------------------------------
# properties (hypothesis): only what holds exactly in float32
# ------------------------------------------------------------------------------------------

# Integer coordinates in [-500, 500]: every difference, square and sum stays below 2**24, so all
# float32 arithmetic is exact and lattice isometries preserve every distance (ties included).
_lattice = st.lists(st.tuples(*[st.integers(-500, 500)] * 3), min_size=1, max_size=60).map(
    lambda rows: np.array(rows, dtype=np.float32).reshape(-1, 3)
)
# Multiples of 1/1024 (exact in float32, no underflow of squares): arithmetic rounds for real,
# but flipping an axis's sign, swapping x and y (a + b == b + a) and scaling by 2 are exact.
_dyadic = st.lists(st.tuples(*[st.integers(-2 ** 20, 2 ** 20)] * 3), min_size=1, max_size=60).map(
    lambda rows: (np.array(rows, dtype=np.float64).reshape(-1, 3) / 1024.0).astype(np.float32)
)


@settings(max_examples=60, deadline=None)
@given(pts=_lattice, data=st.data())
def test_property_lattice(pts, data):
    n = len(pts)
    k = data.draw(st.integers(1, n))
    idx = farthest_point_sampling(pts, k)
    np.testing.assert_array_equal(idx, farthest_point_sampling_naive(pts, k))
    assert idx[0] == 0 and idx.min() >= 0 and idx.max() < n
    # distinct positions are picked until none is left, then index 0 repeats
    n_distinct = len(np.unique(pts, axis=0))
    m = min(k, n_distinct)
    assert len(np.unique(pts[idx[:m]], axis=0)) == m
    assert np.all(idx[m:] == 0)
    # prefix property
    np.testing.assert_array_equal(farthest_point_sampling(pts, max(1, k // 2)), idx[: max(1, k // 2)])
    # exact lattice isometry: signed axis permutation + integer translation
    perm = data.draw(st.permutations([0, 1, 2]))
    signs = np.array(data.draw(st.lists(st.sampled_from([-1, 1]), min_size=3, max_size=3)), dtype=np.float32)
    shift = np.array(data.draw(st.tuples(*[st.integers(-500, 500)] * 3)), dtype=np.float32)
    moved = pts[:, perm] * signs + shift
    np.testing.assert_array_equal(farthest_point_sampling(moved, k), idx)


@settings(max_examples=60, deadline=None)
@given(pts=_dyadic, data=st.data())
def test_property_exact_symmetries(pts, data):
    n = len(pts)
    k = data.draw(st.integers(1, n))
    idx = farthest_point_sampling(pts, k)
    np.testing.assert_array_equal(idx, farthest_point_sampling_naive(pts, k))
    # 90-degree rotations about z, mirrors, z flip and scaling by 2 keep every float32 distance
    # (up to the exact factor 4 for the scaling), so the picks are identical.
    rot90 = np.c_[-pts[:, 1], pts[:, 0], pts[:, 2]]
    mirror = pts * np.array([1, -1, -1], dtype=np.float32)
    for variant in (rot90, mirror, pts * np.float32(2.0)):
        np.testing.assert_array_equal(farthest_point_sampling(variant, k), idx)
    # feature columns never matter
    feats = np.c_[pts, np.arange(n, dtype=np.float32)[::-1]]
    np.testing.assert_array_equal(farthest_point_sampling(feats, k), idx)


@settings(max_examples=30, deadline=None)
@given(sizes=st.lists(st.integers(0, 40), min_size=0, max_size=12), size=st.integers(1, 24),
       seed=st.integers(0, 2 ** 31 - 1))
def test_property_fixed_size(sizes, size, seed):
    rng = np.random.default_rng(seed)
    off = np.r_[0, np.cumsum(np.asarray(sizes, dtype=np.int64))].astype(np.int64)
    pts = np.round(rng.normal(size=(int(off[-1]), 3)), 1).astype(np.float32)  # rounded: ties
    out = fixed_size_indices(pts, off, size)
    np.testing.assert_array_equal(out, fixed_size_indices_naive(pts, off, size))
    for b, n in enumerate(sizes):
        if n == 0:
            assert np.all(out[b] == -1)
        else:
            assert out[b, 0] == 0 and out[b].min() >= 0 and out[b].max() < n
    big = [b for b, n in enumerate(sizes) if n > size]  # n == size is arange, not FPS order
    if big:
        sub_off = np.r_[0, np.cumsum([sizes[b] for b in big])]
        sub = np.concatenate([pts[off[b]:off[b + 1]] for b in big])
        packed = farthest_point_sampling_packed(sub, sub_off, size)
        np.testing.assert_array_equal(packed, out[big])


# ------------------------------------------------------------------------------------------
# cross-check against an independent implementation
# ------------------------------------------------------------------------------------------


def test_agrees_with_fpsample_without_ties():
    import fpsample  # the test extra (pyproject.toml): a missing install fails here, it is not skipped
    # Random float data has no exact ties, so fpsample's last-max tie rule cannot differ here.
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        pts = rng.normal(size=(1000, 3)).astype(np.float32)
        ref = np.asarray(fpsample.fps_sampling(pts, 256, start_idx=0), dtype=np.int64)
        np.testing.assert_array_equal(farthest_point_sampling(pts, 256), ref)
