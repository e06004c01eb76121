"""File inputs of ``simfuse repair`` / ``simfuse report`` (private; :mod:`simfuse.cli` calls these).

- scans: a directory of KITTI-style ``{frame_id}.bin`` files, float32 ``(N, F)`` rows, or of
  OpenPCDet's Waymo layout ``{sequence}/{sample_idx:04d}.npy`` (``(N, 6)`` x y z intensity
  elongation NLZ-flag; read as OpenPCDet's ``get_lidar`` does: NLZ points dropped, tanh intensity)
  (:func:`points_loader`);
- ground truth (:func:`read_ground_truth`): a KITTI-style object dataset (``label_2/`` + ``calib/``,
  directly under the directory or under its ``training/``, as :func:`simfuse.io.write_kitti_dataset`
  writes it; frame id = file stem), or a pickle: an OpenPCDet infos list (KITTI
  ``info['point_cloud']['lidar_idx']`` + ``info['annos']['gt_boxes_lidar']`` / ``['name']``, Pi3DET-style
  ``info['frame_id']`` + ``info['annos']['gt_boxes_lidar']`` / ``['gt_names']``, Waymo
  ``info['frame_id']`` + ``info['annos']['gt_boxes_lidar']`` (9 columns, velocity dropped) /
  ``['name']``, or nuScenes-style ``info['token']`` + ``info['gt_boxes']`` / ``info['gt_names']``), or
  a dict ``frame_id -> (G, >=7) boxes``. A gt-database index (``*_dbinfos_*.pkl``) given instead
  of infos is recognised and refused with a message saying so.

Every problem raises ``ValueError`` with one readable message naming the file.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Set, Tuple

import numpy as np

__all__ = ["points_loader", "read_ground_truth", "read_ground_truth_classes", "kitti_points_dir", "epoch_from_name"]

GroundTruth = Dict[str, Tuple[np.ndarray, Optional[np.ndarray]]]  # frame id -> ((G, 7) boxes, (G,) names or None)


def points_loader(directory: Path, num_point_features: int) -> Callable[[str], np.ndarray]:
    """``frame_id -> (N, num_point_features) float32`` reading ``directory / f"{frame_id}.bin"``.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> np.arange(8, dtype=np.float32).tofile(d / "000000.bin")
    >>> points_loader(d, 4)("000000").shape
    (2, 4)
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"--points: not a directory: {directory}")
    if num_point_features < 3:
        raise ValueError(f"--num-point-features: expected >= 3 (x, y, z, features), got {num_point_features}")

    def load(frame_id: str) -> np.ndarray:
        path = directory / f"{frame_id}.bin"
        if not path.is_file():
            waymo = _waymo_scan(directory, frame_id)
            if waymo is not None:
                return _read_waymo_npy(waymo, num_point_features)
            raise ValueError(f"--points: no scan {path} for frame {frame_id!r}")
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % num_point_features:
            raise ValueError(f"--points: {path} holds {raw.size} float32 values, not a multiple of "
                             f"--num-point-features {num_point_features}")
        return raw.reshape(-1, num_point_features)

    return load


def _waymo_scan(directory: Path, frame_id: str) -> Optional[Path]:
    """OpenPCDet names a Waymo frame ``{sequence}_{sample_idx:03d}`` and stores its scan as
    ``{sequence}/{sample_idx:04d}.npy``."""
    m = re.fullmatch(r"(.+)_(\d{3,})", frame_id)
    if m is None:
        return None
    path = directory / m.group(1) / f"{int(m.group(2)):04d}.npy"
    return path if path.is_file() else None


