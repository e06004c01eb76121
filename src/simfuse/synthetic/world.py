"""Synthetic scenes: a flat world of cars and clutter, seen by a ray-cast LiDAR on a platform.

:func:`generate_scene` builds one :class:`~simfuse.synthetic.Scene` from a sensor (preset name or
:class:`~simfuse.synthetic.SensorConfig`), a seed and a :class:`WorldConfig`;
:func:`generate_scenes` builds a batch on several threads with identical results.
docs/synthetic_world.md describes the model and its calibration against Pi3DET and KITTI.

Randomness: the *world* (object layout) is drawn from ``SeedSequence([seed, 0])`` and does not
depend on the sensor, so the same seed shows the same cars to every platform; the *sensor*
(height, attitude, azimuth phase, range noise, dropout) is drawn from
``SeedSequence([seed, 1, crc32(sensor.name)])``.
"""

from __future__ import annotations

import dataclasses
import zlib
from functools import lru_cache
from types import MappingProxyType
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .._validation import check_boxes, check_int, check_positive
from ._layout import Layout, layout_from_boxes, sample_layout
from .raycast import GROUND, MISS, _cast_checked_inputs
from .scene import Scene
from .sensors import PRESETS, SensorConfig, sensor_preset

__all__ = [
    "WorldConfig",
    "WORLD_PRESETS",
    "world_preset",
    "generate_scene",
    "generate_scenes",
    "generate_scene_from_boxes",
    "beam_directions",
    "ElevationStats",
    "elevation_stats",
    "VISIBLE_MIN_POINTS",
]

VISIBLE_MIN_POINTS = 5
"""A car counts as *visible* (elevation statistics, demo table) with at least this many points."""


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
    distances are BEV distances of object centres from the sensor (area-uniform in the annulus).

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

    def replace(self, **changes: Any) -> "WorldConfig":
        """A copy with some fields changed (validated), e.g. ``world_preset("hard").replace(num_trucks=(0, 0))``."""
        return dataclasses.replace(self, **changes)


WORLD_PRESETS: Mapping[str, WorldConfig] = MappingProxyType({
    "default": WorldConfig(),
    # The harder world of issue 11: the default world's cars, clutter and calibration (car range,
    # counts), plus the size spread of real traffic and car-sized clutter a teacher fires on.
    "hard": WorldConfig(compact_fraction=0.25, van_fraction=0.2, num_trucks=(1, 4), num_pedestrian_groups=(1, 4),
                        num_barriers=(1, 4), num_hedges=(1, 3), num_trailers=(1, 3)),
})
"""Named worlds (read-only): ``"default"`` (cars of KITTI / nuScenes size, thin clutter; every
calibration in docs/synthetic_world.md) and ``"hard"`` (compacts to vans, trucks / buses as class
2, pedestrian groups, barriers, hedges and trailers)."""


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


def _resolve_world(world: Any) -> WorldConfig:
    if isinstance(world, WorldConfig):
        return world
    if isinstance(world, str):
        return world_preset(world)
    raise TypeError(f"world: expected a WorldConfig or a world name ({list(WORLD_PRESETS)}), "
                    f"got {type(world).__name__}")


def _resolve_sensor(sensor: Union[str, SensorConfig]) -> SensorConfig:
    if isinstance(sensor, SensorConfig):
        return sensor
    if isinstance(sensor, str):
        return sensor_preset(sensor)
    raise TypeError(f"sensor: expected a preset name ({list(PRESETS)}) or a SensorConfig, got {type(sensor).__name__}")


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: expected a non-negative int, got {type(seed).__name__}")
    if int(seed) < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed}")
    return int(seed)


def _attitude_matrix(roll: float, pitch: float) -> np.ndarray:
    """``Ry(pitch) @ Rx(roll)``; pitch > 0 turns +x towards -z (beams down)."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return ry @ rx


@lru_cache(maxsize=32)
def _sensor_frame_dirs(cfg: SensorConfig) -> np.ndarray:
    """(num_beams, azimuth_steps, 3) unit directions in the sensor's own frame, azimuth phase 0."""
    el = cfg.beam_elevations
    az = np.arange(cfg.azimuth_steps) * (2.0 * np.pi / cfg.azimuth_steps) - np.pi
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    out = np.stack(np.broadcast_arrays(ce * np.cos(az)[None, :], ce * np.sin(az)[None, :], se), axis=-1)
    out.setflags(write=False)
    return out


