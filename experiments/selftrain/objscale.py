"""Object-size baselines of the field (issue 22): statistical normalisation (SN) and random object
scaling (ROS), re-implemented from ST3D's augmentor (github.com/CVMI-Lab/ST3D,
``pcdet/datasets/augmentor/augmentor_utils.py``: ``normalize_object_size`` and
``scale_pre_object``; the ranges from ``tools/cfgs/da-nuscenes-kitti_models/secondiou/
secondiou_old_anchor_{sn,ros}.yaml``). No upstream code is copied.

- :func:`normalize_object_size` — SN (Wang et al., "Train in Germany, Test in the USA", CVPR 2020):
  every source box grows or shrinks by the fixed size residual ``target mean - source mean``
  (l, w, h), the points inside it are scaled with it about the box centre, the centre is lifted by
  half the height residual (the bottom stays on the road), and, when a residual is positive, the
  background points that the enlarged box now covers are removed.
- :func:`random_object_scaling` — ROS: per box, one uniform factor from ``scale_range`` for all
  three sizes (the first of ``num_try`` draws whose scaled box overlaps no other box in BEV), the
  points inside scaled with it, the same bottom rule and background removal when it grows.
- :func:`size_residual` — ``CAR_SIZE_STATS[target] - CAR_SIZE_STATS[source]``, ST3D's ``SIZE_RES``.

Both take ``points: (N, 3+C) float32 — xyz in metres, then C features`` and ``boxes: (M, 7)
float64 — [x, y, z, dx, dy, dz, yaw]`` (z = box centre) and return new arrays (inputs untouched).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

import simfuse
from simfuse.boxes import points_from_box_frame, points_to_box_frame

__all__ = ["ROS_RANGE", "DATASET_OF_SENSOR", "normalize_object_size", "random_object_scaling", "size_residual",
           "dataset_of", "size_shifted_worlds"]

ROS_RANGE: Tuple[float, float] = (0.75, 1.0)
"""ST3D's ``SCALE_UNIFORM_NOISE`` of its nuScenes -> KITTI source-training ROS configs
(``secondiou_old_anchor_ros.yaml``, ``pvrcnn_old_anchor_ros.yaml``): shrink-only, because KITTI
cars are smaller than nuScenes' and Waymo's."""


def _check(points, boxes) -> Tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points)
    b = np.asarray(boxes, np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points: expected (N, 3+C), got shape {p.shape}")
    if b.ndim != 2 or b.shape[1] != 7:
        raise ValueError(f"boxes: expected (M, 7), got shape {b.shape}")
    return np.array(p, copy=True), np.array(b, copy=True)


def _scale_object(points: np.ndarray, box: np.ndarray, new_lwh: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Scale the points inside ``box`` to ``new_lwh`` (per axis, about the centre, in the box frame),
    lift the centre by half the height change; drop the background points the grown box covers."""
    inside = simfuse.points_in_boxes_mask(points, box[None])[0]
    scale = new_lwh / box[3:6]
    local = points_to_box_frame(points[inside], box)
    local[:, :3] = local[:, :3] * scale
    new_box = box.copy()
    new_box[3:6] = new_lwh
    new_box[2] = box[2] + (new_lwh[2] - box[5]) / 2.0
    # the points go back about the *lifted* centre, as ST3D adds the shifted centre back
    out = points.copy()
    out[inside] = points_from_box_frame(local, new_box)
    if (scale > 1.0).any():
        now = simfuse.points_in_boxes_mask(out, new_box[None])[0]
        out = out[~(now & ~inside)]
    return out, new_box


def normalize_object_size(points, boxes, size_res: Sequence[float]) -> Tuple[np.ndarray, np.ndarray]:
    """SN: every box's (l, w, h) plus ``size_res`` (3,) metres, its points scaled with it.

    Boxes whose new size would be negative are left unchanged (ST3D masks them out of training;
    ours keeps them as they are — the synthetic sizes never get there). Returns (points, boxes).

    >>> p = np.array([[1.0, 0.5, 0.25, 1.0]], np.float32)        # inside a 4 x 2 x 1 box at the origin
    >>> q, b = normalize_object_size(p, np.array([[0, 0, 0.5, 4, 2, 1, 0.0]]), (-2.0, -1.0, 0.0))
    >>> q.tolist(), b.tolist()
    ([[0.5, 0.25, 0.25, 1.0]], [[0.0, 0.0, 0.5, 2.0, 1.0, 1.0, 0.0]])
    """
    p, b = _check(points, boxes)
    res = np.asarray(size_res, np.float64).reshape(-1)
    if res.shape != (3,) or not np.isfinite(res).all():
        raise ValueError(f"size_res: expected 3 finite metres (l, w, h), got {size_res!r}")
    for k in range(b.shape[0]):
        new = b[k, 3:6] + res
        if (new <= 0).any():
            continue
        p, b[k] = _scale_object(p, b[k], new)
    return p, b


