"""What a synthetic scene contains: :class:`WorldConfig` and the named worlds of
:data:`WORLD_PRESETS` (``"default"``, ``"hard"``, ``"field"``). Private module; the names are public through
:mod:`simfuse.synthetic.world` and :mod:`simfuse.synthetic` (docs/synthetic_world.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping, Tuple

import numpy as np

from .._validation import check_int, check_positive

__all__ = ["WorldConfig", "WORLD_PRESETS", "world_preset", "resolve_world"]


def _count_range(v: Any, name: str) -> Tuple[int, int]:
    try:
        a, b = v
    except Exception:
        raise TypeError(f"{name}: expected a (low, high) pair of ints, got {v!r}") from None
    a, b = check_int(a, f"{name}[0]", minimum=0), check_int(b, f"{name}[1]", minimum=0)
    if a > b:
        raise ValueError(f"{name}: expected low <= high, got {v!r}")
    return a, b


def _dist_range(v: Any, name: str) -> Tuple[float, float]:
    try:
        a, b = v
    except Exception:
        raise TypeError(f"{name}: expected a (low, high) pair of numbers, got {v!r}") from None
    a, b = check_positive(a, f"{name}[0]", allow_zero=True), check_positive(b, f"{name}[1]")
    if a >= b:
        raise ValueError(f"{name}: expected low < high, got {v!r}")
    return a, b


def _size_dist(v: Any, name: str) -> Tuple[float, float, float, float]:
    try:
        m, s, lo, hi = (float(x) for x in v)
    except Exception:
        raise TypeError(f"{name}: expected (mean, std, low, high) numbers, got {v!r}") from None
    if not all(np.isfinite([m, s, lo, hi])) or s < 0 or not 0 < lo <= hi:
        raise ValueError(f"{name}: expected finite (mean, std >= 0, 0 < low <= high), got {v!r}")
    return m, s, lo, hi


@dataclass(frozen=True)
class WorldConfig:
    """What a scene contains. Counts are inclusive ``(low, high)`` ranges drawn uniformly per scene;
    distances are BEV distances of object centres from the sensor (area-uniform in the annulus;
    cars: density ``∝ r**car_distance_power``, area-uniform by default).

    >>> w = WorldConfig(num_cars=(3, 3), num_poles=(0, 0), num_walls=(0, 0), num_bushes=(0, 0))
    >>> w.num_cars, w.car_range
    ((3, 3), (4.0, 27.0))
    """

    num_cars: Tuple[int, int] = (10, 40)
    """Cars per scene (the issue's 10-40)."""
    num_poles: Tuple[int, int] = (4, 12)
    """Poles (thin boxes 0.15-0.35 m, 3-8 m tall): our choice, enough to make false positives."""
    num_walls: Tuple[int, int] = (1, 4)
    """Walls (4-15 m long, 0.2-0.4 m thick, 1.5-3 m tall): our choice."""
    num_bushes: Tuple[int, int] = (4, 12)
    """Bushes (ellipsoids, semi-axes 0.4-1.2 m): our choice."""
    car_range: Tuple[float, float] = (4.0, 27.0)
    """Car centres' distance from the sensor (m). 27 m calibrated so the ``vehicle`` preset at 1.8 m
    reproduces Pi3DET's -3.7 deg mean box elevation (docs/synthetic_world.md)."""
    car_distance_power: float = 1.0
    """Car centres' distance ``r`` has density ``∝ r**power`` on ``car_range`` (before overlap
    rejection): 1 = area-uniform (default; the random stream of every older world is unchanged),
    0 = uniform in distance (traffic along roads; the ``"field"`` world, D-22.2), < 0 = thinning
    with distance. In [-0.9, 3]."""
    clutter_range: Tuple[float, float] = (5.0, 60.0)
    """Clutter centres' distance from the sensor (m)."""
    clear_radius: float = 2.5
    """No object footprint comes closer than this to the sensor (m)."""
    gap: float = 0.3
    """Minimum free gap between the footprints of any two objects (m)."""
    car_length: Tuple[float, float, float, float] = (4.4, 0.4, 3.4, 5.6)
    """Car length ~ N(mean, std) clipped to [low, high] (m); between KITTI (3.9) and nuScenes (4.6)."""
    car_width: Tuple[float, float, float, float] = (1.8, 0.1, 1.55, 2.1)
    """Car width ~ N(1.8, 0.1) clipped (m); KITTI 1.63, nuScenes 1.95."""
    car_height: Tuple[float, float, float, float] = (1.5, 0.1, 1.4, 1.9)
    """Car height ~ N(1.5, 0.1) (+0.2 for SUVs/vans) clipped to [1.4, 1.9] (m); KITTI mean 1.53."""
    suv_fraction: float = 0.3
    """Share of SUVs / vans (long, tall cabin): our choice."""
    three_part_fraction: float = 0.4
    """Share of cars built from three boxes (bumper line + upper body + cabin) instead of two."""
    max_tries: int = 100
    """Rejection-sampling attempts per object before it is dropped."""
    # --- the harder world (WORLD_PRESETS["hard"]); all off by default -------------------------
    compact_fraction: float = 0.0
    """Share of the cars that are compacts, 3.5-3.95 x 1.6-1.75 x 1.42-1.58 m (class 1)."""
    van_fraction: float = 0.0
    """Share of the cars that are vans / minibuses, 4.9-5.5 x 1.9-2.05 x 1.9-2.25 m (class 1)."""
    num_trucks: Tuple[int, int] = (0, 0)
    """Trucks and buses per scene, 7-12 x 2.3-2.55 x 2.6-3.6 m, their own class (label 2)."""
    truck_range: Tuple[float, float] = (6.0, 35.0)
    """Truck / bus centres' distance from the sensor (m)."""
    num_pedestrian_groups: Tuple[int, int] = (0, 0)
    """Groups of 2-5 people standing together (car-sized clutter, ``Scene.clutter_kinds`` 3)."""
    num_barriers: Tuple[int, int] = (0, 0)
    """Jersey barriers / fence runs, 2-6 x 0.45-0.6 x 0.8-1.1 m (clutter kind 4)."""
    num_hedges: Tuple[int, int] = (0, 0)
    """Hedges, 2.5-6 x 0.8-1.4 x 1.0-1.8 m, 2-4 ellipsoids in a row (clutter kind 5)."""
    num_trailers: Tuple[int, int] = (0, 0)
    """Small cargo trailers, box 2.2-3.8 x 1.4-2.0 m raised 0.45-0.6 m, with a drawbar (kind 6)."""
    car_sized_clutter_range: Tuple[float, float] = (5.0, 35.0)
    """Centres' distance of the car-sized clutter (m): where the cars are, so that the teacher's
    false positives on it are as well observed as real cars."""

    def __post_init__(self) -> None:
        for f in ("num_cars", "num_poles", "num_walls", "num_bushes", "num_trucks", "num_pedestrian_groups",
                  "num_barriers", "num_hedges", "num_trailers"):
            object.__setattr__(self, f, _count_range(getattr(self, f), f))
        for f in ("car_range", "clutter_range", "truck_range", "car_sized_clutter_range"):
            object.__setattr__(self, f, _dist_range(getattr(self, f), f))
        for f in ("car_length", "car_width", "car_height"):
            object.__setattr__(self, f, _size_dist(getattr(self, f), f))
        object.__setattr__(self, "clear_radius", check_positive(self.clear_radius, "clear_radius", allow_zero=True))
        object.__setattr__(self, "gap", check_positive(self.gap, "gap", allow_zero=True))
        for f in ("suv_fraction", "three_part_fraction", "compact_fraction", "van_fraction"):
            v = check_positive(getattr(self, f), f, allow_zero=True)
            if v > 1:
                raise ValueError(f"{f}: expected a value in [0, 1], got {v!r}")
            object.__setattr__(self, f, float(v))
        if self.compact_fraction + self.van_fraction > 1.0:
            raise ValueError(f"compact_fraction + van_fraction: expected at most 1, got "
                             f"{self.compact_fraction} + {self.van_fraction}")
        object.__setattr__(self, "max_tries", check_int(self.max_tries, "max_tries", minimum=1))
        p = self.car_distance_power
        if isinstance(p, bool) or not isinstance(p, (int, float, np.integer, np.floating)):
            raise TypeError(f"car_distance_power: expected a number, got {type(p).__name__}")
        if not (np.isfinite(p) and -0.9 <= p <= 3.0):
            raise ValueError(f"car_distance_power: expected a finite number in [-0.9, 3], got {p!r}")
        object.__setattr__(self, "car_distance_power", float(p))

    def replace(self, **changes: Any) -> "WorldConfig":
        """A copy with some fields changed (validated), e.g. ``world_preset("hard").replace(num_trucks=(0, 0))``."""
        return dataclasses.replace(self, **changes)


WORLD_PRESETS: Mapping[str, WorldConfig] = MappingProxyType({
    "default": WorldConfig(),
    # The harder world of issue 11: the default world's cars, clutter and calibration (car range,
    # counts), plus the size spread of real traffic and car-sized clutter a teacher fires on.
    "hard": WorldConfig(compact_fraction=0.25, van_fraction=0.2, num_trucks=(1, 4), num_pedestrian_groups=(1, 4),
                        num_barriers=(1, 4), num_hedges=(1, 3), num_trailers=(1, 3)),
    # Issue 22: the hard world's vehicles and clutter, with cars out to 72 m, uniform in distance
    # (traffic lines roads), 36-144 of them so that ~23 stand within 27 m as in "hard" (24). Calibrated
    # on what a KITTI annotator can label (cars in the front 90 deg with LiDAR points): in
    # kitti_hdl64 scans their distances and point counts match the 30 real KITTI frames'
    # (docs/decisions.md D-22.2).
    "field": WorldConfig(compact_fraction=0.25, van_fraction=0.2, num_trucks=(1, 4), num_pedestrian_groups=(1, 4),
                         num_barriers=(1, 4), num_hedges=(1, 3), num_trailers=(1, 3),
                         num_cars=(36, 144), car_range=(4.0, 72.0), car_distance_power=0.0),
})
"""Named worlds (read-only): ``"default"`` (cars of KITTI / nuScenes size, thin clutter; every
calibration in docs/synthetic_world.md), ``"hard"`` (compacts to vans, trucks / buses as class
2, pedestrian groups, barriers, hedges and trailers) and ``"field"`` (the hard world with cars out
to 72 m at KITTI's car-distance distribution, D-22.2; size-shift it with
:func:`~simfuse.synthetic.car_sizes`)."""


def world_preset(name: str, **overrides: Any) -> WorldConfig:
    """The named :data:`WORLD_PRESETS` world, with fields optionally overridden.

    >>> w = world_preset("hard", num_trucks=(2, 2))
    >>> w.num_trucks, w.van_fraction, world_preset("default") == WorldConfig()
    ((2, 2), 0.2, True)
    """
    if not isinstance(name, str) or name not in WORLD_PRESETS:
        raise ValueError(f"world: unknown world {name!r}; valid worlds: {list(WORLD_PRESETS)}")
    cfg = WORLD_PRESETS[name]
    if overrides:
        valid = [f.name for f in dataclasses.fields(WorldConfig)]
        bad = sorted(set(overrides) - set(valid))
        if bad:
            raise TypeError(f"world_preset: unknown field(s) {bad}; valid fields: {valid}")
        cfg = dataclasses.replace(cfg, **overrides)
    return cfg


def resolve_world(world: Any) -> WorldConfig:
    """``world`` (a WorldConfig or a WORLD_PRESETS name) as a WorldConfig; TypeError / ValueError otherwise."""
    if isinstance(world, WorldConfig):
        return world
    if isinstance(world, str):
        return world_preset(world)
    raise TypeError(f"world: expected a WorldConfig or a world name ({list(WORLD_PRESETS)}), "
                    f"got {type(world).__name__}")
