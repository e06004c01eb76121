"""Labelled source frames for ``simfuse memory calibrate`` (private; docs/decisions.md D-23.13): the
infos of OpenPCDet's KITTI, nuScenes and Waymo datasets and MMDetection3D's v2 ``data_list`` infos,
each with its point files, as :class:`SourceInfo` records (GT boxes in docs/method.md §1's centre
convention, class names, and how to read the frame's scan). Infos hold only boxes and names; a
scan is read when its frame is reached.

=====================  =====================================  ==========================================
``--format``           frame id / point file                  boxes, names
=====================  =====================================  ==========================================
openpcdet-kitti        ``point_cloud.lidar_idx`` /            ``annos.gt_boxes_lidar`` / ``annos.name``
                       ``{points}/{id}.bin`` (N, F)           (:func:`simfuse.io.read_openpcdet_kitti_infos`)
openpcdet-nuscenes     ``Path(lidar_path).stem`` (OpenPCDet's ``gt_boxes[:, :7]`` (velocity dropped) /
                       ``frame_id``) / ``{points}/{lidar_path}``  ``gt_names``; boxes with ``num_lidar_pts``
                       (N, 5) read as OpenPCDet's               = 0 dropped (OpenPCDet's
                       ``get_lidar_with_sweeps`` with one       ``FILTER_MIN_POINTS_IN_GT: 1``)
                       sweep: x y z intensity, time lag 0
openpcdet-waymo        ``frame_id`` / ``{points}/{sequence}/   ``annos.gt_boxes_lidar[:, :7]`` / ``annos.name``;
                       {sample_idx:04d}.npy`` read as its       boxes with ``num_points_in_gt`` = 0 dropped
                       ``get_lidar`` (NLZ dropped, tanh
                       intensity, 5 features)
mmdet3d                ``sample_idx`` / ``{points}/             ``instances[*].bbox_3d`` / ``metainfo.categories``
                       {lidar_points.lidar_path}`` (N,          name of ``bbox_label_3d`` (-1 dropped):
                       ``num_pts_feats``)                       kitti: camera boxes via
                                                                ``images.CAM2.lidar2cam``; nuscenes: LiDAR,
                                                                gravity centre; waymo: LiDAR, bottom centre
=====================  =====================================  ==========================================

``--format auto`` recognises each by its keys. Every problem raises ``ValueError`` naming ``--infos``
or ``--points`` and the file.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import List, NamedTuple, Optional, Tuple

import numpy as np

__all__ = ["FORMATS", "SourceInfo", "read_source_infos", "detect_format", "check_point_features", "load_scan"]

FORMATS = ("auto", "openpcdet-kitti", "openpcdet-nuscenes", "openpcdet-waymo", "mmdet3d")


class SourceInfo(NamedTuple):
    """One labelled source frame as the infos describe it (its scan not read yet)."""

    frame_id: str
    boxes: np.ndarray
    """(M, 7) float64 — GT boxes, docs/method.md §1 (centre z)."""
    names: List[str]
    """M class names."""
    scan: Path
    """The frame's point file."""
    columns: Optional[int] = None
    """float32 columns per point of a ``.bin`` scan when the infos say (MMDetection3D's
    ``num_pts_feats``), else None (``--num-point-features``)."""


def _load(path: Path):
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except Exception as exc:  # any unpickling failure is a bad input file
        raise ValueError(f"--infos: cannot unpickle {path}: {type(exc).__name__}: {exc}") from None


def detect_format(data: object, path: Path) -> str:
    """The ``--format`` of loaded infos (module docstring).

    >>> detect_format({"metainfo": {}, "data_list": []}, Path("x.pkl")), detect_format([{"gt_boxes": 0,
    ...     "lidar_path": "a.bin"}], Path("x.pkl"))
    ('mmdet3d', 'openpcdet-nuscenes')
    """
    if isinstance(data, dict):
        if "data_list" in data:
            return "mmdet3d"
        if data and all(isinstance(v, list) for v in data.values()):
            raise ValueError(f"--infos: {path} is a gt-database index (dbinfos: class -> object records), not infos "
                             f"of whole frames; pass e.g. kitti_infos_train.pkl, nuscenes_infos_10sweeps_train.pkl, "
                             f"waymo_infos_train.pkl or an MMDetection3D *_infos_train.pkl")
    if isinstance(data, list) and data and isinstance(data[0], dict):
        first = data[0]
        if "gt_boxes" in first and "lidar_path" in first:
            return "openpcdet-nuscenes"
        pc = first.get("point_cloud", {})
        if isinstance(pc, dict) and "lidar_sequence" in pc and "frame_id" in first:
            return "openpcdet-waymo"
        if isinstance(pc, dict) and "lidar_idx" in pc:
            return "openpcdet-kitti"
        raise ValueError(f"--infos: {path}[0]: not an OpenPCDet KITTI, nuScenes or Waymo info (keys "
                         f"{sorted(first)[:8]}); pass --format")
    raise ValueError(f"--infos: {path}: expected an OpenPCDet infos list or an MMDetection3D dict with "
                     f"'data_list', got {type(data).__name__}" + (" (empty)" if not data else ""))


