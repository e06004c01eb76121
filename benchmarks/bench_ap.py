"""AP protocols: the official KITTI sampling (``protocol="kitti"``) vs exact interpolation.

Emulated teacher detections on synthetic scenes (seeded): prints AP_BEV / AP_3D at 0.7 and 0.5 of
both protocols (R40 and R11) with their difference, and the median time of each protocol and of
the plain-Python reference of the KITTI protocol (on a subset), with ratios.

    .venv/bin/python benchmarks/bench_ap.py [--frames 100]
"""

from __future__ import annotations

import argparse
import warnings

from _timing import median_s  # benchmarks/_timing.py (scripts run from this folder)

from simfuse.metrics import average_precision, average_precision_naive
from simfuse.synthetic import emulate_teacher, generate_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--platform", default="vehicle")
    args = ap.parse_args()
    scenes = [generate_scene(args.platform, s) for s in range(args.frames)]
    preds = [emulate_teacher(s, 1000 + i) for i, s in enumerate(scenes)]
    n_gt = sum(int((s.labels == 1).sum()) for s in scenes)
    print(f"{args.frames} {args.platform} scenes, {n_gt} GT cars, {sum(p.boxes.shape[0] for p in preds)} detections")
    print(f"{'AP':<12}{'kitti R40':>11}{'exact R40':>11}{'diff':>8}{'kitti R11':>11}{'exact R11':>11}{'diff':>8}")
    res = {(p, r): average_precision(preds, scenes, classes=[1], protocol=p, recall_positions=r)
           for p in ("kitti", "exact") for r in (40, 11)}
    for k in ("bev", "3d"):
        for t in (0.7, 0.5):
            v = [res[(p, r)].get(1, k, t) for r in (40, 11) for p in ("kitti", "exact")]
            print(f"{k.upper() + '@' + format(t, 'g'):<12}{v[0]:>11.3f}{v[1]:>11.3f}{v[0] - v[1]:>+8.3f}"
                  f"{v[2]:>11.3f}{v[3]:>11.3f}{v[2] - v[3]:>+8.3f}")
    t_k = median_s(lambda: average_precision(preds, scenes, classes=[1]), 5)
    t_e = median_s(lambda: average_precision(preds, scenes, classes=[1], protocol="exact"), 5)
    sub = max(1, args.frames // 10)
    t_ks = median_s(lambda: average_precision(preds[:sub], scenes[:sub], classes=[1]), 5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        t_n = median_s(lambda: average_precision_naive(preds[:sub], scenes[:sub], classes=[1]), 1)
    print(f"\n{'implementation':<40}{'median s':>10}{'ratio':>10}")
    print(f"{'exact, all frames':<40}{t_e:>10.4f}{1.0:>10.2f}")
    print(f"{'kitti, all frames':<40}{t_k:>10.4f}{t_k / t_e:>10.2f}")
    print(f"{'kitti, ' + str(sub) + ' frames':<40}{t_ks:>10.4f}{1.0:>10.2f}")
    print(f"{'kitti plain reference, ' + str(sub) + ' frames':<40}{t_n:>10.4f}{t_n / t_ks:>10.2f}")


if __name__ == "__main__":
    main()
