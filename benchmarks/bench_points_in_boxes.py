"""Points in oriented boxes: numba kernels vs numpy broadcasting (method.md §1 in-box test).

150k points spread over +-50 m like a LiDAR scan, 40 car-sized boxes; seeded. Prints the median
time (ms) of each implementation through its public function (validation included) and the
ratios against the numpy broadcasting baseline.

    .venv/bin/python benchmarks/bench_points_in_boxes.py
"""

from __future__ import annotations


import numpy as np
from _timing import median_ms  # benchmarks/_timing.py (scripts run from this folder)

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


def main() -> None:
    points, boxes = make_scene()
    # warm-up (numba compile / cache load) and a correctness cross-check
    idx = points_in_boxes(points, boxes)
    mask = points_in_boxes_mask(points, boxes)
    assert np.array_equal(idx, points_in_boxes_naive(points, boxes))
    assert np.array_equal(mask, points_in_boxes_mask_naive(points, boxes))
    print(f"{points.shape[0]} points x {boxes.shape[0]} boxes, {int((idx >= 0).sum())} points inside a box")

    naive = median_ms(lambda: points_in_boxes_naive(points, boxes), 7)
    naive_mask = median_ms(lambda: points_in_boxes_mask_naive(points, boxes), 7)
    fast = median_ms(lambda: points_in_boxes(points, boxes), 51)
    fast_mask = median_ms(lambda: points_in_boxes_mask(points, boxes), 51)
    print(f"{'implementation':<40}{'median ms':>12}{'vs naive index':>16}")
    for name, t in [
        ("numpy broadcasting, index (naive)", naive),
        ("numpy broadcasting, mask (naive)", naive_mask),
        ("numba, index (points_in_boxes)", fast),
        ("numba, mask (points_in_boxes_mask)", fast_mask),
    ]:
        print(f"{name:<40}{t:>12.2f}{naive / t:>15.1f}x")
    print(f"index form speed-up vs naive index: {naive / fast:.1f}x (goal >= 20x); "
          f"mask form vs naive mask: {naive_mask / fast_mask:.1f}x")


if __name__ == "__main__":
    main()
