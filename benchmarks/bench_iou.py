"""Rotated-box IoU: numba kernels vs the pure-Python reference and vs shapely 2.

Pseudo-label-like boxes: 200 car-sized boxes in a 100 m x 100 m area (many disjoint pairs, some
overlapping), seeded. Prints the median time of ``iou_bev`` / ``iou_3d`` on 200 x 200 pairs beside
three baselines, each checked against the kernel first:

- the pure-Python reference (``*_naive``, 100 x 100 pairs, scaled per pair): deliberately weak, the
  correctness reference, not a practical alternative;
- shapely 2, vectorised: polygons once, ``shapely.intersection`` of all M x M pairs in one call
  (GEOS in C, no Python loop); 3D multiplies by the z overlap;
- shapely 2 with an STRtree: only the pairs whose polygons intersect are clipped, the strongest
  practical baseline we know for sparse scenes (most pairs are far apart).

    .venv/bin/python benchmarks/bench_iou.py
"""

from __future__ import annotations


import numpy as np
import shapely
from _timing import median_ms  # benchmarks/_timing.py (scripts run from this folder)

from simfuse.boxes import box_corners, iou_3d, iou_3d_naive, iou_bev, iou_bev_naive


def make_boxes(m: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-50, 50, (m // 2, 2))
    centres = np.concatenate([centres, centres + rng.normal(0, 1.0, centres.shape)])  # near-duplicates
    return np.column_stack([
        centres, rng.uniform(-1.2, -0.6, m),
        rng.uniform(3.5, 5.0, m), rng.uniform(1.6, 2.1, m), rng.uniform(1.4, 1.9, m),
        rng.uniform(-np.pi, np.pi, m),
    ])


def _polygons(b: np.ndarray) -> np.ndarray:
    return shapely.polygons(np.asarray(box_corners(b))[:, :4, :2])


def _z_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lo = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    hi = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    return np.clip(hi - lo, 0.0, None)


def _iou(inter: np.ndarray, a_area: np.ndarray, b_area: np.ndarray) -> np.ndarray:
    union = a_area[:, None] + b_area[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def shapely_all_pairs(a: np.ndarray, b: np.ndarray, kind: str) -> np.ndarray:
    """IoU of every pair with one vectorised ``shapely.intersection`` call."""
    pa, pb = _polygons(a), _polygons(b)
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    if kind == "bev":
        return _iou(inter, shapely.area(pa), shapely.area(pb))
    return _iou(inter * _z_overlap(a, b), a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def shapely_strtree(a: np.ndarray, b: np.ndarray, kind: str) -> np.ndarray:
    """IoU with an STRtree: only polygon pairs that intersect are clipped (vectorised over them)."""
    pa, pb = _polygons(a), _polygons(b)
    i, j = shapely.STRtree(pb).query(pa, predicate="intersects")
    inter = np.zeros((a.shape[0], b.shape[0]))
    inter[i, j] = shapely.area(shapely.intersection(pa[i], pb[j]))
    if kind == "bev":
        return _iou(inter, shapely.area(pa), shapely.area(pb))
    return _iou(inter * _z_overlap(a, b), a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def main() -> None:
    boxes = make_boxes(200)
    small = boxes[::2]
    np.testing.assert_allclose(iou_bev(small, small), iou_bev_naive(small, small), atol=1e-9)
    np.testing.assert_allclose(iou_3d(small, small), iou_3d_naive(small, small), atol=1e-9)
    for kind, fast in (("bev", iou_bev), ("3d", iou_3d)):
        ref = np.asarray(fast(boxes, boxes))
        np.testing.assert_allclose(shapely_all_pairs(boxes, boxes, kind), ref, atol=1e-9)
        np.testing.assert_allclose(shapely_strtree(boxes, boxes, kind), ref, atol=1e-9)
    n_big, n_small = boxes.shape[0] ** 2, small.shape[0] ** 2
    print(f"{n_big} pairs (fast, shapely), {n_small} pairs (naive); "
          f"{int((iou_bev(boxes, boxes) > 0).sum())} overlapping pairs of {n_big}; shapely {shapely.__version__}")
    print(f"{'implementation':<34}{'median ms':>12}{'us / pair':>12}{'time / numba':>17}")
    for kind, fast, naive in (("bev", iou_bev, iou_bev_naive), ("3d", iou_3d, iou_3d_naive)):
        rows = [
            (f"iou_{kind}_naive (pure Python)", median_ms(lambda: naive(small, small), 3), n_small),
            (f"shapely, all pairs ({kind})", median_ms(lambda: shapely_all_pairs(boxes, boxes, kind), 7), n_big),
            (f"shapely + STRtree ({kind})", median_ms(lambda: shapely_strtree(boxes, boxes, kind), 11), n_big),
            (f"iou_{kind} (numba)", median_ms(lambda: fast(boxes, boxes), 21), n_big),
        ]
        per_fast = 1e3 * rows[-1][1] / rows[-1][2]
        for name, t, n in rows:
            per = 1e3 * t / n
            print(f"{name:<34}{t:>12.2f}{per:>12.3f}{per / per_fast:>16.1f}x")
    print("(time / numba: the row's time per pair over the numba kernel's; > 1 means numba is faster)")
    print("(the pure-Python row is the correctness reference, deliberately weak; the STRtree row is the "
          "strongest practical baseline)")


if __name__ == "__main__":
    main()
