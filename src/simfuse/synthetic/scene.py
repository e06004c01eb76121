"""The synthetic ``Scene`` record: one LiDAR sweep with its ground truth.

Frame: the *sensor frame, gravity-aligned* — origin at the sensor (so ``origin`` is zeros), +z up,
+x along the platform's heading, ground at ``z = -sensor_height``. The sensor's own roll/pitch
(platform jitter, a drone's downward tilt) changes which directions its beams point, not the axes
of this frame, so every car stays an upright 7-DoF box (docs/method.md §1). See docs/decisions.md. A sensor with
``SensorConfig.frame="sensor"`` records in its own, tilted frame instead (D-22.31): the ground is
then the plane ``z = -sensor_height`` turned by the sweep's roll and pitch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = ["Scene"]


def _frozen(a: np.ndarray, dtype) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Scene:
    """One synthetic sweep.

    points: (N, 4) float32 — x, y, z in metres (sensor frame), intensity in [0, 1]
    boxes: (M, 7) float64 — GT car boxes, docs/method.md §1 convention (centre, dx along heading, yaw)
    labels: (M,) int64 — class ids (1 = car, 2 = truck / bus; only the ``"hard"`` world has 2)
    num_points: (M,) int64 — points inside each GT box (closed in-box test of docs/method.md §1)
    origin: (3,) float64 — sensor position in the frame of ``points`` (zeros)
    platform: preset name (``"vehicle"``, ``"drone"``, ...)
    frame_id: unique id string, e.g. ``"vehicle_000042"``
    sensor_height: metres above the ground plane
    roll, pitch: radians, the sensor attitude used for this sweep (pitch > 0 tilts the beams down)
    clutter_boxes: (K, 7) float64 — tight boxes of the clutter (poles, walls, bushes), for
        false-positive emulation and analysis; not ground truth
    clutter_kinds: (K,) int64 — what each clutter box is, an index into
        :data:`~simfuse.synthetic.CLUTTER_KINDS` (0 pole, 1 wall, 2 bush, 3 pedestrian group,
        4 barrier, 5 hedge, 6 trailer); -1 (unknown) for every box when not given
    seed: the seed the scene was generated from (scenes are deterministic for a seed)

    >>> import numpy as np
    >>> scene = Scene(points=np.zeros((2, 4)), boxes=np.array([[10.0, 0, -1.05, 4.4, 1.8, 1.5, 0]]), labels=[1],
    ...               num_points=[0], origin=np.zeros(3), platform="vehicle", frame_id="vehicle_000000",
    ...               sensor_height=1.8, roll=0.0, pitch=0.0)
    >>> scene.points.dtype, scene.ground_z, scene.points.flags.writeable
    (dtype('float32'), -1.8, False)
    """

    points: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    num_points: np.ndarray
    origin: np.ndarray
    platform: str
    frame_id: str
    sensor_height: float
    roll: float
    pitch: float
    clutter_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    seed: int = 0
    clutter_kinds: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _frozen(self.points, np.float32).reshape(-1, 4))
        object.__setattr__(self, "boxes", _frozen(self.boxes, np.float64).reshape(-1, 7))
        object.__setattr__(self, "labels", _frozen(self.labels, np.int64).reshape(-1))
        object.__setattr__(self, "num_points", _frozen(self.num_points, np.int64).reshape(-1))
        object.__setattr__(self, "origin", _frozen(self.origin, np.float64).reshape(3))
        object.__setattr__(self, "clutter_boxes", _frozen(self.clutter_boxes, np.float64).reshape(-1, 7))
        k = self.clutter_boxes.shape[0]
        kinds = np.full(k, -1) if self.clutter_kinds is None else self.clutter_kinds
        object.__setattr__(self, "clutter_kinds", _frozen(kinds, np.int64).reshape(-1))
        if self.clutter_kinds.shape[0] != k:
            raise ValueError(f"Scene: clutter_kinds must have one entry per row of clutter_boxes ({k}), got "
                             f"{self.clutter_kinds.shape[0]} (pass clutter_kinds=None when replacing clutter_boxes)")
        m = self.boxes.shape[0]
        if self.labels.shape[0] != m or self.num_points.shape[0] != m:
            raise ValueError(
                f"Scene: boxes, labels and num_points must have the same length, got "
                f"{m}, {self.labels.shape[0]}, {self.num_points.shape[0]}"
            )

    @property
    def ground_z(self) -> float:
        """z of the ground plane in the level frame (a ``frame="sensor"`` scan's ground is this
        plane turned by ``roll`` and ``pitch``, D-22.31)."""
        return -float(self.sensor_height)

    def __repr__(self) -> str:  # arrays are too long for the default repr
        return (
            f"Scene(frame_id={self.frame_id!r}, platform={self.platform!r}, points={self.points.shape[0]}, "
            f"boxes={self.boxes.shape[0]}, height={self.sensor_height:.2f} m, "
            f"roll={np.degrees(self.roll):.2f} deg, pitch={np.degrees(self.pitch):.2f} deg)"
        )
