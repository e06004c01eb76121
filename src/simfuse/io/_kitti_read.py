"""Reading KITTI object labels and calib files into LiDAR boxes (docs/method.md §1); the writers and the
on-disk layout are in :mod:`simfuse.io.kitti`, which re-exports every public name of this module.

Label line (KITTI devkit order)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry

``(x, y, z)`` is the box's *bottom* centre in rectified camera coordinates, ``(h, w, l) =
(dz, dy, dx)``; the LiDAR box is ``[x, y, z, dx, dy, dz, yaw]`` with the geometric centre and
``yaw = -ry - pi/2`` wrapped to ``(-pi, pi]`` (OpenPCDet's ``boxes3d_kitti_camera_to_lidar``).
"""

from __future__ import annotations

import math
from typing import List, NamedTuple, Optional

import numpy as np

from .._angles import wrap_angle
from .._atomic import PathLike, as_path

__all__ = ["KittiLabels", "KittiObjects", "KittiFrame", "read_kitti_calibration", "read_kitti_labels",
           "read_kitti_objects", "read_kitti_frame"]


class KittiLabels(NamedTuple):
    """Boxes read back from a KITTI label file.

    boxes: (M, 7) float64 — docs/method.md §1 LiDAR boxes (centre z, dx along heading, yaw)
    names: list of M str — the label lines' ``type`` ("Car", ...); DontCare lines are skipped

    >>> import numpy as np
    >>> lab = KittiLabels(np.zeros((1, 7)), ["Car"])
    >>> lab.boxes.shape, lab.names
    ((1, 7), ['Car'])
    """

    boxes: np.ndarray
    names: List[str]


class KittiObjects(NamedTuple):
    """KITTI objects with the image fields the evaluation needs (:func:`read_kitti_objects`,
    :mod:`simfuse.io.kitti_eval`).

    boxes: (M, 7) float64 — docs/method.md §1 LiDAR boxes; names: list of M str (DontCare skipped)
    bbox: optional (M, 4) float64 — 2D box ``x1 y1 x2 y2`` in image pixels
    truncated: optional (M,) float64 in [0, 1]; occluded: optional (M,) int64 — levels 0..3
    score: optional (M,) float64 — the 16th field of detection files (None in GT files)

    >>> import numpy as np
    >>> obj = KittiObjects(np.zeros((1, 7)), ["Car"])
    >>> obj.names, obj.bbox is None
    (['Car'], True)
    """

    boxes: np.ndarray
    names: List[str]
    bbox: Optional[np.ndarray] = None
    truncated: Optional[np.ndarray] = None
    occluded: Optional[np.ndarray] = None
    score: Optional[np.ndarray] = None


def read_kitti_calibration(calib_path: PathLike) -> dict:
    """Parse a KITTI calib file into float64 arrays (``P0..P3`` (3, 4), ``R0_rect`` (3, 3),
    ``Tr_velo_to_cam`` (3, 4), ``Tr_imu_to_velo`` (3, 4) where present).

    >>> import os, tempfile
    >>> import numpy as np
    >>> from simfuse.synthetic import Scene
    >>> from simfuse.io import kitti_calibration, write_kitti_dataset
    >>> box = [10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]
    >>> scene = Scene(np.float32([[10, 0, -1, 0.5]]), [box], [1], [1], np.zeros(3), "vehicle", "f0", 1.8, 0, 0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     base = write_kitti_dataset([scene], d)
    ...     calib = read_kitti_calibration(base / "calib" / "000000.txt")
    >>> bool(np.allclose(calib["Tr_velo_to_cam"], kitti_calibration()["Tr_velo_to_cam"]))
    True
    """
    path = as_path(calib_path, "calib_path")
    out = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        key = key.strip()
        nums = np.array([float(v) for v in vals.split()], dtype=np.float64)
        if key == "R0_rect" or key == "R_rect":
            if nums.size != 9:
                raise ValueError(f"calib_path: {path}: R0_rect needs 9 values, got {nums.size}")
            out["R0_rect"] = nums.reshape(3, 3)
        elif nums.size == 12:
            out[key] = nums.reshape(3, 4)
    for key in ("R0_rect", "Tr_velo_to_cam"):
        if key not in out:
            raise ValueError(f"calib_path: {path}: missing {key}")
    return out


