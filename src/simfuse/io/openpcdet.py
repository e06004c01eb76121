"""OpenPCDet's ground-truth database (the object-memory source format, integration notes §3.1).

:func:`write_openpcdet_gt_database` writes what ``create_groundtruth_database`` of OpenPCDet's
KITTI or nuScenes dataset writes, so that a reader of real OpenPCDet databases can be tested on
synthetic scenes:

``dataset="kitti"``::

    root/kitti_dbinfos_train.pkl
    root/gt_database/{image_idx}_{name}_{i}.bin      float32 (n, 4): x y z (minus the box centre), intensity

``dataset="nuscenes"``::

    root/nuscenes_dbinfos_10sweeps_withvelo.pkl
    root/gt_database_10sweeps_withvelo/{idx}_{name}_{i}.bin
                                                     float32 (n, 5): x y z (minus the box centre),
                                                     intensity * 255, time lag 0

The pickle is a dict ``class name -> list of records``, one record per GT box (boxes with no
points included, ``num_points_in_gt = 0``, as OpenPCDet does); frames are numbered by their
position in ``scenes``. Record keys and types:

===================  =========================================  ==========================
key                  kitti                                      nuscenes
===================  =========================================  ==========================
name                 str ``"Car"`` / ``"Truck"``                str ``"car"`` / ``"truck"``
path                 str, relative to root                      str, relative to root
image_idx            str ``"000123"``                           int ``123``
gt_idx               int, the box's row in ``scene.boxes``      int
box3d_lidar          (7,) float64, docs/method.md §1 (centre z)      (9,) float64, + vx = vy = 0
num_points_in_gt     int                                        int
difficulty           int 0 (see below)                          — (absent)
bbox                 (4,) float64, placeholder 2D box           — (absent)
score                float -1.0 (GT)                            — (absent)
===================  =========================================  ==========================

Points of box i are the scan points inside it by the closed in-box test of docs/method.md §1, all of
them (not FOV-cropped), translated by the box centre and not rotated. ``difficulty`` is 0 for
every object: the synthetic world has no image, so KITTI's image-based difficulty does not
exist, and 0 survives OpenPCDet's default ``filter_by_difficulty: [-1]``. ``bbox`` is the
placeholder projection of :mod:`simfuse.io.kitti`.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional

import numpy as np

from ..boxes import points_in_boxes_mask
from ..synthetic.scene import Scene
from .._atomic import PathLike, _batch, as_path
from .kitti import _check_class_labels, _check_scenes, _class_names, _image_boxes, kitti_calibration

__all__ = ["write_openpcdet_gt_database", "OPENPCDET_LAYOUTS"]

#: dataset -> (dbinfos file name, database directory, point columns, default class name)
OPENPCDET_LAYOUTS = {
    "kitti": ("kitti_dbinfos_train.pkl", "gt_database", 4, "Car"),
    "nuscenes": ("nuscenes_dbinfos_10sweeps_withvelo.pkl", "gt_database_10sweeps_withvelo", 5, "car"),
}


def _in_box_masks(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``(M, N) bool``: point n inside box m (closed in-box test of docs/method.md §1)."""
    return np.asarray(points_in_boxes_mask(points, boxes), dtype=bool).reshape(boxes.shape[0], points.shape[0])


def _object_points(scene: Scene, mask: np.ndarray, ref: np.ndarray, columns: int) -> np.ndarray:
    """float32 (n, columns): the masked points, xyz minus ``ref`` (computed in float64), then
    intensity (x 255 for 5-column nuScenes-style points) and a zero time lag."""
    pts = scene.points[mask]
    out = np.zeros((pts.shape[0], columns), dtype=np.float32)
    out[:, :3] = (pts[:, :3].astype(np.float64) - ref[None, :3]).astype(np.float32)
    out[:, 3] = pts[:, 3] * np.float32(255.0) if columns == 5 else pts[:, 3]
    return out


