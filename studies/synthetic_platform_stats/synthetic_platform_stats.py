"""Per-platform point support and box elevation on one synthetic world, in Pi3DET's terms
(the table of docs/synthetic_world.md "Pi3DET platforms on the field world", D-22.3).

Every preset sees the same layouts (the layout depends only on the seed and the world), so the
GT cars and their distances are identical across rows; only the points differ.

    python studies/synthetic_platform_stats/synthetic_platform_stats.py [--world field] [--scenes 24] [--first-seed 2000]
        [--presets "vehicle;drone_pi3det;quadruped_pi3det;drone_pi3det:height_range=(3.0,5.0)"]

A preset may carry SensorConfig overrides after a colon (Python keyword syntax, angles in
radians; ``D`` is one degree), e.g. ``drone:mount_pitch_range=(10*D,10*D)``.
"""

from __future__ import annotations

import argparse
import ast

import numpy as np

from simfuse.synthetic import VISIBLE_MIN_POINTS, elevation_stats, generate_scenes, sensor_preset, world_preset

_BANDS = ((4.0, 20.0), (20.0, 40.0), (40.0, 73.0))
_DEG = np.pi / 180.0


def _parse_preset(spec: str):
    """``name`` or ``name:field=value,...`` -> SensorConfig (values: Python literals, ``D`` = 1 deg)."""
    if ":" not in spec:
        return sensor_preset(spec)
    name, kv = spec.split(":", 1)
    call = ast.parse(f"f({kv})", mode="eval").body
    overrides = {k.arg: eval(compile(ast.Expression(k.value), "<preset>", "eval"), {"D": _DEG, "np": np})
                 for k in call.keywords}
    return sensor_preset(name, **overrides)


def platform_row(cfg, world, seeds, label=None) -> str:
    """One markdown table row of the statistics for ``cfg`` on ``world`` over ``seeds``."""
    scenes = generate_scenes(cfg, seeds, world=world, progress=False)
    car = [s.labels == 1 for s in scenes]
    n = np.concatenate([s.num_points[c] for s, c in zip(scenes, car)])
    d = np.concatenate([np.hypot(s.boxes[c, 0], s.boxes[c, 1]) for s, c in zip(scenes, car)])
    vis = n >= VISIBLE_MIN_POINTS
    seen = n[n >= 1]
    bands = " / ".join(f"{np.median(n[(d >= a) & (d < b)]):.0f}" for a, b in _BANDS)
    st = elevation_stats(scenes)
    el = np.concatenate([np.degrees(np.arctan2(s.boxes[c & (s.num_points >= VISIBLE_MIN_POINTS), 2],
                                               np.hypot(*s.boxes[c & (s.num_points >= VISIBLE_MIN_POINTS), :2].T)))
                         for s, c in zip(scenes, car)])
    pz = np.concatenate([s.points[:, 2] for s in scenes]).mean()
    shares = f"{100 * np.mean(seen <= 15):.1f} / {100 * np.mean((seen > 15) & (seen <= 30)):.1f} / {100 * np.mean(seen > 30):.1f}"
    return (f"| {label or cfg.name} | {np.median(n[vis]):.0f} | {shares} | {100 * vis.mean():.0f} % | {bands} | "
            f"{np.degrees(st.mean_elevation):+.2f}° | {el.var():.1f} | {pz:+.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="field")
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--presets", default="vehicle;drone_pi3det;quadruped_pi3det;drone;quadruped;"
                                         "drone_pi3det:height_range=(3.0,5.0)")
    args = ap.parse_args()
    world = world_preset(args.world)
    seeds = range(args.first_seed, args.first_seed + args.scenes)
    print(f"world {args.world!r}, seeds {seeds.start}-{seeds.stop - 1}; visible = >= {VISIBLE_MIN_POINTS} points; "
          "shares over cars with >= 1 point")
    print("| preset | median pts / visible car | <=15 / 16-30 / >=31 pts (%) | visible | median pts, all GT at "
          "4-20 / 20-40 / 40-72 m | mean box el. | el. var (deg2) | mean point z (m) |")
    for spec in args.presets.split(";"):
        print(platform_row(_parse_preset(spec), world, seeds, label=spec), flush=True)


if __name__ == "__main__":
    main()
