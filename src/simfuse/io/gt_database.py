"""Read ground-truth databases into :class:`simfuse.memory.SourceInstance` records.

The Object Memory (docs/method.md §2.3) is built from labeled source objects. Detection codebases
already cut those objects out of their training scans into a *gt database*; these readers turn
each record back into the points inside its box in the source sensor frame:

- OpenPCDet (``*_dbinfos_*.pkl`` + ``gt_database*/*.bin``): points stored relative to the box
  *centre* (translated, not rotated); KITTI 4 columns ``[x, y, z, intensity]``, nuScenes 5
  ``[x, y, z, intensity (0-255), time_lag]``, 9-D boxes with velocity (dropped here).
- MMDetection3D (``{prefix}_dbinfos_train.pkl`` + ``{prefix}_gt_database/*.bin``): boxes and
  points relative to the box *bottom* centre (``z_bottom = z - dz/2``).
- synthetic :class:`~simfuse.synthetic.Scene` objects (:func:`instances_from_scenes`).

The source origin is the sensor, ``(0, 0, 0)``, in the unshifted source frame the database was cut
in (integration notes §1.7). Features are kept as stored; harmonising feature columns between
source and target is the repair step's job.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Union

import numpy as np

from .._validation import check_int

__all__ = [
    "read_dbinfos",
    "iter_openpcdet_gt_database",
    "iter_mmdet3d_gt_database",
    "instances_from_scenes",
]

PathLike = Union[str, os.PathLike]


def _source_instance():
    # Imported lazily so that simfuse.io does not pull in the memory module (and hnswlib).
    from ..memory import SourceInstance

    return SourceInstance


def read_dbinfos(path: PathLike) -> Dict[str, List[dict]]:
    """Load a ``*_dbinfos_*.pkl``: ``{class_name: [record, ...]}``.

    Raises ``ValueError`` naming the file when it is missing, not a pickle, or not that layout.

    path: a ``*_dbinfos_*.pkl`` file.

    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     read_dbinfos(os.path.join(d, "missing.pkl"))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    ValueError: dbinfos: file not found: .../missing.pkl
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"dbinfos: file not found: {path}")
    try:
        with open(path, "rb") as f:
            infos = pickle.load(f)
    except Exception as exc:
        raise ValueError(f"dbinfos: cannot unpickle {path}: {type(exc).__name__}: {exc}") from None
    if not isinstance(infos, dict) or not all(isinstance(v, list) for v in infos.values()):
        raise ValueError(f"dbinfos: {path} is not a gt-database index (expected dict class_name -> list of records)")
    return infos


_REQUIRED = ("name", "path", "box3d_lidar", "num_points_in_gt")