def _velo_to_rect(calib: dict, xyz: np.ndarray) -> np.ndarray:
    hom = np.hstack([xyz, np.ones((xyz.shape[0], 1))])
    return (calib["R0_rect"] @ (calib["Tr_velo_to_cam"] @ hom.T)).T


def _lidar_to_cam(calib: dict) -> np.ndarray:
    """(4, 4) ``R0_rect @ Tr_velo_to_cam`` (MMDetection3D's ``lidar2cam``)."""
    tr = np.vstack([calib["Tr_velo_to_cam"], [0.0, 0.0, 0.0, 1.0]])
    r0 = np.eye(4)
    r0[:3, :3] = calib["R0_rect"]
    return r0 @ tr


def _camera_boxes_to_lidar(cam: np.ndarray, lidar2cam: np.ndarray) -> np.ndarray:
    """KITTI camera boxes to LiDAR boxes (docs/method.md §1).

    cam: (M, 7) float — ``[x, y, z, l, h, w, ry]``: bottom centre in the rectified camera frame
      (metres), sizes, rotation about the camera's y axis (KITTI labels; MMDetection3D's
      ``CameraInstance3DBoxes``)
    lidar2cam: (4, 4) float — ``R0_rect @ Tr_velo_to_cam``
    Returns (M, 7) float64 ``[x, y, z, dx, dy, dz, yaw]``, geometric centre, yaw = -ry - pi/2 wrapped.
    """
    cam = np.asarray(cam, np.float64).reshape(-1, 7)
    hom = np.hstack([cam[:, :3], np.ones((cam.shape[0], 1))])
    xyz = (np.linalg.inv(np.asarray(lidar2cam, np.float64)) @ hom.T).T[:, :3]
    xyz[:, 2] += cam[:, 4] / 2.0
    return np.column_stack([xyz, cam[:, 3], cam[:, 5], cam[:, 4], wrap_angle(-cam[:, 6] - np.pi / 2.0)])


def read_kitti_labels(label_path: PathLike, calib_path: PathLike) -> KittiLabels:
    """Read a KITTI label file into LiDAR boxes (docs/method.md §1) using its calib file.

    label_path: a ``label_2/*.txt`` file (15 or 16 fields a line; DontCare lines skipped)
    calib_path: the matching ``calib/*.txt`` (``R0_rect`` and ``Tr_velo_to_cam`` are used)

    The bottom centre is mapped to the LiDAR frame through ``inv(R0_rect @ Tr_velo_to_cam)``,
    then ``z += h/2``; ``(dx, dy, dz) = (l, w, h)``; ``yaw = -ry - pi/2`` wrapped to ``(-pi, pi]``
    (the OpenPCDet ``boxes3d_kitti_camera_to_lidar`` conversion).

    >>> import os, tempfile
    >>> import numpy as np
    >>> from simfuse.synthetic import Scene
    >>> from simfuse.io import kitti_calibration, write_kitti_dataset
    >>> box = [10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]
    >>> scene = Scene(np.float32([[10, 0, -1, 0.5]]), [box], [1], [1], np.zeros(3), "vehicle", "f0", 1.8, 0, 0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     base = write_kitti_dataset([scene], d)
    ...     lab = read_kitti_labels(base / "label_2" / "000000.txt", base / "calib" / "000000.txt")
    >>> lab.names, bool(np.allclose(lab.boxes, [box], atol=1e-6))  # round trip
    (['Car'], True)
    """
    obj = read_kitti_objects(label_path, calib_path)
    return KittiLabels(obj.boxes, obj.names)