def _read_waymo_npy(path: Path, num_point_features: int) -> np.ndarray:
    try:
        a = np.load(path)
    except Exception as exc:
        raise ValueError(f"--points: cannot read {path}: {type(exc).__name__}: {exc}") from None
    if a.ndim != 2 or a.shape[1] < 6:
        raise ValueError(f"--points: {path}: expected OpenPCDet's Waymo (N, 6) x y z intensity elongation "
                         f"NLZ-flag, got shape {a.shape}")
    if num_point_features > 5:
        raise ValueError(f"--num-point-features: a Waymo scan has 5 point features, got {num_point_features}")
    pts = np.array(a[a[:, 5] == -1, :5], dtype=np.float32)  # outside no-label zones, as OpenPCDet's get_lidar
    pts[:, 3] = np.tanh(pts[:, 3])
    return np.ascontiguousarray(pts[:, :num_point_features])


def epoch_from_name(path: Path) -> Optional[int]:
    """The E of an ST3D ``ps_label_e{E}.pkl`` file name, else None.

    >>> epoch_from_name(Path("out/ps_label_e12.pkl")), epoch_from_name(Path("labels.pkl"))
    (12, None)
    """
    m = re.fullmatch(r"ps_label_e(\d+)\.pkl", Path(path).name)
    return int(m.group(1)) if m else None


def _kitti_base(path: Path) -> Optional[Path]:
    for base in (path, path / "training"):
        if (base / "label_2").is_dir() and (base / "calib").is_dir():
            return base
    return None


def kitti_points_dir(gt: Path) -> Optional[Path]:
    """``velodyne/`` beside the KITTI labels of ``gt`` (None when ``gt`` is no KITTI dataset).

    >>> import tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> for d in ("label_2", "calib", "velodyne"):
    ...     (root / "training" / d).mkdir(parents=True)
    >>> kitti_points_dir(root) == root / "training" / "velodyne", kitti_points_dir(root / "training" / "calib")
    (True, None)
    """
    base = _kitti_base(Path(gt)) if Path(gt).is_dir() else None
    return base / "velodyne" if base is not None and (base / "velodyne").is_dir() else None


def _boxes7(a: object, where: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--gt: {where}: expected (G, >=7) boxes, got {type(a).__name__} ({exc})") from None
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"--gt: {where}: expected (G, >=7) boxes, got shape {arr.shape}")
    if not np.all(np.isfinite(arr[:, :7])):
        raise ValueError(f"--gt: {where}: boxes are not finite")
    return arr[:, :7].copy()


def _from_pickle(path: Path) -> GroundTruth:
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
    except Exception as exc:  # any unpickling failure is a bad input file
        raise ValueError(f"--gt: cannot unpickle {path}: {type(exc).__name__}: {exc}") from None
    out: GroundTruth = {}
    if isinstance(data, dict):
        if data and all(isinstance(v, list) and v and isinstance(v[0], dict) for v in data.values()):
            raise ValueError(f"--gt: {path} is a gt-database index (dbinfos: class name -> object records, as "
                             f"create_groundtruth_database writes), not ground truth per frame; pass the infos "
                             f"pkl (e.g. kitti_infos_val.pkl) or the KITTI dataset directory")
        for fid, boxes in data.items():
            out[str(fid)] = (_boxes7(boxes, f"{path}[{fid!r}]"), None)
        return out
    if not isinstance(data, list):
        raise ValueError(f"--gt: {path}: expected an OpenPCDet infos list or a dict frame_id -> boxes, "
                         f"got {type(data).__name__}")
    for n, info in enumerate(data):
        if not isinstance(info, dict):
            raise ValueError(f"--gt: {path}[{n}]: expected an info dict, got {type(info).__name__}")
        if "annos" in info and ("lidar_idx" in info.get("point_cloud", {}) or "frame_id" in info):
            # KITTI-style infos name the frame by point_cloud.lidar_idx; Pi3DET's by frame_id, with
            # annos.gt_names instead of annos.name (integration notes §1.8); Waymo's by frame_id
            # (point_cloud holds lidar_sequence + sample_idx), with 9-column boxes
            pc = info.get("point_cloud", {})
            fid = str(pc["lidar_idx"]) if "lidar_idx" in pc else str(info["frame_id"])
            boxes = _boxes7(info["annos"].get("gt_boxes_lidar", np.zeros((0, 7))), f"{path}[{n}]")
            names = np.asarray(info["annos"].get("name", info["annos"].get("gt_names", [])))[: boxes.shape[0]]
        elif "gt_boxes" in info:
            # ST3D keys nuScenes frames by the lidar file's stem (integration notes §1.3)
            if "frame_id" in info:
                fid = str(info["frame_id"])
            elif "lidar_path" in info:
                fid = Path(str(info["lidar_path"])).stem
            else:
                fid = str(info.get("token", n))
            boxes = _boxes7(info["gt_boxes"], f"{path}[{n}]")
            names = np.asarray(info.get("gt_names", []))[: boxes.shape[0]]
        else:
            raise ValueError(f"--gt: {path}[{n}]: an info needs 'annos' + 'point_cloud.lidar_idx' (KITTI), "
                             f"'annos' + 'frame_id' (Waymo, Pi3DET) or 'gt_boxes' (nuScenes), got keys "
                             f"{sorted(info)[:8]}")
        out[fid] = (boxes, names.astype(str) if names.size == boxes.shape[0] else None)
    return out


