"""Scene generation per preset: one scene with 30 cars (plus clutter), ms.

Compares, in the same run: the full ``generate_scene`` on 1 numba thread and on all threads, the
numba ray caster alone (1 thread), and the per-ray Python/numpy reference caster
(``cast_rays_naive``) timed on a 2,000-ray subset and scaled to the full scan.

    python benchmarks/bench_scene_generation.py [--repeats 5]
"""

from __future__ import annotations

import argparse

import numba
import numpy as np
from _timing import median_ms  # benchmarks/_timing.py (scripts run from this folder)

from simfuse.synthetic import PRESETS, WorldConfig, beam_directions, generate_scene, generate_scenes
from simfuse.synthetic._layout import sample_layout
from simfuse.synthetic.raycast import cast_rays, cast_rays_naive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    world = WorldConfig(num_cars=(30, 30))
    threads = numba.get_num_threads()
    generate_scene("vehicle", 0, world=world)  # compile / load the numba cache
    print(f"{'preset':15s} {'rays':>7s} {'prims':>6s} {'scene 1thr':>10s} {f'scene {threads}thr':>10s} "
          f"{'cast 1thr':>10s} {'naive cast':>11s} {'naive/cast':>10s} {'1thr/{0}thr'.format(threads):>9s}")
    for name, cfg in PRESETS.items():
        lay = sample_layout(np.random.default_rng(0), world)
        prims = lay.prims.copy()
        h = float(np.mean(cfg.height_range))
        prims[:, 2] -= h
        dirs = beam_directions(cfg, 0.0, float(np.mean(cfg.mount_pitch_range)))
        sub = dirs[np.random.default_rng(1).choice(len(dirs), 2000, replace=False)]
        numba.set_num_threads(1)
        one = median_ms(lambda: generate_scene(cfg, 0, world=world), args.repeats)
        cast = median_ms(lambda: cast_rays(dirs, prims, -h, cfg.max_range), args.repeats)
        numba.set_num_threads(threads)
        allt = median_ms(lambda: generate_scene(cfg, 0, world=world), args.repeats)
        naive = median_ms(lambda: cast_rays_naive(sub, prims, -h, cfg.max_range), 1) * len(dirs) / len(sub)
        print(f"{name:15s} {len(dirs):7d} {len(prims):6d} {one:8.1f}ms {allt:8.1f}ms {cast:8.1f}ms "
              f"{naive:9.0f}ms {naive / cast:9.0f}x {one / allt:8.2f}x")
    print("median of", args.repeats, "runs; naive = per-ray Python/numpy reference on 2000 rays, scaled")
    seeds = list(range(16))
    seq = median_ms(lambda: generate_scenes("vehicle", seeds, world=world, workers=1, progress=False), 3)
    par = median_ms(lambda: generate_scenes("vehicle", seeds, world=world, workers=2, progress=False), 3)
    print(f"batch of 16 vehicle scenes: workers=1 {seq:.0f} ms, workers=2 {par:.0f} ms, ratio {seq / par:.2f}x")


if __name__ == "__main__":
    main()