def beam_directions(sensor: Union[str, SensorConfig], roll: float = 0.0, pitch: float = 0.0,
                    azimuth_phase: float = 0.0) -> np.ndarray:
    """(num_beams * azimuth_steps, 3) float64 — unit ray directions in the gravity-aligned frame,
    beam-major (all azimuths of the top beam first, starting at azimuth ``-pi + azimuth_phase``).
    ``roll``, ``pitch``, ``azimuth_phase``: radians (pitch > 0 tilts the forward beams down).

    >>> import numpy as np
    >>> d = beam_directions(sensor_preset("vehicle", num_beams=16, azimuth_steps=256))
    >>> d.shape, bool(np.allclose(np.linalg.norm(d, axis=1), 1.0))
    ((4096, 3), True)
    """
    cfg = _resolve_sensor(sensor)
    base = _sensor_frame_dirs(cfg)
    if azimuth_phase:
        c, s = np.cos(azimuth_phase), np.sin(azimuth_phase)
        rot = _attitude_matrix(roll, pitch) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    else:
        rot = _attitude_matrix(roll, pitch)
    return base.reshape(-1, 3) @ rot.T


def _in_box_index(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    from ..boxes import points_in_boxes

    return np.asarray(points_in_boxes(points, boxes))


def _sensor_rng(cfg: SensorConfig, seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 1, zlib.crc32(cfg.name.encode())]))


def _sample_pose(cfg: SensorConfig, rng: np.random.Generator) -> Tuple[float, float, float, float]:
    """Per-frame (height, roll, pitch, azimuth phase): the first draws of the sensor stream."""
    height = float(rng.uniform(*cfg.height_range))
    roll = float(rng.normal(0.0, cfg.attitude_std))
    pitch = float(rng.uniform(*cfg.mount_pitch_range) + rng.normal(0.0, cfg.attitude_std))
    phase = float(rng.uniform(0.0, 2.0 * np.pi / cfg.azimuth_steps))
    return height, roll, pitch, phase


def _scene_fields(cfg: SensorConfig, seed: int, world: WorldConfig, frame_id: Optional[str],
                  layout: Optional[Layout] = None, parallel: bool = True) -> Dict[str, Any]:
    if layout is None:
        layout = sample_layout(np.random.default_rng(np.random.SeedSequence([seed, 0])), world)
    rng = _sensor_rng(cfg, seed)
    height, roll, pitch, phase = _sample_pose(cfg, rng)
    dirs = beam_directions(cfg, roll, pitch, phase)
    n = dirs.shape[0]
    noise = rng.standard_normal(n)
    keep_u = rng.random(n)

    prims = layout.prims.copy()
    prims[:, 2] -= height
    hits = _cast_checked_inputs(dirs, prims, -height, cfg.max_range, parallel)
    ok = (hits.hit != MISS) & (hits.t >= cfg.min_range) & (keep_u >= cfg.dropout)
    hit, t0, cos, d = hits.hit[ok], hits.t[ok], hits.cos_incidence[ok], dirs[ok]
    refl = np.where(hit == GROUND, layout.ground_refl, layout.refl[np.maximum(hit, 0)])
    # a box's top face may have its own material (car cabin: paint roof over glass sides)
    roof = np.where(hit >= 0, layout.roof_refl[np.maximum(hit, 0)], np.nan)
    has_roof = ~np.isnan(roof)
    if has_roof.any():
        p = prims[hit[has_roof]]
        on_top = d[has_roof, 2] * t0[has_roof] >= p[:, 2] + 0.5 * p[:, 5] - 1e-6
        refl[np.flatnonzero(has_roof)[on_top]] = roof[has_roof][on_top]
    # link budget (SensorConfig.range_10pct): weak returns at long range are lost
    strong = refl * np.sqrt(cos) >= 0.1 * (t0 / cfg.range_10pct) ** 2
    hit, t0, cos, d, refl = hit[strong], t0[strong], cos[strong], d[strong], refl[strong]
    t = np.clip(t0 + cfg.range_noise_std * noise[ok][strong], cfg.min_range, cfg.max_range)
    points = np.empty((t.shape[0], 4), dtype=np.float32)
    points[:, :3] = d * t[:, None]
    points[:, 3] = np.clip(refl * cos, 0.0, 1.0)

    boxes = layout.car_boxes.copy()
    boxes[:, 2] -= height
    clutter = layout.clutter_boxes.copy()
    clutter[:, 2] -= height
    idx = _in_box_index(points, boxes) if boxes.shape[0] else np.full(points.shape[0], -1)
    num_points = np.bincount(idx[idx >= 0], minlength=boxes.shape[0]).astype(np.int64)
    return dict(
        points=points, boxes=boxes, labels=layout.labels.copy(), num_points=num_points,
        origin=np.zeros(3), platform=cfg.name, frame_id=frame_id or f"{cfg.name}_{seed:06d}",
        sensor_height=height, roll=roll, pitch=pitch, clutter_boxes=clutter, seed=seed,
        clutter_kinds=layout.clutter_kind.copy(),
    )


