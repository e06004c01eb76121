"""KITTI-style object dataset: ``velodyne/*.bin`` scans, ``label_2`` labels, ``calib`` files.

Layout written by :func:`write_kitti_dataset` (the layout OpenPCDet's and MMDetection3D's KITTI
converters read)::

    root/ImageSets/train.txt            split="training": one "000000" id a line (all but ``val``)
    root/ImageSets/val.txt              split="training": the ``val`` ids (the file exists, maybe empty)
    root/ImageSets/test.txt             split="testing": every id
    root/{split}/velodyne/000000.bin    float32 (N, 4) x y z reflectance, sensor frame
    root/{split}/label_2/000000.txt     one KITTI label line per GT box
    root/{split}/calib/000000.txt       P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    root/{split}/image_2/000000.png     ``images=True``: a black 1242 x 375 greyscale placeholder

**For MMDetection3D's converter** (``tools/create_data.py kitti``, checked against mmdet3d 1.4.0
by ``tests_frameworks/test_kitti_converter.py``) write both splits — ``write_kitti_dataset(train,
root, val=[...])`` then ``write_kitti_dataset(test, root, split="testing")`` — with ``val`` and
the testing split non-empty: the converter reads all three ImageSets files, reads each frame's
image size from ``image_2`` (it crops ``velodyne_reduced`` to that camera view) and its info
update crashes on an empty list. What then differs from real KITTI: the converter's
``velodyne_reduced`` and therefore its gt database keep only points in front of the camera and
inside the placeholder image (mmdet3d cuts its database from ``velodyne_reduced``, not
``velodyne``); its ``difficulty`` comes from the placeholder 2D boxes (every synthetic object
is unoccluded and untruncated), and no ground ``planes`` are written (``use_ground_plane`` must
be off). OpenPCDet's KITTI converter reads ``image_2`` sizes the same way.

Frame ids are the scenes' positions in the input sequence (``f"{idx:06d}"``), not their
``frame_id`` strings (KITTI ids are numeric).

Calibration (the same for every frame, documented in docs/decisions.md): ``R0_rect`` = identity,
``Tr_velo_to_cam`` = the axis permutation cam x = -lidar y, cam y = -lidar z, cam z = lidar x
with no translation, ``Tr_imu_to_velo`` = identity, ``P0 = P2`` = KITTI-like intrinsics
(f = 721.5377, cx = 609.5593, cy = 172.854) and ``P1 = P3`` the same with a 0.54 m stereo
baseline.

Label line (KITTI devkit order)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z ry

``(x, y, z)`` is the box's *bottom* centre in rectified camera coordinates, ``(h, w, l) =
(dz, dy, dx)``, ``ry = -yaw - pi/2`` wrapped to ``(-pi, pi]``, and the observation angle
``alpha = -atan2(-y_lidar, x_lidar) + ry`` wrapped likewise (the formula OpenPCDet writes).
``truncated = 0.00``, ``occluded = 0`` (the synthetic world has no image). The 2D box is the
placeholder projection of the 8 corners through ``P2``, clipped to a 1242 x 375 image, when all
corners are at least 0.1 m in front of the camera, and ``0 0 0 0`` otherwise (nothing in simfuse
uses it). Values are written with 8 decimals so a label round trip is exact to ~1e-8 m.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable, List, NamedTuple, Optional, Sequence

import numpy as np

from .._angles import wrap_angle
from .._validation import check_boxes, check_points
from ..synthetic.scene import Scene
from .._atomic import PathLike, _batch, as_path
from ._kitti_read import (KittiLabels, KittiObjects, _camera_boxes_to_lidar, _lidar_to_cam, _velo_to_rect,  # noqa: F401
                          KittiFrame, read_kitti_calibration, read_kitti_frame, read_kitti_labels,
                          read_kitti_objects)

__all__ = [
    "KittiLabels",
    "KittiObjects",
    "read_kitti_objects",
    "KITTI_IMAGE_SIZE",
    "kitti_calibration",
    "write_kitti_dataset",
    "read_kitti_labels",
    "read_kitti_calibration",
    "KittiFrame",
    "read_kitti_frame",
]

#: (width, height) of the image the placeholder 2D boxes are clipped to (KITTI's 1242 x 375).
KITTI_IMAGE_SIZE = (1242, 375)

_F, _CX, _CY, _BASELINE = 721.5377, 609.5593, 172.854, 0.54

_SPLITS = {"training": "train.txt", "testing": "test.txt"}


def _png_placeholder(width: int, height: int) -> bytes:
    """A black 8-bit greyscale PNG of ``width`` x ``height`` (the converters read only its size).

    >>> png = _png_placeholder(4, 2)
    >>> png[:8] == b"\\x89PNG\\r\\n\\x1a\\n", int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
    (True, 4, 2)
    """
    import struct
    import zlib

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    rows = b"".join(b"\x00" + bytes(width) for _ in range(height))  # filter byte 0, then the pixels
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows, 9)) + chunk(b"IEND", b"")


def kitti_calibration() -> dict:
    """The fixed calibration :func:`write_kitti_dataset` writes, as float64 arrays:
    ``P0..P3`` (3, 4), ``R0_rect`` (3, 3), ``Tr_velo_to_cam`` (3, 4), ``Tr_imu_to_velo`` (3, 4).

    >>> import numpy as np
    >>> c = kitti_calibration()
    >>> sorted(c), c["P2"].shape, bool(np.array_equal(c["R0_rect"], np.eye(3)))
    (['P0', 'P1', 'P2', 'P3', 'R0_rect', 'Tr_imu_to_velo', 'Tr_velo_to_cam'], (3, 4), True)
    """
    k = np.array([[_F, 0.0, _CX, 0.0], [0.0, _F, _CY, 0.0], [0.0, 0.0, 1.0, 0.0]])
    k_right = k.copy()
    k_right[0, 3] = -_F * _BASELINE
    tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    return {
        "P0": k.copy(),
        "P1": k_right.copy(),
        "P2": k.copy(),
        "P3": k_right.copy(),
        "R0_rect": np.eye(3),
        "Tr_velo_to_cam": tr,
        "Tr_imu_to_velo": np.hstack([np.eye(3), np.zeros((3, 1))]),
    }


def _calib_text(calib: dict) -> str:
    lines = []
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"):
        lines.append(key + ": " + " ".join(f"{v:.12e}" for v in np.asarray(calib[key]).ravel()))
    return "\n".join(lines) + "\n"


def _corners(boxes: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners of centre-convention boxes (any fixed order)."""
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
    local = signs[None] * boxes[:, None, 3:6] / 2.0
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