def random_object_scaling(points, boxes, rng: np.random.Generator, scale_range: Sequence[float] = ROS_RANGE,
                          num_try: int = 50) -> Tuple[np.ndarray, np.ndarray]:
    """ROS: per box a factor ~ U(scale_range) for l, w and h; the first of ``num_try`` draws whose
    scaled box has BEV IoU 0 with every other (current) box; a box without such a draw is left
    alone. Returns (points, boxes).

    rng: the training's generator (draws ``(M, num_try)`` factors per call, as ST3D draws per scan).
    """
    p, b = _check(points, boxes)
    lo, hi = (float(v) for v in scale_range)
    if not 0 < lo <= hi:
        raise ValueError(f"scale_range: expected 0 < low <= high, got {scale_range!r}")
    m = b.shape[0]
    noise = rng.uniform(lo, hi, size=(m, num_try))
    for k in range(m):
        trial = np.repeat(b[k:k + 1], num_try, axis=0)
        trial[:, 3:6] *= noise[k][:, None]
        if m > 1:
            others = np.delete(b, k, axis=0)
            free = np.nonzero(simfuse.iou_bev(trial, others).max(axis=1) == 0)[0]
            if free.size == 0:
                continue
            j = int(free[0])
        else:
            j = 0
        p, b[k] = _scale_object(p, b[k], b[k, 3:6] * noise[k, j])
    return p, b


def size_residual(source: str, target: str) -> np.ndarray:
    """ST3D's ``SIZE_RES`` for a dataset pair: ``CAR_SIZE_STATS[target] - CAR_SIZE_STATS[source]``,
    (3,) metres (l, w, h), from ``simfuse.synthetic.CAR_SIZE_STATS`` (the published per-dataset means
    cited in docs/synthetic_world.md)."""
    from simfuse.synthetic import CAR_SIZE_STATS

    for n, v in (("source", source), ("target", target)):
        if v not in CAR_SIZE_STATS:
            raise ValueError(f"{n}: expected one of {sorted(CAR_SIZE_STATS)}, got {v!r}")
    return np.asarray(CAR_SIZE_STATS[target], np.float64) - np.asarray(CAR_SIZE_STATS[source], np.float64)


DATASET_OF_SENSOR = {"nuscenes_hdl32": "nuscenes", "kitti_hdl64": "kitti", "waymo_top64": "waymo"}
"""The dataset whose car sizes a sensor preset's scenes carry in a size-shifted transfer
(``--size-shift``; ``simfuse.synthetic.car_sizes``). Pi3DET's platforms (vehicle, drone,
quadruped) record the same streets, so a cross-platform transfer has no size shift."""


def dataset_of(sensor: str) -> str:
    """:data:`DATASET_OF_SENSOR` of a sensor preset name; ValueError naming the known ones."""
    if sensor not in DATASET_OF_SENSOR:
        raise ValueError(f"sensor: a size-shifted transfer needs a dataset-like preset "
                         f"({sorted(DATASET_OF_SENSOR)}), got {sensor!r}")
    return DATASET_OF_SENSOR[sensor]


def size_shifted_worlds(world: str, source: str, target: str):
    """(source WorldConfig, target WorldConfig, SN size residual (3,)) of a size-shifted transfer:
    the ``world`` preset with each side's car sizes from ``simfuse.synthetic.car_sizes(dataset)``
    and ``size_residual(source dataset, target dataset)``."""
    from simfuse.synthetic import car_sizes, world_preset

    ds, dt = dataset_of(source), dataset_of(target)
    return (world_preset(world, **car_sizes(ds)), world_preset(world, **car_sizes(dt)), size_residual(ds, dt))