def _each_checked_scene(scenes: Any) -> Iterator[Scene]:
    """The scenes one by one, each checked as :func:`~simfuse.io.kitti._check_scenes` and
    :func:`~simfuse.io.kitti._check_class_labels` check a list; raises at the end when there were none."""
    if isinstance(scenes, Scene) or isinstance(scenes, (str, bytes)) or not isinstance(scenes, Iterable):
        _check_scenes(scenes)  # raises the TypeError
    n = 0
    for i, scene in enumerate(scenes):
        _check_scenes([scene], name=f"scenes[{i}]")
        _check_class_labels([scene], name=f"scenes[{i}]")
        n += 1
        yield scene
    if n == 0:
        raise ValueError("scenes: expected at least one Scene, got an empty sequence")


def write_openpcdet_gt_database(
    scenes: Iterable[Scene], root: PathLike, *, dataset: str = "kitti", class_name: Optional[str] = None,
    truck_name: Optional[str] = None,
) -> Path:
    """Write an OpenPCDet gt database of the scenes' GT boxes; returns the dbinfos pkl path.

    scenes: non-empty iterable of :class:`~simfuse.synthetic.Scene` (GT labels 1 = car or 2 =
        truck / bus); consumed one scene at a time, so a generator can stream a nuScenes-sized
        database (hundreds of thousands of objects) without holding every scan in memory
    root: the data root (created if missing); layout and record keys in the module docstring
    dataset: ``"kitti"`` or ``"nuscenes"``
    class_name: the name of class 1 (default ``"Car"`` for kitti, ``"car"`` for nuscenes)
    truck_name: the name of class 2 (default ``"Truck"`` for kitti, ``"truck"`` for nuscenes)

    Atomic: the database directory is written into a temp directory and swapped in (replacing an
    earlier one), then the pkl, written to a temp file beforehand, is renamed into place last.

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.io import read_dbinfos
    >>> from simfuse.synthetic import Scene
    >>> scene = Scene(np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3], [30, 0, 0, 0.1]]),
    ...               [[10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]], [1], [2], np.zeros(3), "vehicle", "f0", 1.8, 0, 0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     infos = read_dbinfos(write_openpcdet_gt_database([scene], d))
    >>> rec = infos["Car"][0]
    >>> rec["path"], rec["image_idx"], rec["num_points_in_gt"], rec["box3d_lidar"].shape
    ('gt_database/000000_Car_0.bin', '000000', 2, (7,))
    """
    if dataset not in OPENPCDET_LAYOUTS:
        raise ValueError(f"dataset: expected one of {sorted(OPENPCDET_LAYOUTS)}, got {dataset!r}")
    pkl_name, db_dir, columns, _ = OPENPCDET_LAYOUTS[dataset]
    scenes = _each_checked_scene(scenes)
    names = _class_names(class_name, truck_name, dataset)
    root = as_path(root, "root")
    calib = kitti_calibration()
    infos: dict = {}
    with _batch() as batch:
        tmp_dir = batch.directory(root / db_dir)
        for idx, scene in enumerate(scenes):
            boxes = scene.boxes
            masks = _in_box_masks(scene.points, boxes)
            bbox = _image_boxes(calib, boxes) if dataset == "kitti" else None
            image_idx: Any = f"{idx:06d}" if dataset == "kitti" else idx
            for i in range(boxes.shape[0]):
                name = names[int(scene.labels[i])]
                pts = _object_points(scene, masks[i], boxes[i], columns)
                file_name = f"{image_idx}_{name}_{i}.bin"
                pts.tofile(tmp_dir / file_name)
                if dataset == "kitti":
                    record = {
                        "name": name,
                        "path": f"{db_dir}/{file_name}",
                        "image_idx": image_idx,
                        "gt_idx": i,
                        "box3d_lidar": boxes[i].astype(np.float64),
                        "num_points_in_gt": int(pts.shape[0]),
                        "difficulty": 0,
                        "bbox": bbox[i].copy(),
                        "score": -1.0,
                    }
                else:
                    record = {
                        "name": name,
                        "path": f"{db_dir}/{file_name}",
                        "image_idx": image_idx,
                        "gt_idx": i,
                        "box3d_lidar": np.concatenate([boxes[i], np.zeros(2)]).astype(np.float64),
                        "num_points_in_gt": int(pts.shape[0]),
                    }
                infos.setdefault(name, []).append(record)
        batch.file(root / pkl_name, pickle.dumps(infos, protocol=pickle.HIGHEST_PROTOCOL))
    return root / pkl_name
