"""MMDetection3D's ground-truth database (integration notes §3.2).

:func:`write_mmdet3d_gt_database` writes the files and record keys that
``tools/dataset_converters/create_gt_database.py`` writes, but **not the same points**: it cuts
each object from the full scene, while mmdet3d's converter cuts them from ``velodyne_reduced``
(KITTI: only points in the camera view), so objects partly or wholly outside the view have more
points here (tested against mmdet3d 1.4.0 in ``tests_frameworks/test_kitti_converter.py``). To get
mmdet3d's own database, write the scenes with :func:`simfuse.io.write_kitti_dataset` and run
mmdet3d's converter. Layout::

    root/{prefix}_dbinfos_train.pkl
    root/{prefix}_gt_database/{image_idx}_{name}_{i}.bin

MMDetection3D boxes (``LiDARInstance3DBoxes``) store the *bottom* centre, so the points of box i
are stored relative to the bottom centre ``(x, y, z - dz/2)`` (not rotated), and ``box3d_lidar``
is bottom-centre (docs/method.md §1: adapters convert at the edge). Point columns: ``prefix="kitti"``
4 (x y z intensity), ``prefix="nuscenes"`` 5 (x y z intensity * 255, time lag 0). Frames are
numbered by their position in ``scenes``.

The pickle is a dict ``class name -> list of records``; keys and types:

==================  ==============================================================================
name                str (``"Car"`` / ``"Truck"`` for kitti, ``"car"`` / ``"truck"`` for nuscenes by default)
path                str ``"{prefix}_gt_database/{file}"``, relative to root
image_idx           int (MMDetection3D's ``sample_idx``), the frame's position in ``scenes``
gt_idx              int, the box's row in ``scene.boxes``
box3d_lidar         float32 (7,) ``[x, y, z_bottom, dx, dy, dz, yaw]``; (9,) with vx = vy = 0 for
                    nuscenes (MMDetection3D stores ``tensor.numpy()``, float32)
num_points_in_gt    int
difficulty          int 0 (no image-based difficulty in the synthetic world)
group_id            int, a running counter over all records (one group per object, as
                    MMDetection3D assigns when the annotations carry no ``group_ids``)
==================  ==============================================================================

Points are those inside the box by the closed in-box test of docs/method.md §1; the offsets are
computed in float64 from the float32 stored box, so ``points + box3d_lidar[:3]`` gives back the
scan points to float32 rounding.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..synthetic.scene import Scene
from .._atomic import PathLike, _batch, as_path
from .kitti import _check_class_labels, _check_scenes, _class_names
from .openpcdet import _in_box_masks, _object_points

__all__ = ["write_mmdet3d_gt_database", "MMDET3D_PREFIXES"]

#: prefix -> (point columns, default class name, box columns)
MMDET3D_PREFIXES = {"kitti": (4, "Car", 7), "nuscenes": (5, "car", 9)}


def write_mmdet3d_gt_database(
    scenes: Sequence[Scene], root: PathLike, *, prefix: str = "kitti", class_name: Optional[str] = None,
    truck_name: Optional[str] = None,
) -> Path:
    """Write an MMDetection3D gt database of the scenes' GT boxes; returns the dbinfos pkl path.

    scenes: non-empty sequence of :class:`~simfuse.synthetic.Scene` (GT labels 1 = car or 2 =
        truck / bus)
    root: the data root (created if missing); layout and record keys in the module docstring
    prefix: ``"kitti"`` or ``"nuscenes"`` (the converter's ``info_prefix``)
    class_name: the name of class 1 (default ``"Car"`` for kitti, ``"car"`` for nuscenes)
    truck_name: the name of class 2 (default ``"Truck"`` for kitti, ``"truck"`` for nuscenes)

    Atomic like :func:`simfuse.io.write_openpcdet_gt_database`: the database directory is staged
    and swapped in, the pkl renamed into place last.

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.io import read_dbinfos
    >>> from simfuse.synthetic import Scene
    >>> scene = Scene(np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3], [30, 0, 0, 0.1]]),
    ...               [[10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]], [1], [2], np.zeros(3), "vehicle", "f0", 1.8, 0, 0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     rec = read_dbinfos(write_mmdet3d_gt_database([scene], d, prefix="nuscenes"))["car"][0]
    >>> rec["path"], rec["num_points_in_gt"], rec["box3d_lidar"].astype(float).round(4).tolist()  # bottom z
    ('nuscenes_gt_database/0_car_0.bin', 2, [10.0, 0.0, -1.8, 4.4, 1.8, 1.5, 0.3, 0.0, 0.0])
    """
    if prefix not in MMDET3D_PREFIXES:
        raise ValueError(f"prefix: expected one of {sorted(MMDET3D_PREFIXES)}, got {prefix!r}")
    columns, _, box_cols = MMDET3D_PREFIXES[prefix]
    scenes = _check_scenes(scenes)
    _check_class_labels(scenes)
    names = _class_names(class_name, truck_name, prefix)
    root = as_path(root, "root")
    db_dir = f"{prefix}_gt_database"
    pkl_name = f"{prefix}_dbinfos_train.pkl"
    infos: dict = {}
    group_counter = 0
    with _batch() as batch:
        tmp_dir = batch.directory(root / db_dir)
        for idx, scene in enumerate(scenes):
            boxes = scene.boxes
            masks = _in_box_masks(scene.points, boxes)
            for i in range(boxes.shape[0]):
                name = names[int(scene.labels[i])]
                stored = np.zeros(box_cols, dtype=np.float32)
                stored[:7] = boxes[i]
                stored[2] = np.float32(boxes[i, 2] - boxes[i, 5] / 2.0)
                pts = _object_points(scene, masks[i], stored[:3].astype(np.float64), columns)
                file_name = f"{idx}_{name}_{i}.bin"
                pts.tofile(tmp_dir / file_name)
                infos.setdefault(name, []).append(
                    {
                        "name": name,
                        "path": f"{db_dir}/{file_name}",
                        "image_idx": idx,
                        "gt_idx": i,
                        "box3d_lidar": stored,
                        "num_points_in_gt": int(pts.shape[0]),
                        "difficulty": 0,
                        "group_id": group_counter,
                    }
                )
                group_counter += 1
        batch.file(root / pkl_name, pickle.dumps(infos, protocol=pickle.HIGHEST_PROTOCOL))
    return root / pkl_name
