"""Reader of ``../shared/data/aimotive_pandar64`` (35 labelled frames of the aiMotive dataset, Hesai
Pandar64; read its README): the dataset's JSON boxes and body-frame points into the project's
conventions. Lives in ``benchmarks/`` because its JSON is not a format anyone trains on.

Conventions returned (method.md §1): points ``(N, 4)`` float32 ``x, y, z, intensity`` in the
vehicle **body frame** (x forward, y left, z up, the ground near the car at z ~ 0), intensity
scaled from the file's 0-255 to [0, 1] (KITTI's range); the scan origin is the LiDAR position in
that frame (``RT_body_from_M_LIDAR_M``'s translation, about ``(1.157, 0.001, 1.682)`` m) — pass it
as ``origin`` wherever simfuse asks for the sensor position. Boxes ``[x, y, z, dx, dy, dz, yaw]``:
the JSON's ``Origin`` is the box centre, ``Extent X/Y/Z`` length / width / height, yaw the rotation
about z of ``Orientation Quat W/X/Y/Z`` (its roll and pitch, below 1e-6 rad here, are dropped).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import List, NamedTuple

import numpy as np

__all__ = ["AimotiveFrame", "AIMOTIVE_CLASSES", "aimotive_frame_ids", "aimotive_lidar_origin", "read_aimotive_frame"]

#: The ``ObjectType`` values the 35 frames carry (README counts: CAR 175, VAN 70, TRUCK 35).
AIMOTIVE_CLASSES = ("CAR", "VAN", "TRUCK")


class AimotiveFrame(NamedTuple):
    """One labelled frame.

    frame_id: str ("frame_0033643"); points: (N, 4) float32 — body-frame xyz in metres, intensity in [0, 1]
    boxes: (M, 7) float64 — centre, (dx, dy, dz) = (length, width, height), yaw in (-pi, pi]
    names: list of M str — ``ObjectType``; track_ids: (M,) int64 — ``ObjectId``
    origin: (3,) float64 — the LiDAR position in the body frame (metres)
    """

    frame_id: str
    points: np.ndarray
    boxes: np.ndarray
    names: List[str]
    track_ids: np.ndarray
    origin: np.ndarray


def aimotive_frame_ids(root: Path) -> List[str]:
    """The frame ids under ``root/points`` with a box file beside them, sorted."""
    root = Path(root)
    return sorted(p.stem for p in (root / "points").glob("frame_*.npy") if (root / "boxes" / f"{p.stem}.json").is_file())


def aimotive_lidar_origin(root: Path) -> np.ndarray:
    """(3,) float64 — the translation of ``RT_body_from_M_LIDAR_M`` (the LiDAR in the body frame)."""
    path = Path(root) / "calibration" / "extrinsic_matrices.json"
    rt = np.asarray(json.loads(path.read_text())["RT_body_from_M_LIDAR_M"], np.float64)
    if rt.shape != (4, 4) or not np.all(np.isfinite(rt)):
        raise ValueError(f"{path}: RT_body_from_M_LIDAR_M: expected a finite 4 x 4 matrix, got shape {rt.shape}")
    return rt[:3, 3].copy()


def _yaw(w: float, x: float, y: float, z: float) -> float:
    """Rotation about z of a unit quaternion (the z-y-x Euler yaw), wrapped to (-pi, pi]."""
    a = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return math.pi if a == -math.pi else a


def read_aimotive_frame(root: Path, frame_id: str) -> AimotiveFrame:
    """Read ``points/{frame_id}.npy`` and ``boxes/{frame_id}.json`` under ``root`` (module docstring)."""
    root = Path(root)
    raw = np.load(root / "points" / f"{frame_id}.npy")
    if raw.ndim != 2 or raw.shape[1] != 4:
        raise ValueError(f"{frame_id}: expected (N, 4) points x y z intensity, got shape {raw.shape}")
    points = raw.astype(np.float32, copy=True)
    if points.shape[0] and (points[:, 3].min() < 0 or points[:, 3].max() > 255):
        raise ValueError(f"{frame_id}: expected intensity in 0-255, got [{points[:, 3].min()}, {points[:, 3].max()}]")
    points[:, 3] /= 255.0
    objs = json.loads((root / "boxes" / f"{frame_id}.json").read_text())["CapturedObjects"]
    boxes, names, ids = [], [], []
    for o in objs:
        k = "BoundingBox3D "
        q = [float(o[k + f"Orientation Quat {c}"]) for c in "WXYZ"]
        boxes.append([float(o[k + f"Origin {c}"]) for c in "XYZ"] + [float(o[k + f"Extent {c}"]) for c in "XYZ"]
                     + [_yaw(*q)])
        names.append(str(o["ObjectType"]))
        ids.append(int(o["ObjectId"]))
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    if b.size and (not np.all(np.isfinite(b)) or np.any(b[:, 3:6] <= 0)):
        raise ValueError(f"{frame_id}: expected finite boxes with positive extents")
    return AimotiveFrame(frame_id, points, b, names, np.asarray(ids, np.int64), aimotive_lidar_origin(root))
