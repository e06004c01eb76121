"""Benchmark: farthest-point sampling (simfuse.sampling, method.md §2.1).

Goal (issue): FPS within 2x of fpsample's exact (vanilla) FPS for 1,000-5,000-point crops.

1. 256 of {300, 1k, 5k, 20k} points, one crop per call: simfuse numba FPS vs the numpy reference
   vs ``fpsample.fps_sampling(pts, 256, start_idx=0)`` (column skipped when fpsample is absent).
2. A packed batch (2,000 crops of 300-5,000 points): one parallel call of
   ``farthest_point_sampling_packed`` / ``fixed_size_indices`` vs a Python loop of single-crop calls.

Medians over repeats, microseconds per crop. Run: ``python benchmarks/bench_fps.py``.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from _timing import median_s  # benchmarks/_timing.py (scripts run from this folder)

from simfuse.sampling import (
    farthest_point_sampling,
    farthest_point_sampling_naive,
    farthest_point_sampling_packed,
    fixed_size_indices,
)

try:
    import fpsample
except ImportError:  # optional: the `bench` extra
    fpsample = None


def single_crop(repeats: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print("== 256-of-N FPS, one crop per call (median us per crop) ==")
    if fpsample is None:
        print("note: fpsample not installed (pip install fpsample): its column is skipped")
    head = f"{'N':>6} {'simfuse':>10} {'numpy ref':>10} {'ref/simfuse':>11}"
    if fpsample is not None:
        head += f" {'fpsample':>10} {'simfuse/fpsample':>16} {'same idx':>8}"
    print(head)
    for n in (300, 1000, 5000, 20000):
        pts = (rng.normal(size=(n, 3)) * 3.0).astype(np.float32)
        fast = farthest_point_sampling(pts, 256)
        t_fast = median_s(lambda: farthest_point_sampling(pts, 256), repeats * 4)
        t_ref = median_s(lambda: farthest_point_sampling_naive(pts, 256), max(3, repeats // 2))
        line = f"{n:>6} {t_fast * 1e6:>10.0f} {t_ref * 1e6:>10.0f} {t_ref / t_fast:>10.1f}x"
        if fpsample is not None:
            ref = np.asarray(fpsample.fps_sampling(pts, 256, start_idx=0))
            t_fp = median_s(lambda: fpsample.fps_sampling(pts, 256, start_idx=0), repeats * 2)
            line += f" {t_fp * 1e6:>10.0f} {t_fast / t_fp:>15.2f}x {str(bool(np.array_equal(ref, fast))):>8}"
        print(line)
    print("(simfuse/fpsample < 1 means simfuse is faster; the goal is <= 2 for N = 1k-5k.")
    print(" fpsample's vanilla FPS breaks ties to the LAST maximum, simfuse and the numpy reference")
    print(" to the first; random float data has no exact ties, so the indices agree here.)")


def packed_batch(repeats: int, seed: int, n_crops: int) -> None:
    rng = np.random.default_rng(seed)
    sizes = rng.integers(300, 5001, size=n_crops)
    offsets = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    pts = (rng.normal(size=(int(offsets[-1]), 4)) * 3.0).astype(np.float32)
    crops = [pts[offsets[b]:offsets[b + 1]] for b in range(n_crops)]
    print(f"\n== packed batch: {n_crops} crops of 300-5000 points ({offsets[-1]:,} points), 256 per crop ==")
    print(f"numba threads: {numba.get_num_threads()}")
    packed = farthest_point_sampling_packed(pts, offsets, 256)
    fixed_size_indices(pts, offsets, 256)

    def loop_simfuse():
        return [farthest_point_sampling(c, 256) for c in crops]

    rows = [
        ("fixed_size_indices (1 call)", median_s(lambda: fixed_size_indices(pts, offsets, 256), repeats)),
        ("farthest_point_sampling_packed", median_s(lambda: farthest_point_sampling_packed(pts, offsets, 256), repeats)),
        ("loop of farthest_point_sampling", median_s(loop_simfuse, max(1, repeats // 2))),
    ]
    same = all(np.array_equal(a, b) for a, b in zip(loop_simfuse(), packed))
    if fpsample is not None:
        rows.append(("loop of fpsample.fps_sampling",
                     median_s(lambda: [fpsample.fps_sampling(c[:, :3], 256, start_idx=0) for c in crops], 1)))
    base = rows[2][1]
    print(f"{'method':<34} {'s/batch':>8} {'crops/s':>9} {'vs loop':>8}")
    for name, t in rows:
        print(f"{name:<34} {t:>8.3f} {n_crops / t:>9.0f} {base / t:>7.2f}x")
    print(f"packed rows == single-crop results: {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--crops", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    farthest_point_sampling(np.zeros((300, 3), np.float32), 256)  # load / compile the kernels
    single_crop(args.repeats, args.seed)
    packed_batch(args.repeats, args.seed + 1, args.crops)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