def generate_scene(sensor: Union[str, SensorConfig], seed: int, *, world: Union[str, WorldConfig] = WorldConfig(),
                   frame_id: Optional[str] = None) -> Scene:
    """One synthetic sweep (deterministic: the same arguments give a bitwise-identical Scene).

    sensor: a preset name (:data:`~simfuse.synthetic.PRESETS`) or a SensorConfig
    seed: non-negative int; the object layout depends only on ``seed`` and ``world``, so every
        platform sees the same cars for the same seed
    frame_id: defaults to ``f"{sensor.name}_{seed:06d}"``

    Example (a 16-beam sensor and three cars, to stay fast):

    >>> import numpy as np
    >>> sensor = sensor_preset("vehicle", num_beams=16, azimuth_steps=256)
    >>> world = WorldConfig(num_cars=(3, 3), num_poles=(1, 1), num_walls=(0, 0), num_bushes=(0, 0))
    >>> scene = generate_scene(sensor, 0, world=world)
    >>> scene.frame_id, scene.points.shape[1], scene.boxes.shape, scene.labels.tolist()
    ('vehicle_000000', 4, (3, 7), [1, 1, 1])
    >>> bool(np.array_equal(generate_scene(sensor, 0, world=world).points, scene.points))  # deterministic
    True
    """
    cfg = _resolve_sensor(sensor)
    seed = _check_seed(seed)
    world = _resolve_world(world)
    if frame_id is not None and not isinstance(frame_id, str):
        raise TypeError(f"frame_id: expected a str or None, got {type(frame_id).__name__}")
    return Scene(**_scene_fields(cfg, seed, world, frame_id))


def generate_scene_from_boxes(sensor: Union[str, SensorConfig], boxes: Any, seed: int, *,
                              world: Union[str, WorldConfig] = WorldConfig(), frame_id: Optional[str] = None) -> Scene:
    """A scene of exactly the given cars (no clutter), e.g. to re-create a real frame's cars.

    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]`` (method.md §1); only x, y, sizes and yaw
        are used: every car stands on the ground, so ``Scene.boxes`` has ``z = -height + dz/2``.
        Each car is built from 2-3 boxes like a generated car (SUV shape when taller than 1.75 m);
        overlaps are the caller's business.

    >>> import numpy as np
    >>> sensor = sensor_preset("vehicle", num_beams=16, azimuth_steps=256)
    >>> scene = generate_scene_from_boxes(sensor, np.array([[8.0, 0, 0, 4.4, 1.8, 1.5, 0.3]]), 0)
    >>> scene.boxes.round(6).tolist(), bool(scene.num_points[0] > 0)  # z: on the ground, 1.8 m below
    ([[8.0, 0.0, -1.05, 4.4, 1.8, 1.5, 0.3]], True)
    """
    cfg = _resolve_sensor(sensor)
    seed = _check_seed(seed)
    boxes = check_boxes(boxes, "boxes")
    world = _resolve_world(world)
    layout = layout_from_boxes(np.random.default_rng(np.random.SeedSequence([seed, 2])), boxes, world)
    return Scene(**_scene_fields(cfg, seed, world, frame_id, layout))