def read_kitti_objects(label_path: PathLike, calib_path: PathLike) -> KittiObjects:
    """:func:`read_kitti_labels` plus the 2D box, truncation, occlusion and (16-field detection
    files) score of every object, for the KITTI difficulty levels (:mod:`simfuse.io.kitti_eval`).

    >>> import os, tempfile
    >>> import numpy as np
    >>> from simfuse.synthetic import Scene
    >>> from simfuse.io import kitti_calibration, write_kitti_dataset
    >>> scene = Scene(np.float32([[10, 0, -1, 0.5]]), [[10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]], [1], [1], np.zeros(3),
    ...               "vehicle", "f0", 1.8, 0, 0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     base = write_kitti_dataset([scene], d)
    ...     obj = read_kitti_objects(base / "label_2" / "000000.txt", base / "calib" / "000000.txt")
    >>> obj.names, obj.bbox.shape, obj.occluded.tolist(), obj.score is None
    (['Car'], (1, 4), [0], True)
    """
    lpath = as_path(label_path, "label_path")
    calib = read_kitti_calibration(calib_path)
    names: List[str] = []
    rows = []
    for n, line in enumerate(lpath.read_text().splitlines()):
        f = line.split()
        if not f:
            continue
        if len(f) not in (15, 16):
            raise ValueError(f"label_path: {lpath}: line {n + 1}: expected 15 or 16 fields, got {len(f)}")
        if f[0] == "DontCare":
            continue
        names.append(f[0])
        try:
            # truncated occluded alpha x1 y1 x2 y2 h w l x y z ry [score]
            rows.append([float(v) for v in f[1:]] + ([math.nan] if len(f) == 15 else []))
        except ValueError:
            raise ValueError(f"label_path: {lpath}: line {n + 1}: non-numeric field in {line!r}") from None
    if not rows:
        return KittiObjects(np.zeros((0, 7)), names, np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), None)
    a = np.array(rows, dtype=np.float64)
    # h w l x y z ry -> the camera box [x, y, z, l, h, w, ry]
    boxes = _camera_boxes_to_lidar(a[:, [10, 11, 12, 9, 7, 8, 13]], _lidar_to_cam(calib))
    score = None if np.isnan(a[:, 14]).all() else a[:, 14].copy()
    return KittiObjects(boxes, names, a[:, 3:7].copy(), a[:, 0].copy(), a[:, 1].astype(np.int64), score)


class KittiFrame(NamedTuple):
    """One labelled KITTI frame in the LiDAR frame (:func:`read_kitti_frame`).

    frame_id: str — the file stem ("000008")
    points: (N, 4) float32 — x, y, z in metres in the LiDAR frame (origin at the sensor), reflectance in [0, 1]
    boxes: (M, 7) float64 — docs/method.md §1 LiDAR boxes (geometric centre, dx along heading, yaw)
    names: list of M str — the label lines' ``type`` ("Car", "Van", ...; DontCare skipped)

    >>> import numpy as np
    >>> f = KittiFrame("000000", np.zeros((2, 4), np.float32), np.zeros((1, 7)), ["Car"])
    >>> f.points.shape, f.names
    ((2, 4), ['Car'])
    """

    frame_id: str
    points: np.ndarray
    boxes: np.ndarray
    names: List[str]


def read_kitti_frame(root: PathLike, frame_id: str) -> KittiFrame:
    """Read ``velodyne/{frame_id}.bin``, ``label_2/{frame_id}.txt`` and ``calib/{frame_id}.txt``
    under ``root`` (a KITTI ``training`` directory) into LiDAR-frame points and boxes.

    root: the directory holding ``velodyne/``, ``label_2/``, ``calib/``
    frame_id: the frame's file stem, e.g. ``"000008"``
    Boxes as :func:`read_kitti_labels` (OpenPCDet's camera-to-LiDAR conversion). The scan's
    reflectance column is returned as stored (KITTI's is in [0, 1]); a ``.bin`` whose size is not
    a multiple of 4 float32 is a ``ValueError``.

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.synthetic import Scene
    >>> from simfuse.io import write_kitti_dataset
    >>> box = [10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]
    >>> scene = Scene(np.float32([[10, 0, -1, 0.5]]), [box], [1], [1], np.zeros(3), "vehicle", "f0", 1.8, 0, 0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     f = read_kitti_frame(write_kitti_dataset([scene], d), "000000")
    >>> f.points.tolist(), f.names, bool(np.allclose(f.boxes, [box], atol=1e-6))
    ([[10.0, 0.0, -1.0, 0.5]], ['Car'], True)
    """
    base = as_path(root, "root")
    if not isinstance(frame_id, str) or not frame_id or "/" in frame_id:
        raise ValueError(f"frame_id: expected a file stem like '000008', got {frame_id!r}")
    velo = base / "velodyne" / f"{frame_id}.bin"
    if not velo.is_file():
        raise ValueError(f"root: no scan {velo} (expected velodyne/, label_2/, calib/ under {base})")
    raw = np.fromfile(velo, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"root: {velo}: expected float32 x y z reflectance rows (a multiple of 4 values), "
                         f"got {raw.size} values")
    obj = read_kitti_objects(base / "label_2" / f"{frame_id}.txt", base / "calib" / f"{frame_id}.txt")
    return KittiFrame(frame_id, raw.reshape(-1, 4), obj.boxes, obj.names)