def _boxes(a: object, cols: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(a, np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--infos: {where}: expected (M, >={cols}) boxes ({exc})") from None
    if arr.size == 0:
        return np.zeros((0, 7))
    if arr.ndim != 2 or arr.shape[1] < cols:
        raise ValueError(f"--infos: {where}: expected (M, >={cols}) boxes, got shape {arr.shape}")
    if not np.all(np.isfinite(arr[:, :7])):
        raise ValueError(f"--infos: {where}: boxes are not finite")
    return arr[:, :7].copy()


def _names(a: object, m: int, where: str) -> List[str]:
    names = [str(x) for x in np.asarray(a).reshape(-1)]
    if len(names) < m:
        raise ValueError(f"--infos: {where}: {len(names)} class names for {m} boxes")
    return names[:m]


def _with_points(boxes: np.ndarray, names: List[str], counts: object) -> Tuple[np.ndarray, List[str]]:
    if counts is None:
        return boxes, names
    keep = np.asarray(counts).reshape(-1)[: boxes.shape[0]] > 0
    return boxes[keep], [n for n, k in zip(names, keep) if k]


def _kitti(path: Path, points: Path) -> List[SourceInfo]:
    from ..io.kitti_eval import read_openpcdet_kitti_infos

    try:
        objects = read_openpcdet_kitti_infos(path)
    except ValueError as exc:
        raise ValueError(f"--{exc}") from None  # its messages start with "infos: "
    return [SourceInfo(fid, np.asarray(o.boxes, np.float64), [str(s) for s in o.names], points / f"{fid}.bin")
            for fid, o in objects.items()]


def _nuscenes(data: list, path: Path, points: Path) -> List[SourceInfo]:
    out = []
    for n, info in enumerate(data):
        where = f"{path}[{n}]"
        if not isinstance(info, dict) or "lidar_path" not in info:
            raise ValueError(f"--infos: {where}: expected an OpenPCDet nuScenes info with 'lidar_path' and "
                             f"'gt_boxes'")
        boxes = _boxes(info.get("gt_boxes", np.zeros((0, 9))), 7, f"{where}.gt_boxes")
        names = _names(info.get("gt_names", []), boxes.shape[0], f"{where}.gt_names")
        boxes, names = _with_points(boxes, names, info.get("num_lidar_pts"))
        lidar = str(info["lidar_path"])
        out.append(SourceInfo(Path(lidar).stem, boxes, names, points / lidar))
    return out


def _waymo(data: list, path: Path, points: Path) -> List[SourceInfo]:
    out = []
    for n, info in enumerate(data):
        where = f"{path}[{n}]"
        pc = info.get("point_cloud", {}) if isinstance(info, dict) else {}
        if "frame_id" not in info or "lidar_sequence" not in pc or "sample_idx" not in pc:
            raise ValueError(f"--infos: {where}: expected an OpenPCDet Waymo info with 'frame_id' and "
                             f"'point_cloud.lidar_sequence' / 'sample_idx'")
        annos = info.get("annos", {})
        boxes = _boxes(annos.get("gt_boxes_lidar", np.zeros((0, 9))), 7, f"{where}.annos.gt_boxes_lidar")
        names = _names(annos.get("name", []), boxes.shape[0], f"{where}.annos.name")
        boxes, names = _with_points(boxes, names, annos.get("num_points_in_gt"))
        scan = points / str(pc["lidar_sequence"]) / f"{int(pc['sample_idx']):04d}.npy"
        out.append(SourceInfo(str(info["frame_id"]), boxes, names, scan))
    return out


def _mmdet3d(data: dict, path: Path, points: Path) -> List[SourceInfo]:
    from ..io.kitti import _camera_boxes_to_lidar

    meta = data.get("metainfo", {}) or {}
    cats = meta.get("categories")
    dataset = str(meta.get("dataset", "")).lower()
    if not isinstance(cats, dict) or not cats:
        raise ValueError(f"--infos: {path}: an MMDetection3D infos file needs metainfo.categories (name -> label)")
    if dataset not in ("kitti", "nuscenes", "waymo"):
        raise ValueError(f"--infos: {path}: metainfo.dataset {dataset!r}; simfuse reads MMDetection3D infos of "
                         f"'kitti', 'nuscenes' or 'waymo' (their box conventions differ)")
    label_name = {int(v): str(k) for k, v in cats.items() if int(v) >= 0}
    out = []
    for n, info in enumerate(data["data_list"]):
        where = f"{path}: data_list[{n}]"
        lp = info.get("lidar_points", {}) if isinstance(info, dict) else {}
        if "lidar_path" not in lp:
            raise ValueError(f"--infos: {where}: no lidar_points.lidar_path")
        inst = [i for i in info.get("instances", []) if int(i.get("bbox_label_3d", -1)) >= 0]
        raw = _boxes([i["bbox_3d"] for i in inst], 7, f"{where}.instances.bbox_3d")
        labels = [int(i["bbox_label_3d"]) for i in inst]
        bad = sorted({c for c in labels if c not in label_name})
        if bad:
            raise ValueError(f"--infos: {where}: bbox_label_3d {bad} not in metainfo.categories {cats}")
        if dataset == "kitti" and raw.shape[0]:
            cam = (info.get("images", {}) or {}).get("CAM2", {}) or {}
            if "lidar2cam" not in cam:
                raise ValueError(f"--infos: {where}: KITTI camera boxes need images.CAM2.lidar2cam")
            boxes = _camera_boxes_to_lidar(raw, np.asarray(cam["lidar2cam"], np.float64))
        else:
            boxes = raw
            if dataset == "waymo":  # LiDARInstance3DBoxes: bottom centre
                boxes[:, 2] += boxes[:, 5] / 2.0
        counts = [i.get("num_lidar_pts") for i in inst]
        boxes, names = _with_points(boxes, [label_name[c] for c in labels],
                                    None if any(c is None for c in counts) else counts)
        cols = lp.get("num_pts_feats")
        out.append(SourceInfo(str(info.get("sample_idx", n)), boxes, names, points / str(lp["lidar_path"]),
                              None if cols is None else int(cols)))
    return out


def read_source_infos(path: Path, points: Path, fmt: str = "auto") -> Tuple[str, List[SourceInfo]]:
    """``(format, [SourceInfo, ...])`` of the infos pkl ``path`` whose scans lie under ``points``
    (module docstring), in the infos' order."""
    path, points = Path(path), Path(points)
    if fmt not in FORMATS:
        raise ValueError(f"--format: expected one of {FORMATS}, got {fmt!r}")
    if not path.is_file():
        raise ValueError(f"--infos: file not found: {path}")
    if fmt == "openpcdet-kitti":
        return fmt, _kitti(path, points)
    data = _load(path)
    found = detect_format(data, path)
    if fmt == "auto":
        fmt = found
    elif fmt != found:
        raise ValueError(f"--format: {fmt} given, but {path} holds {found} infos")
    if fmt == "openpcdet-kitti":
        return fmt, _kitti(path, points)
    read = {"openpcdet-nuscenes": _nuscenes, "openpcdet-waymo": _waymo, "mmdet3d": _mmdet3d}[fmt]
    return fmt, read(data, path, points)


def _bin_rows(path: Path, cols: int) -> np.ndarray:
    if not path.is_file():
        raise ValueError(f"--points: no scan {path}")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % cols:
        raise ValueError(f"--points: {path} holds {raw.size} float32 values, not a multiple of {cols} columns")
    return raw.reshape(-1, cols)


def check_point_features(fmt: str, num_point_features: int) -> None:
    """``ValueError`` naming ``--num-point-features`` when ``fmt``'s scans cannot give that many."""
    if num_point_features < 3:
        raise ValueError(f"--num-point-features: expected >= 3 (x, y, z, features), got {num_point_features}")
    most = {"openpcdet-nuscenes": 5, "openpcdet-waymo": 5}.get(fmt)
    if most is not None and num_point_features > most:
        raise ValueError(f"--num-point-features: {fmt} points have {most} columns as OpenPCDet reads them, got "
                         f"{num_point_features}")


def load_scan(info: SourceInfo, fmt: str, num_point_features: int) -> np.ndarray:
    """(N, num_point_features) float32 — the scan of ``info`` read as ``fmt``'s framework reads it
    (module docstring)."""
    from ._io import _read_waymo_npy

    if fmt == "openpcdet-waymo":
        if not info.scan.is_file():
            raise ValueError(f"--points: no scan {info.scan} for frame {info.frame_id!r}")
        return _read_waymo_npy(info.scan, num_point_features)
    if fmt == "openpcdet-nuscenes":
        pts = _bin_rows(info.scan, 5)[:, :4]
        out = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)  # one sweep: time lag 0
        return np.ascontiguousarray(out[:, :num_point_features])
    cols = num_point_features if info.columns is None else info.columns
    if cols < num_point_features:
        raise ValueError(f"--num-point-features: {num_point_features} exceeds the {cols} columns of {info.scan}")
    return np.ascontiguousarray(_bin_rows(info.scan, cols)[:, :num_point_features])