def _image_boxes(calib: dict, boxes: np.ndarray) -> np.ndarray:
    """(M, 4) float64 placeholder 2D boxes ``x1 y1 x2 y2`` (see module docstring)."""
    out = np.zeros((boxes.shape[0], 4))
    if boxes.shape[0] == 0:
        return out
    corners = _corners(boxes)
    rect = _velo_to_rect(calib, corners.reshape(-1, 3)).reshape(-1, 8, 3)
    hom = np.concatenate([rect, np.ones(rect.shape[:2] + (1,))], axis=-1)
    img = hom @ calib["P2"].T  # (M, 8, 3)
    w, h = KITTI_IMAGE_SIZE
    for j in range(boxes.shape[0]):
        if np.all(rect[j, :, 2] >= 0.1):
            uv = img[j, :, :2] / img[j, :, 2:3]
            x1, y1 = np.clip(uv.min(axis=0), 0.0, [w - 1, h - 1])
            x2, y2 = np.clip(uv.max(axis=0), 0.0, [w - 1, h - 1])
            out[j] = (x1, y1, x2, y2)
    return out


def _check_scenes(scenes: Any, name: str = "scenes") -> List[Scene]:
    """A non-empty list of Scenes with finite points and valid boxes (``TypeError``/``ValueError``)."""
    if isinstance(scenes, Scene):
        raise TypeError(f"{name}: expected a sequence of Scene, got a single Scene (pass [scene])")
    if isinstance(scenes, (str, bytes)) or not isinstance(scenes, Iterable):
        raise TypeError(f"{name}: expected a sequence of Scene, got {type(scenes).__name__}")
    out = list(scenes)
    if not out:
        raise ValueError(f"{name}: expected at least one Scene, got an empty sequence")
    for i, s in enumerate(out):
        if not isinstance(s, Scene):
            raise TypeError(f"{name}[{i}]: expected a Scene, got {type(s).__name__}")
        check_points(s.points, f"{name}[{i}].points", min_cols=4)
        check_boxes(s.boxes, f"{name}[{i}].boxes")
    return out


