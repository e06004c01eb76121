"""Rotated-box IoU: numba kernels vs the pure-Python reference.

Pseudo-label-like boxes: 200 car-sized boxes in a 100 m x 100 m area (many disjoint pairs, some
overlapping), seeded. Prints the median time (ms) of ``iou_bev`` / ``iou_3d`` on 200 x 200 pairs,
and of the naive reference on 100 x 100 pairs (scaled per pair), with the ratio.

    .venv/bin/python benchmarks/bench_iou.py
"""

from __future__ import annotations


import numpy as np
from _timing import median_ms  # benchmarks/_timing.py (scripts run from this folder)

from simfuse.boxes import iou_3d, iou_3d_naive, iou_bev, iou_bev_naive


def make_boxes(m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-50, 50, (m // 2, 2))
    centres = np.concatenate([centres, centres + rng.normal(0, 1.0, centres.shape)])  # near-duplicates
    return np.column_stack([
        centres, rng.uniform(-1.2, -0.6, m),
        rng.uniform(3.5, 5.0, m), rng.uniform(1.6, 2.1, m), rng.uniform(1.4, 1.9, m),
        rng.uniform(-np.pi, np.pi, m),
    ])


def main() -> None:
    boxes = make_boxes(200)
    small = boxes[::2]
    np.testing.assert_allclose(iou_bev(small, small), iou_bev_naive(small, small), atol=1e-9)
    np.testing.assert_allclose(iou_3d(small, small), iou_3d_naive(small, small), atol=1e-9)
    iou_bev(boxes, boxes)
    iou_3d(boxes, boxes)
    n_big, n_small = boxes.shape[0] ** 2, small.shape[0] ** 2
    print(f"{n_big} pairs (fast), {n_small} pairs (naive); "
          f"{int((iou_bev(boxes, boxes) > 0).sum())} overlapping pairs of {n_big}")
    print(f"{'implementation':<28}{'median ms':>12}{'us / pair':>12}{'ratio':>10}")
    rows = []
    for name, fn, b, rep in [
        ("iou_bev_naive", iou_bev_naive, small, 3),
        ("iou_bev (numba)", iou_bev, boxes, 21),
        ("iou_3d_naive", iou_3d_naive, small, 3),
        ("iou_3d (numba)", iou_3d, boxes, 21),
    ]:
        t = median_ms(lambda: fn(b, b), rep)
        rows.append((name, t, 1e3 * t / b.shape[0] ** 2))
    for i, (name, t, per) in enumerate(rows):
        base = rows[i - i % 2][2]
        print(f"{name:<28}{t:>12.2f}{per:>12.3f}{base / per:>9.0f}x")


if __name__ == "__main__":
    main()
