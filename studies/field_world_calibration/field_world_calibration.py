"""The ``"field"`` world's car-distance calibration against real KITTI (D-22.2): distance and
point-support distributions of the cars a KITTI annotator could label — cars in the camera's
front 90° with at least one LiDAR point — in the 30 real frames of ``../shared/data/kitti_tiny30``
and in ``kitti_hdl64`` scans of field-world variants (KITTI-sized cars, ``car_sizes("kitti")``).

    python studies/field_world_calibration/field_world_calibration.py [--scenes 48] [--variants "car_distance_power=0.0;..."]

Needs the real frames (``SIMFUSE_SHARED`` or ``../shared``); non-commercial KITTI data, read only.
"""

from __future__ import annotations

import argparse
import ast
import os
from pathlib import Path

import numpy as np

from simfuse.boxes import points_in_boxes
from simfuse.io import read_kitti_labels
from simfuse.synthetic import car_sizes, generate_scenes, world_preset

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[2].parent / "shared"))
BANDS = ((0, 10), (10, 20), (20, 30), (30, 40), (40, 50), (50, 60), (60, 75))


def real_kitti_cars(root: Path):
    """(distances (n,), points per car (n,)) of the labelled Cars of the real frames."""
    dist, npts = [], []
    for lab in sorted((root / "label_2").glob("*.txt")):
        lb = read_kitti_labels(lab, root / "calib" / lab.name)
        boxes = np.array([b for b, n in zip(lb.boxes, lb.names) if n == "Car"]).reshape(-1, 7)
        if not len(boxes):
            continue
        pts = np.fromfile(root / "velodyne" / f"{lab.stem}.bin", dtype=np.float32).reshape(-1, 4)
        idx = np.asarray(points_in_boxes(pts, boxes))
        npts += list(np.bincount(idx[idx >= 0], minlength=len(boxes)))
        dist += list(np.hypot(boxes[:, 0], boxes[:, 1]))
    return np.array(dist), np.array(npts)


def labelable_cars(scenes, min_points: int = 1):
    """(distances, points per car) of class-1 cars in the front 90° with >= min_points points,
    and the mean number of GT cars within 27 m per scene (all directions)."""
    dist, npts, near = [], [], []
    for s in scenes:
        b, n = s.boxes[s.labels == 1], s.num_points[s.labels == 1]
        fov = (b[:, 0] > 0) & (np.abs(np.arctan2(b[:, 1], b[:, 0])) < np.pi / 4) & (n >= min_points)
        dist += list(np.hypot(b[fov, 0], b[fov, 1]))
        npts += list(n[fov])
        near.append(int((np.hypot(b[:, 0], b[:, 1]) <= 27.0).sum()))
    return np.array(dist), np.array(npts), float(np.mean(near))


def ks(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic."""
    grid = np.concatenate([a, b])
    fa = np.searchsorted(np.sort(a), grid, side="right") / a.size
    fb = np.searchsorted(np.sort(b), grid, side="right") / b.size
    return float(np.abs(fa - fb).max())


def _overrides(spec: str) -> dict:
    call = ast.parse(f"f({spec})", mode="eval").body
    return {k.arg: ast.literal_eval(k.value) for k in call.keywords}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=48)
    ap.add_argument("--first-seed", type=int, default=7000)
    ap.add_argument("--variants", default="car_distance_power=0.0;car_distance_power=1.0;"
                                          "car_distance_power=-0.75,num_cars=(24,96)",
                    help="';'-separated WorldConfig overrides of the field world ('' = the preset)")
    args = ap.parse_args()
    root = SHARED / "data" / "kitti_tiny30"
    if not (root / "label_2").is_dir():
        raise SystemExit(f"error: real KITTI frames not found at {root} (set SIMFUSE_SHARED)")
    rd, rn = real_kitti_cars(root)
    seeds = range(args.first_seed, args.first_seed + args.scenes)
    rows = [("real KITTI (kitti_tiny30 Car)", rd, rn, None)]
    for spec in [""] + [v for v in args.variants.split(";") if v]:
        w = world_preset("field", **car_sizes("kitti"), **_overrides(spec))
        d, n, near = labelable_cars(generate_scenes("kitti_hdl64", seeds, world=w, progress=False))
        rows.append((f"field {spec}".strip(), d, n, near))
    print(f"labelable cars: front 90 deg, >= 1 point; synthetic: kitti_hdl64, car_sizes('kitti'), seeds "
          f"{seeds.start}-{seeds.stop - 1}")
    print("| world | cars | distance p10 / p50 / p90 (m) | > 59 m | KS vs real | points p10 / p50 / p90 | "
          "GT within 27 m / scene |")
    for name, d, n, near in rows:
        q = " / ".join(f"{x:.1f}" for x in np.percentile(d, [10, 50, 90]))
        p = " / ".join(f"{x:.0f}" for x in np.percentile(n, [10, 50, 90]))
        print(f"| {name} | {d.size} | {q} | {100 * np.mean(d > 59):.0f} % | "
              f"{'—' if near is None else f'{ks(d, rd):.2f}'} | {p} | {'—' if near is None else f'{near:.1f}'} |")
    print("\nmedian points per labelable car by distance, real vs the field preset")
    print("| distance (m) | " + " | ".join(f"{a}-{b}" for a, b in BANDS) + " |")
    for name, d, n, _ in rows[:2]:
        cells = []
        for a, b in BANDS:
            m = (d >= a) & (d < b)
            cells.append(f"{np.median(n[m]):.0f} ({m.sum()})" if m.any() else "—")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