#: the synthetic world's class ids (simfuse.synthetic: 1 car, 2 truck / bus) -> default names per
#: dataset convention (KITTI "Car" / "Truck"; nuScenes "car" / "truck", its buses folded into truck)
CLASS_NAMES = {"kitti": {1: "Car", 2: "Truck"}, "nuscenes": {1: "car", 2: "truck"}}


def _check_class_labels(scenes: Sequence[Scene], name: str = "scenes") -> None:
    for i, s in enumerate(scenes):
        bad = s.labels[(s.labels != 1) & (s.labels != 2)]
        if bad.size:
            raise ValueError(
                f"{name}[{i}].labels: the writers know class 1 (car) and 2 (truck / bus), got label {int(bad[0])}"
            )


def _check_class_name(class_name: Any, default: str, name: str = "class_name") -> str:
    if class_name is None:
        return default
    if not isinstance(class_name, str) or not class_name or any(c in class_name for c in " \t\n/\\"):
        raise ValueError(f"{name}: expected a non-empty str without whitespace or slashes, got {class_name!r}")
    return class_name


def _class_names(class_name: Any, truck_name: Any, dataset: str) -> dict:
    """label -> name: class 1 ``class_name``, class 2 ``truck_name`` (defaults: CLASS_NAMES)."""
    names = {1: _check_class_name(class_name, CLASS_NAMES[dataset][1]),
             2: _check_class_name(truck_name, CLASS_NAMES[dataset][2], "truck_name")}
    if names[1] == names[2]:
        raise ValueError(f"class_name and truck_name: expected two different names, got {names[1]!r} for both")
    return names


def _label_lines(calib: dict, boxes: np.ndarray, names: Sequence[str]) -> str:
    if boxes.shape[0] == 0:
        return ""
    bottom = boxes[:, :3].copy()
    bottom[:, 2] -= boxes[:, 5] / 2.0
    loc = _velo_to_rect(calib, bottom)
    ry = wrap_angle(-boxes[:, 6] - np.pi / 2.0)
    alpha = wrap_angle(-np.arctan2(-boxes[:, 1], boxes[:, 0]) + ry)
    bbox = _image_boxes(calib, boxes)
    lines = []
    for j in range(boxes.shape[0]):
        vals = [alpha[j], *bbox[j], boxes[j, 5], boxes[j, 4], boxes[j, 3], *loc[j], ry[j]]
        lines.append(f"{names[j]} 0.00 0 " + " ".join(f"{v:.8f}" for v in vals))
    return "\n".join(lines) + "\n"