def generate_scenes(sensor: Union[str, SensorConfig], seeds: Sequence[int], *, world: Union[str, WorldConfig] = WorldConfig(),
                    workers: int = 2, progress: bool = True) -> List[Scene]:
    """``[generate_scene(sensor, s, world=world) for s in seeds]``, computed on ``workers`` threads.

    With ``workers > 1`` each thread builds whole scenes with a one-thread ray caster that releases
    the GIL (numpy releases it too), so the scenes of a batch run side by side on the cores;
    ``workers=1`` builds them one after another with the parallel ray caster. The output is
    identical either way (every ray is computed independently). ``progress``: tqdm bar on stderr.

    >>> sensor = sensor_preset("vehicle", num_beams=16, azimuth_steps=256)
    >>> world = WorldConfig(num_cars=(3, 3), num_poles=(0, 0), num_walls=(0, 0), num_bushes=(0, 0))
    >>> [s.frame_id for s in generate_scenes(sensor, [0, 1], world=world, progress=False)]
    ['vehicle_000000', 'vehicle_000001']
    """
    cfg = _resolve_sensor(sensor)
    seeds = [_check_seed(s) for s in seeds]
    workers = check_int(workers, "workers", minimum=1)
    world = _resolve_world(world)
    from tqdm.auto import tqdm

    out: List[Scene] = []
    with tqdm(total=len(seeds), desc=f"scenes ({cfg.name})", disable=not progress, unit="scene") as bar:
        if workers == 1 or len(seeds) <= 1:
            for s in seeds:
                out.append(Scene(**_scene_fields(cfg, s, world, None)))
                bar.update(1)
        else:
            with ThreadPoolExecutor(max_workers=min(workers, len(seeds))) as ex:
                futures = [ex.submit(_scene_fields, cfg, s, world, None, None, False) for s in seeds]
                for f in futures:
                    out.append(Scene(**f.result()))
                    bar.update(1)
    return out


class ElevationStats(NamedTuple):
    """Platform statistics in Pi3DET's terms (radians / rad²; docs quote degrees).

    mean_elevation: mean elevation of the box-centre ray over visible cars
    roll_var, pitch_var: variance of the per-frame roll and pitch over the scenes
    num_boxes: visible cars the mean is taken over; num_scenes

    >>> s = ElevationStats(mean_elevation=-0.065, roll_var=5e-4, pitch_var=4e-4, num_boxes=120, num_scenes=4)
    >>> s.num_boxes, s.mean_elevation
    (120, -0.065)
    """

    mean_elevation: float
    roll_var: float
    pitch_var: float
    num_boxes: int
    num_scenes: int


def elevation_stats(scenes: Sequence[Scene], *, min_points: int = VISIBLE_MIN_POINTS) -> ElevationStats:
    """Mean box elevation angle (``atan2(z, hypot(x, y))`` of box centres minus origin, method.md §1)
    over cars with at least ``min_points`` points, and roll/pitch variances over the scenes.

    scenes: sequence of :class:`~simfuse.synthetic.Scene`. Returns :class:`ElevationStats`.

    >>> import numpy as np
    >>> boxes = np.array([[10.0, 0, -10.0, 4, 2, 1.5, 0], [5.0, 0, 0, 4, 2, 1.5, 0]])
    >>> scene = Scene(np.zeros((0, 4)), boxes, [1, 1], [20, 2], np.zeros(3), "vehicle", "f0", 1.8, 0.0, 0.0)
    >>> s = elevation_stats([scene])  # only the first box has >= 5 points
    >>> round(float(np.rad2deg(s.mean_elevation)), 6), s.num_boxes, s.num_scenes
    (-45.0, 1, 1)
    """
    min_points = check_int(min_points, "min_points", minimum=0)
    if len(scenes) == 0:
        raise ValueError("scenes: expected at least one Scene, got none")
    els = []
    for sc in scenes:
        c = sc.boxes[sc.num_points >= min_points, :3] - sc.origin
        els.append(np.arctan2(c[:, 2], np.hypot(c[:, 0], c[:, 1])))
    el = np.concatenate(els)
    roll = np.array([sc.roll for sc in scenes])
    pitch = np.array([sc.pitch for sc in scenes])
    return ElevationStats(float(el.mean()) if el.size else float("nan"), float(roll.var()), float(pitch.var()),
                          int(el.size), len(scenes))