def _load_points(file: Path, num_features: int, expected: Optional[int]) -> np.ndarray:
    if not file.is_file():
        raise ValueError(f"gt database: point file not found: {file}")
    raw = np.fromfile(file, dtype=np.float32)
    if raw.size % num_features == 0 and (expected is None or raw.size // num_features == expected):
        return raw.reshape(-1, num_features)
    # OpenPCDet's loader falls back to float64 when the float32 count does not match.
    raw64 = np.fromfile(file, dtype=np.float64)
    if raw64.size % num_features == 0 and (expected is None or raw64.size // num_features == expected):
        return raw64.reshape(-1, num_features).astype(np.float32)
    raise ValueError(
        f"gt database: {file} holds {raw.size} float32 values, not num_points_in_gt={expected} "
        f"x {num_features} features (wrong num_point_features or a truncated file)"
    )


def _fakelidar_to_lidar(box: np.ndarray) -> np.ndarray:
    # ST3D's old "fake-lidar" boxes are [x, y, z_bottom, w, l, h, r].
    x, y, zb, w, l, h, r = box[:7]
    return np.array([x, y, zb + h / 2.0, l, w, h, -(r + np.pi / 2.0)], dtype=np.float64)


def _iter_gt_database(
    dbinfos: PathLike,
    root: Optional[PathLike],
    *,
    classes: Optional[Sequence[str]],
    min_points: int,
    num_point_features: int,
    bottom_center: bool,
    fakelidar: bool,
) -> Iterator[Any]:
    SourceInstance = _source_instance()
    dbinfos = Path(dbinfos)
    root = Path(root) if root is not None else dbinfos.parent
    min_points = check_int(min_points, "min_points", minimum=0)
    num_point_features = check_int(num_point_features, "num_point_features", minimum=3)
    infos = read_dbinfos(dbinfos)
    if classes is None:
        classes = sorted(infos)
    classes = list(classes)
    if not classes:
        raise ValueError("classes: expected at least one class name, got an empty list")
    missing = [c for c in classes if c not in infos]
    if missing:
        raise ValueError(f"classes: {missing} not in {dbinfos} (it has {sorted(infos)})")
    for label, name in enumerate(classes, start=1):
        for rec_no, rec in enumerate(infos[name]):
            absent = [k for k in _REQUIRED if k not in rec]
            if absent:
                raise ValueError(f"gt database: record {rec_no} of class {name!r} in {dbinfos} lacks keys {absent}")
            n_stored = int(rec["num_points_in_gt"])
            if n_stored < max(min_points, 1):
                continue
            box = np.asarray(rec["box3d_lidar"], dtype=np.float64).reshape(-1)
            if box.size < 7 or not np.all(np.isfinite(box[:7])):
                raise ValueError(f"gt database: record {rec_no} of class {name!r}: bad box3d_lidar {box.tolist()}")
            pts = _load_points(root / rec["path"], num_point_features, n_stored)
            pts = np.array(pts, dtype=np.float32, copy=True)
            # Points are relative to the *stored* box position; add it back before any conversion.
            pts[:, :3] += box[:3].astype(np.float32)
            if fakelidar:
                box7 = _fakelidar_to_lidar(box)
            else:
                box7 = box[:7].copy()
                if bottom_center:
                    box7[2] += box7[5] / 2.0
            if np.any(box7[3:6] <= 0):
                raise ValueError(f"gt database: record {rec_no} of class {name!r}: non-positive size {box7[3:6].tolist()}")
            frame = rec.get("image_idx", rec.get("sample_idx", ""))
            yield SourceInstance(
                points=pts,
                box=box7,
                label=label,
                origin=np.zeros(3),
                frame_id=str(frame),
                box_index=int(rec.get("gt_idx", rec_no)),
            )


def iter_openpcdet_gt_database(
    dbinfos: PathLike,
    root: Optional[PathLike] = None,
    *,
    classes: Optional[Sequence[str]] = None,
    min_points: int = 1,
    num_point_features: int = 4,
    fakelidar: bool = False,
) -> Iterator[Any]:
    """Yield a ``SourceInstance`` per record of an OpenPCDet gt database.

    dbinfos: path of ``kitti_dbinfos_train.pkl`` / ``nuscenes_dbinfos_10sweeps_withvelo.pkl``
    root: directory the records' ``path`` is relative to (default: the pkl's directory)
    classes: class names to keep, in label order (label = position + 1); default all, sorted
    min_points: skip records with ``num_points_in_gt`` below this (at least 1: empty entries
        cannot be encoded, docs/method.md §2.1)
    num_point_features: columns per stored point (KITTI 4, nuScenes 5, Waymo 5/6)
    fakelidar: boxes are ST3D's old ``[x, y, z_bottom, w, l, h, r]`` layout

    Example (a database written from one hand-made scene):
        >>> import tempfile
        >>> import numpy as np
        >>> from simfuse.io import write_openpcdet_gt_database
        >>> from simfuse.synthetic import Scene
        >>> pts = np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3], [30, 0, 0, 0.1]])
        >>> box = [10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]
        >>> scene = Scene(pts, [box], [1], [2], np.zeros(3), "vehicle", "f0", 1.8, 0.0, 0.0)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     dbinfos = write_openpcdet_gt_database([scene], d)
        ...     instances = list(iter_openpcdet_gt_database(dbinfos, classes=["Car"]))
        >>> [(i.label, i.frame_id, i.points.shape) for i in instances]
        [(1, '000000', (2, 4))]
        >>> bool(np.allclose(instances[0].points, pts[:2], atol=1e-5)), bool(np.allclose(instances[0].box, box))
        (True, True)
    """
    return _iter_gt_database(dbinfos, root, classes=classes, min_points=min_points,
                             num_point_features=num_point_features, bottom_center=False, fakelidar=fakelidar)


def iter_mmdet3d_gt_database(
    dbinfos: PathLike,
    root: Optional[PathLike] = None,
    *,
    classes: Optional[Sequence[str]] = None,
    min_points: int = 1,
    num_point_features: int = 4,
) -> Iterator[Any]:
    """Yield a ``SourceInstance`` per record of an MMDetection3D gt database.

    Same arguments as :func:`iter_openpcdet_gt_database`; boxes and points are stored relative to
    the box bottom centre and converted here to the centre convention of docs/method.md §1.

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.io import write_mmdet3d_gt_database
    >>> from simfuse.synthetic import Scene
    >>> pts = np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3], [30, 0, 0, 0.1]])
    >>> box = [10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]
    >>> scene = Scene(pts, [box], [1], [2], np.zeros(3), "vehicle", "f0", 1.8, 0.0, 0.0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     (inst,) = iter_mmdet3d_gt_database(write_mmdet3d_gt_database([scene], d))
    >>> inst.label, inst.frame_id, bool(np.allclose(inst.box, box))
    (1, '0', True)
    >>> bool(np.allclose(inst.points, pts[:2], atol=1e-5))  # back in the sensor frame
    True
    """
    return _iter_gt_database(dbinfos, root, classes=classes, min_points=min_points,
                             num_point_features=num_point_features, bottom_center=True, fakelidar=False)


def instances_from_scenes(scenes: Iterable[Any], *, min_points: int = 1,
                          context_margin: Optional[float] = 0.3) -> Iterator[Any]:
    """Yield a ``SourceInstance`` per GT box of synthetic scenes (points inside the box, all
    feature columns; origin = the scene's sensor origin).

    context_margin: the whole scan is at hand, so each instance also carries ``context`` = the
        points inside its box enlarged by this margin, which the descriptor uses for sparse
        entries exactly as for queries (docs/method.md §2.1 step 2; default = ``sparse_margin``).
        ``None`` leaves ``context`` unset (the behaviour of gt-database imports).

    >>> import numpy as np
    >>> from simfuse.synthetic import Scene
    >>> pts = np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3], [12.3, 0, -1, 0.1]])
    >>> boxes = [[10, 0, -1.05, 4.4, 1.8, 1.5, 0], [30, 0, -1.05, 4.4, 1.8, 1.5, 0]]  # the 2nd box is empty
    >>> scene = Scene(pts, boxes, [1, 1], [2, 0], np.zeros(3), "vehicle", "f0", 1.8, 0.0, 0.0)
    >>> [(i.frame_id, i.box_index, len(i.points), len(i.context)) for i in instances_from_scenes([scene])]
    [('f0', 0, 2, 3)]
    """
    from ..boxes import enlarge_boxes, points_in_boxes_mask

    SourceInstance = _source_instance()
    min_points = check_int(min_points, "min_points", minimum=1)
    for scene in scenes:
        inside = points_in_boxes_mask(scene.points, scene.boxes)
        grown = (points_in_boxes_mask(scene.points, enlarge_boxes(scene.boxes, context_margin))
                 if context_margin is not None and scene.boxes.shape[0] else None)
        for j in range(scene.boxes.shape[0]):
            pts = scene.points[inside[j]]
            if pts.shape[0] < min_points:
                continue
            yield SourceInstance(
                points=np.array(pts, dtype=np.float32, copy=True),
                box=np.array(scene.boxes[j], dtype=np.float64, copy=True),
                label=int(scene.labels[j]),
                origin=np.array(scene.origin, dtype=np.float64, copy=True),
                frame_id=scene.frame_id,
                box_index=j,
                context=None if grown is None else np.array(scene.points[grown[j]], dtype=np.float32, copy=True),
            )