def write_kitti_dataset(
    scenes: Sequence[Scene], root: PathLike, *, split: str = "training", class_name: str = "Car",
    truck_name: str = "Truck",
    val: Iterable[int] = (), images: bool = True,
) -> Path:
    """Write scenes as a KITTI-style object dataset under ``root`` (layout in the module docstring).

    scenes: non-empty sequence of :class:`~simfuse.synthetic.Scene` (GT labels 1 = car or 2 =
        truck / bus, the classes of :mod:`simfuse.synthetic`)
    root: output directory (created if missing); returns ``root / split``.
    split: ``"training"`` (ImageSets/train.txt and val.txt) or ``"testing"`` (ImageSets/test.txt);
        labels are written for both.
    class_name: the label ``type`` of class 1 (default KITTI's ``"Car"``).
    truck_name: the label ``type`` of class 2 (default KITTI's ``"Truck"``).
    val: positions in ``scenes`` listed in ``val.txt`` instead of ``train.txt`` (``"training"``
        only; both files are written, val.txt possibly empty).
    images: write ``image_2`` placeholder PNGs (the converters read the image size from them).
    MMDetection3D's converter needs a non-empty ``val`` and testing split (module docstring).

    Atomic: ``velodyne``, ``label_2`` and ``calib`` are each written into a temp directory and
    swapped in one after another (each replaced atomically, never half-written), then the
    ImageSets file — the commit point — is replaced last. A failure while staging leaves the
    previous dataset (or nothing) in place; a failure between two swaps can leave new and old
    directories side by side, but never a partial file.

    >>> import os, tempfile
    >>> import numpy as np
    >>> from simfuse.synthetic import Scene
    >>> pts = np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3]])
    >>> box = [10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]
    >>> scene = Scene(pts, [box], [1], [2], np.zeros(3), "vehicle", "f0", 1.8, 0.0, 0.0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     base = write_kitti_dataset([scene], d)
    ...     files = sorted(str(p.relative_to(d)) for p in Path(d).rglob("*.*"))
    ...     scan = np.fromfile(base / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    >>> files
    ['ImageSets/train.txt', 'ImageSets/val.txt', 'training/calib/000000.txt', 'training/image_2/000000.png',
     'training/label_2/000000.txt', 'training/velodyne/000000.bin']
    >>> scan.shape
    (2, 4)
    """
    scenes = _check_scenes(scenes)
    _check_class_labels(scenes)
    names = _class_names(class_name, truck_name, "kitti")
    if split not in _SPLITS:
        raise ValueError(f"split: expected one of {sorted(_SPLITS)}, got {split!r}")
    if isinstance(val, (str, bytes)) or not isinstance(val, Iterable):
        raise TypeError(f"val: expected an iterable of scene positions, got {type(val).__name__}")
    val_set = set()
    for v in val:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= int(v) < len(scenes):
            raise ValueError(f"val: expected positions in [0, {len(scenes)}), got {v!r}")
        val_set.add(int(v))
    if val_set and split != "training":
        raise ValueError(f"val: only the 'training' split has a val list, got split={split!r}")
    if not isinstance(images, bool):
        raise TypeError(f"images: expected a bool, got {type(images).__name__}")
    root = as_path(root, "root")
    calib = kitti_calibration()
    calib_txt = _calib_text(calib)
    base = root / split
    ids = [f"{i:06d}" for i in range(len(scenes))]
    png = _png_placeholder(*KITTI_IMAGE_SIZE) if images else b""

    def listing(names: List[str]) -> bytes:
        return ("\n".join(names) + "\n").encode() if names else b""

    with _batch() as batch:
        velo = batch.directory(base / "velodyne")
        label = batch.directory(base / "label_2")
        cal = batch.directory(base / "calib")
        img = batch.directory(base / "image_2") if images else None
        for sid, scene in zip(ids, scenes):
            np.ascontiguousarray(scene.points[:, :4], dtype=np.float32).tofile(velo / f"{sid}.bin")
            (label / f"{sid}.txt").write_text(_label_lines(calib, scene.boxes, [names[int(c)] for c in scene.labels]))
            (cal / f"{sid}.txt").write_text(calib_txt)
            if img is not None:
                (img / f"{sid}.png").write_bytes(png)
        if split == "training":
            batch.file(root / "ImageSets" / "val.txt", listing([ids[i] for i in sorted(val_set)]))
            batch.file(root / "ImageSets" / "train.txt",
                       listing([sid for i, sid in enumerate(ids) if i not in val_set]))
        else:
            batch.file(root / "ImageSets" / _SPLITS[split], listing(ids))
    return base
