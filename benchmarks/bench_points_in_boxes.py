"""Points in oriented boxes: numba kernels vs numpy baselines (method.md §1 in-box test).

150k points spread over +-50 m like a LiDAR scan, 40 car-sized boxes; seeded. Prints the median
time (ms) of each implementation (the simfuse ones through their public function, validation
included) and the ratios against each baseline. Every baseline is checked bit-for-bit first.

- numpy broadcasting (``*_naive``): one (M, N) float64 temporary per step, deliberately simple;
- numpy, one box at a time: the same half-space test on (N,) vectors, no M x N temporaries;
- cKDTree (scipy): a tree of the scan, each box tests only the points within its half-diagonal of
  its centre -- the strongest practical baseline we know; timed with and without the tree build
  (a tree is worth building only if the scan is queried again).

    .venv/bin/python benchmarks/bench_points_in_boxes.py
"""

from __future__ import annotations


import numpy as np
from _timing import median_ms
from scipy.spatial import cKDTree  # benchmarks/_timing.py (scripts run from this folder)

from simfuse.boxes import (
    points_in_boxes,
    points_in_boxes_mask,
    points_in_boxes_mask_naive,
    points_in_boxes_naive,
)


def make_scene(n_points: int = 150_000, n_boxes: int = 40, seed: int = 0):
    rng = np.random.default_rng(seed)
    # scan-like: range uniform in [1, 50] m (denser near the sensor), full azimuth, ground-ish z
    r = rng.uniform(1.0, 50.0, n_points)
    az = rng.uniform(-np.pi, np.pi, n_points)
    points = np.stack(
        [r * np.cos(az), r * np.sin(az), rng.uniform(-2.0, 1.5, n_points), rng.uniform(0, 1, n_points)],
        axis=1,
    ).astype(np.float32)
    br = rng.uniform(5.0, 45.0, n_boxes)
    baz = rng.uniform(-np.pi, np.pi, n_boxes)
    boxes = np.stack(
        [
            br * np.cos(baz), br * np.sin(baz), rng.uniform(-1.2, -0.6, n_boxes),
            rng.uniform(3.5, 5.0, n_boxes), rng.uniform(1.6, 2.1, n_boxes), rng.uniform(1.4, 1.9, n_boxes),
            rng.uniform(-np.pi, np.pi, n_boxes),
        ],
        axis=1,
    )
    return points, boxes


def _local_test(x, y, z, box):
    """The in-box test of one box on (K,) float64 coordinates, the kernels' arithmetic."""
    c, s = np.cos(box[6]), np.sin(box[6])
    ddx, ddy = x - box[0], y - box[1]
    return ((np.abs(ddx * c + ddy * s) <= 0.5 * box[3]) & (np.abs(ddy * c - ddx * s) <= 0.5 * box[4])
            & (np.abs(z - box[2]) <= 0.5 * box[5]))


def mask_per_box(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M, N) bool, one box at a time on (N,) vectors."""
    p = points[:, :3].astype(np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return np.stack([_local_test(x, y, z, b) for b in boxes]) if boxes.shape[0] else np.zeros((0, p.shape[0]), bool)


def mask_kdtree(points: np.ndarray, boxes: np.ndarray, tree=None) -> np.ndarray:
    """(M, N) bool, each box testing only the tree's points within its half-diagonal (+1 mm)."""
    p = points[:, :3].astype(np.float64)
    tree = cKDTree(p) if tree is None else tree
    radius = 0.5 * np.linalg.norm(boxes[:, 3:6], axis=1) + 1e-3
    mask = np.zeros((boxes.shape[0], p.shape[0]), bool)
    for j, cand in enumerate(tree.query_ball_point(boxes[:, :3], radius)):
        cand = np.asarray(cand, np.int64)
        if cand.size:
            q = p[cand]
            mask[j, cand[_local_test(q[:, 0], q[:, 1], q[:, 2], boxes[j])]] = True
    return mask


def index_from_mask(mask: np.ndarray) -> np.ndarray:
    idx = np.full(mask.shape[1], -1, np.int64)
    hit = mask.any(axis=0)
    idx[hit] = np.argmax(mask[:, hit], axis=0)
    return idx


def main() -> None:
    points, boxes = make_scene()
    # warm-up (numba compile / cache load) and a correctness cross-check
    idx = points_in_boxes(points, boxes)
    mask = points_in_boxes_mask(points, boxes)
    assert np.array_equal(idx, points_in_boxes_naive(points, boxes))
    assert np.array_equal(mask, points_in_boxes_mask_naive(points, boxes))
    print(f"{points.shape[0]} points x {boxes.shape[0]} boxes, {int((idx >= 0).sum())} points inside a box")

    assert np.array_equal(mask, mask_per_box(points, boxes))
    assert np.array_equal(mask, mask_kdtree(points, boxes))
    assert np.array_equal(idx, index_from_mask(mask_kdtree(points, boxes)))
    tree = cKDTree(points[:, :3].astype(np.float64))

    naive = median_ms(lambda: points_in_boxes_naive(points, boxes), 7)
    naive_mask = median_ms(lambda: points_in_boxes_mask_naive(points, boxes), 7)
    per_box = median_ms(lambda: mask_per_box(points, boxes), 11)
    kd_build = median_ms(lambda: mask_kdtree(points, boxes), 11)
    kd_query = median_ms(lambda: mask_kdtree(points, boxes, tree), 21)
    kd_index = median_ms(lambda: index_from_mask(mask_kdtree(points, boxes)), 11)
    fast = median_ms(lambda: points_in_boxes(points, boxes), 51)
    fast_mask = median_ms(lambda: points_in_boxes_mask(points, boxes), 51)
    print(f"{'implementation':<46}{'median ms':>11}{'time / numba':>17}")
    for name, t, ref in [
        ("numpy broadcasting, index (naive)", naive, fast),
        ("numpy broadcasting, mask (naive)", naive_mask, fast_mask),
        ("numpy one box at a time, mask", per_box, fast_mask),
        ("cKDTree incl. build, mask", kd_build, fast_mask),
        ("cKDTree incl. build, index", kd_index, fast),
        ("cKDTree, tree prebuilt, mask", kd_query, fast_mask),
        ("numba, index (points_in_boxes)", fast, fast),
        ("numba, mask (points_in_boxes_mask)", fast_mask, fast_mask),
    ]:
        print(f"{name:<46}{t:>11.2f}{t / ref:>16.1f}x")
    print("(time / numba: the baseline's time over the numba kernel's, same output form; > 1 means numba is faster)")
    print(f"index form vs naive index: {naive / fast:.1f}x (goal >= 20x); mask form vs naive mask: "
          f"{naive_mask / fast_mask:.1f}x; vs the strongest practical baseline (cKDTree incl. build, mask): "
          f"{kd_build / fast_mask:.1f}x, with the tree prebuilt {kd_query / fast_mask:.1f}x")


if __name__ == "__main__":
    main()
