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

import zlib
from functools import lru_cache
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .._validation import check_boxes, check_int
from ._layout import Layout, layout_from_boxes, sample_layout
from ._world_config import WORLD_PRESETS, WorldConfig, resolve_world, world_preset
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


def _to_sensor_frame(points: np.ndarray, boxes: np.ndarray, roll: float, pitch: float) -> Tuple[np.ndarray, np.ndarray]:
    """Level-frame points and boxes in the sensor's own frame of a sweep with attitude ``roll``,
    ``pitch`` (radians; :class:`SensorConfig` ``frame="sensor"``, D-22.31).

    points: (N, 3) float — xyz in metres, level (gravity-aligned) frame centred on the sensor
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]`` in that frame
    Returns (N, 3) float64 points ``p @ A`` (``A = Ry(pitch) Rx(roll)`` turns sensor directions into
    level ones, so its transpose takes level coordinates to the sensor's) and (M, 7) float64 boxes:
    centres turned the same way, sizes kept, yaw the heading of the turned box axis projected on
    the sensor's xy plane — still upright boxes, as Pi3DET's converted labels are (its own yaw term
    is the z Euler angle of the rotation; the two differ by up to about ``(roll**2 + pitch**2) / 2``,
    i.e. 0.0025 rad at 0.05 rad of roll and of pitch).
    """
    a = _attitude_matrix(roll, pitch)
    pts = np.asarray(points, np.float64).reshape(-1, 3) @ a
    b = np.array(boxes, np.float64).reshape(-1, 7)
    if b.shape[0]:
        head = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(b.shape[0])], axis=1) @ a
        b[:, :3] = b[:, :3] @ a
        b[:, 6] = np.arctan2(head[:, 1], head[:, 0])
    return pts, b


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
    if cfg.frame == "sensor":  # D-22.31: the scan as the tilted sensor records it (Pi3DET's frames)
        xyz, boxes = _to_sensor_frame(points[:, :3], boxes, roll, pitch)
        points[:, :3] = xyz
        clutter = _to_sensor_frame(np.zeros((0, 3)), clutter, roll, pitch)[1]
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
    world: a :class:`WorldConfig` or a :data:`WORLD_PRESETS` name (``"default"``, ``"hard"``: compacts
        to vans, trucks / buses as class 2, car-sized clutter; ``"field"``: the hard world with cars
        out to 72 m, D-22.2)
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
    world = resolve_world(world)
    if frame_id is not None and not isinstance(frame_id, str):
        raise TypeError(f"frame_id: expected a str or None, got {type(frame_id).__name__}")
    return Scene(**_scene_fields(cfg, seed, world, frame_id))


def generate_scene_from_boxes(sensor: Union[str, SensorConfig], boxes: Any, seed: int, *,
                              world: Union[str, WorldConfig] = WorldConfig(), frame_id: Optional[str] = None) -> Scene:
    """A scene of exactly the given cars (no clutter), e.g. to re-create a real frame's cars.

    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]`` (docs/method.md §1); only x, y, sizes and yaw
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
    world = resolve_world(world)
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
    world = resolve_world(world)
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
    """Mean box elevation angle (``atan2(z, hypot(x, y))`` of box centres minus origin, docs/method.md §1)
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
