"""Descriptor speed (method.md §2.2): objects/s of the fused numba kernel, the chunked torch path
(CPU) and the literal numpy reference, in the same run, with medians and ratios; plus
``encode_crops`` on a 150k-point scan with 30 boxes.

    .venv/bin/python benchmarks/bench_descriptor.py [--objects 2000] [--repeats 3]

The arithmetic floor is ~30-80 MFLOP per object (notes/performance.md), i.e. roughly 1-3k
objects/s on two cores; the goal is numba >= 50x the reference.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from simfuse.descriptor import DescriptorConfig, encode, encode_crops, encode_naive


def car_like(rng: np.random.Generator, b: int, n: int = 256) -> np.ndarray:
    """(b, n, 3) float32: points on three faces of car-sized boxes of random size, noisy."""
    out = np.empty((b, n, 3), np.float32)
    for i in range(b):
        half = rng.uniform([1.6, 0.7, 0.6], [2.6, 1.0, 0.9])
        face = rng.integers(0, 3, n)
        u = rng.uniform(-1, 1, (n, 3)) * half
        u[face == 0, 1] = -half[1]
        u[face == 1, 0] = -half[0]
        u[face == 2, 2] = half[2]
        out[i] = u + rng.normal(0, 0.02, (n, 3))
    return out


def median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def scan_with_boxes(rng: np.random.Generator, n_points: int = 150_000, n_boxes: int = 30):
    """A synthetic scan: 30 car boxes with 20-3000 points each (some sparse), the rest clutter."""
    boxes = np.zeros((n_boxes, 7))
    boxes[:, 0] = rng.uniform(-50, 50, n_boxes)
    boxes[:, 1] = rng.uniform(-50, 50, n_boxes)
    boxes[:, 2] = -1.0
    boxes[:, 3:6] = [4.2, 1.8, 1.6]
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n_boxes)
    parts = []
    for b in boxes:
        k = int(rng.choice([20, 150, 600, 3000]))
        loc = rng.uniform(-0.5, 0.5, (k, 3)) * b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        parts.append(np.stack([loc[:, 0] * c - loc[:, 1] * s + b[0], loc[:, 0] * s + loc[:, 1] * c + b[1],
                               loc[:, 2] + b[2]], 1))
    n_rest = n_points - sum(len(p) for p in parts)
    parts.append(rng.uniform([-70, -70, -2.5], [70, 70, 3], (n_rest, 3)))
    pts = np.concatenate(parts)
    pts = pts[rng.permutation(len(pts))]
    return np.concatenate([pts, rng.uniform(0, 1, (len(pts), 1))], 1).astype(np.float32), boxes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=2000, help="batch size for the numba path")
    ap.add_argument("--torch-objects", type=int, default=128, help="batch size for the torch path")
    ap.add_argument("--naive-objects", type=int, default=6, help="objects for the reference")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    cfg = DescriptorConfig()
    pts = car_like(rng, args.objects)
    print(f"numba threads {numba.get_num_threads()}, torch threads {torch.get_num_threads()}, "
          f"config dim {cfg.dim}, {cfg.n_points} points/object")

    t0 = time.perf_counter()
    encode(pts[:2])  # compile or load the cache
    print(f"numba first call (compile/cache load): {time.perf_counter() - t0:.2f} s")
    t_numba = median_time(lambda: encode(pts), args.repeats) / args.objects
    numba.set_num_threads(1)
    sub = pts[:max(200, args.objects // 4)]
    t_numba1 = median_time(lambda: encode(sub), args.repeats) / len(sub)
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)

    x = torch.from_numpy(pts[:args.torch_objects])
    encode(x[:2], backend="torch")
    t_torch = {}
    for chunk in (8, 16, 32, 64):
        t_torch[chunk] = median_time(lambda: encode(x, backend="torch", _chunk=chunk), args.repeats) / len(x)

    naive_pts = pts[:args.naive_objects]
    t_naive = median_time(lambda: encode_naive(naive_pts), max(1, args.repeats - 1)) / len(naive_pts)

    print(f"\n{'path':34s} {'ms/object':>10s} {'objects/s':>10s} {'x naive':>9s}")
    rows = [(f"numba fused, {numba.get_num_threads()} threads, B={args.objects}", t_numba),
            ("numba fused, 1 thread", t_numba1)]
    rows += [(f"torch CPU, 2 threads, chunk {c}", t) for c, t in t_torch.items()]
    rows += [("numpy literal reference (naive)", t_naive)]
    for name, t in rows:
        print(f"{name:34s} {t * 1e3:10.3f} {1 / t:10.1f} {t_naive / t:9.1f}")
    print(f"\nnumba vs naive: {t_naive / t_numba:.1f}x (goal >= 50x); numba {1 / t_numba:.0f} objects/s vs "
          f"the ~1-3k objects/s arithmetic floor on two cores; best torch chunk "
          f"{min(t_torch, key=t_torch.get)}: numba {min(t_torch.values()) / t_numba:.1f}x faster")

    scan, boxes = scan_with_boxes(rng)
    encode_crops(scan, boxes)
    t_crops = median_time(lambda: encode_crops(scan, boxes), args.repeats + 2)
    res = encode_crops(scan, boxes)
    print(f"\nencode_crops: {len(scan)} points, {len(boxes)} boxes ({int(res.valid.sum())} valid, "
          f"crop sizes {int(res.n_points.min())}-{int(res.n_points.max())}): {t_crops * 1e3:.1f} ms "
          f"median ({t_crops / len(boxes) * 1e3:.2f} ms/box)")


if __name__ == "__main__":
    main()