def _from_kitti(base: Path) -> GroundTruth:
    from ..io import read_kitti_labels

    out: GroundTruth = {}
    for label in sorted((base / "label_2").glob("*.txt")):
        calib = base / "calib" / label.name
        if not calib.is_file():
            raise ValueError(f"--gt: no calib file {calib} for {label}")
        lab = read_kitti_labels(label, calib)
        out[label.stem] = (lab.boxes, np.asarray(lab.names, dtype=str))
    if not out:
        raise ValueError(f"--gt: {base / 'label_2'} holds no label files")
    return out


def read_ground_truth(path: Path, classes: Optional[Sequence[str]] = None) -> Dict[str, np.ndarray]:
    """:func:`read_ground_truth_classes` without the class names.

    >>> import tempfile
    >>> f = Path(tempfile.mkdtemp()) / "gt.pkl"
    >>> f.write_bytes(pickle.dumps({"000000": np.zeros((2, 7)) + [0, 0, 0, 4, 2, 1.5, 0]})) > 0
    True
    >>> read_ground_truth(f)["000000"].shape
    (2, 7)
    """
    return read_ground_truth_classes(path, classes)[0]


def read_ground_truth_classes(path: Path, classes: Optional[Sequence[str]] = None
                              ) -> Tuple[Dict[str, np.ndarray], Set[str]]:
    """``(frame_id -> (G, 7) float64 GT boxes (docs/method.md §1), the class names the file has)`` from
    ``path`` (module docstring), keeping only the boxes of ``classes`` when given.

    >>> import tempfile
    >>> f = Path(tempfile.mkdtemp()) / "gt.pkl"
    >>> f.write_bytes(pickle.dumps({"000000": np.zeros((2, 9)) + [0, 0, 0, 4, 2, 1.5, 0, 0, 0]})) > 0
    True
    >>> gt, names = read_ground_truth_classes(f)
    >>> gt["000000"].shape, names  # a dict of boxes names no class
    ((2, 7), set())
    """
    path = Path(path)
    if path.is_dir():
        base = _kitti_base(path)
        if base is None:
            raise ValueError(f"--gt: {path} is not a KITTI-style dataset (no label_2/ and calib/ in it or in "
                             f"its training/)")
        gt = _from_kitti(base)
    elif path.is_file():
        gt = _from_pickle(path)
    else:
        raise ValueError(f"--gt: no such file or directory: {path}")
    out: Dict[str, np.ndarray] = {}
    seen: Set[str] = set()
    for fid, (boxes, names) in gt.items():
        if names is not None:
            seen.update(str(n) for n in names)
        if classes:
            if names is None:
                raise ValueError(f"--gt-classes: {path} has no class names to filter by")
            boxes = boxes[np.isin(names, list(classes))]
        out[fid] = boxes
    return out, seen
