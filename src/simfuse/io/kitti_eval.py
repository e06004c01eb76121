"""KITTI ground truth and detections as inputs of :func:`simfuse.metrics.average_precision`.

Readers return ``frame id -> KittiObjects`` (boxes in docs/method.md §1, names, 2D boxes, truncation,
occlusion, scores), from

- OpenPCDet's KITTI infos (``kitti_infos_{train,val}.pkl``, written by ``create_kitti_infos``):
  :func:`read_openpcdet_kitti_infos`;
- OpenPCDet's evaluation output (``result.pkl``: a list of per-frame dicts ``name``, ``score``,
  ``boxes_lidar``, ``bbox``, ``frame_id``): :func:`read_openpcdet_kitti_results`;
- KITTI label files: :func:`simfuse.io.read_kitti_objects`.

:func:`kitti_ap_inputs` turns them into per-frame tuples for ``average_precision`` with integer
labels (the evaluated classes first, 1, 2, ...), the 2D box heights the difficulty levels need, and
KITTI's neighbouring-class map (Van for Car, Person_sitting for Pedestrian) as ``neighbours``.
DontCare rows are dropped: for BEV / 3D AP the official tool ignores them (docs/decisions.md D-13.2).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .._atomic import PathLike
from .._validation import check_boxes
from .kitti import KittiObjects, _corners, _velo_to_rect

__all__ = ["KITTI_EVAL_CLASSES", "KITTI_NEIGHBOURS", "KittiAPInputs", "kitti_ap_inputs", "kitti_image_boxes",
           "read_openpcdet_kitti_infos", "read_openpcdet_kitti_results"]

#: The classes OpenPCDet's KITTI evaluation reports by default.
KITTI_EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist")
#: KITTI's neighbouring classes: their GTs are ignored (not missed) when the key class is evaluated.
KITTI_NEIGHBOURS = {"Car": ("Van",), "Pedestrian": ("Person_sitting",)}
#: Every KITTI object type besides DontCare, in the order extra labels are given.
_KITTI_TYPES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck", "Tram", "Misc")


def _load(path: PathLike, what: str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what}: file not found: {path}")
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except Exception as exc:  # any unpickling failure is a bad input file
        raise ValueError(f"{what}: cannot unpickle {path}: {type(exc).__name__}: {exc}") from None


def _rows(a: Any, n: int, width: Optional[int], where: str, dtype: Any = np.float64) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype)
    shape = (n,) if width is None else (n, width)
    if arr.shape[0] < n or (width is not None and (arr.ndim != 2 or arr.shape[1] < width)):
        raise ValueError(f"{where}: expected at least shape {shape}, got {arr.shape}")
    return arr[:n, :width].copy() if width is not None else arr[:n].copy()


def kitti_image_boxes(boxes: Any, calib: Mapping[str, np.ndarray], image_shape: Sequence[int] = (375, 1242)) -> np.ndarray:
    """2D boxes of LiDAR boxes as OpenPCDet computes them for its KITTI predictions (the ``bbox``
    the difficulty levels read): the 8 corners through ``R0_rect @ Tr_velo_to_cam`` and ``P2``,
    divided by the rectified depth, min / max, clipped to ``[0, w - 1] x [0, h - 1]``.

    boxes: (M, 7) float — docs/method.md §1; calib: ``P2`` (3, 4), ``R0_rect`` (3, 3), ``Tr_velo_to_cam``
    (3, 4) (e.g. :func:`simfuse.io.read_kitti_calibration`); image_shape: ``(height, width)``.
    Returns (M, 4) float64 ``x1 y1 x2 y2``.

    >>> from simfuse.io import kitti_calibration
    >>> b = kitti_image_boxes(np.array([[10.0, 0, 0, 4, 2, 1.5, 0]]), kitti_calibration())
    >>> round(float(b[0, 3] - b[0, 1]), 2)  # 1.5 m tall, nearest face 8 m away: f * 1.5 / 8 px
    135.29
    """
    b = check_boxes(boxes, "boxes")
    h, w = (int(v) for v in image_shape)
    if b.shape[0] == 0:
        return np.zeros((0, 4))
    rect = _velo_to_rect(calib, _corners(b).reshape(-1, 3))
    img = np.hstack([rect, np.ones((rect.shape[0], 1))]) @ np.asarray(calib["P2"], np.float64).T
    uv = (img[:, :2] / rect[:, 2:3]).reshape(-1, 8, 2)
    out = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, w - 1)
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, h - 1)
    return out


def read_openpcdet_kitti_infos(path: PathLike) -> Dict[str, KittiObjects]:
    """``frame id -> KittiObjects`` from an OpenPCDet KITTI infos pkl (frame id =
    ``point_cloud.lidar_idx``; boxes = ``annos.gt_boxes_lidar``, which OpenPCDet's own
    ``boxes3d_kitti_camera_to_lidar`` put in the centre-z convention of docs/method.md §1; DontCare
    rows, which OpenPCDet stores last, dropped).

    >>> import tempfile, pickle
    >>> annos = {"name": np.array(["Car", "DontCare"]), "truncated": np.array([0.0, -1]),
    ...          "occluded": np.array([1.0, -1]), "bbox": np.array([[0, 10, 50, 40.5], [0, 0, 9, 9]]),
    ...          "gt_boxes_lidar": np.array([[10.0, 0, -1, 4, 2, 1.5, 0]])}
    >>> f = Path(tempfile.mkdtemp()) / "kitti_infos_val.pkl"
    >>> _ = f.write_bytes(pickle.dumps([{"point_cloud": {"lidar_idx": "000007"}, "annos": annos}]))
    >>> lab = read_openpcdet_kitti_infos(f)["000007"]
    >>> lab.names, lab.bbox[:, 3] - lab.bbox[:, 1], lab.occluded
    (['Car'], array([30.5]), array([1]))
    """
    data = _load(path, "infos")
    if isinstance(data, dict) and data and all(isinstance(v, list) for v in data.values()):
        raise ValueError(f"infos: {path} is a gt-database index (dbinfos: class -> records), not infos; pass "
                         f"kitti_infos_train.pkl / kitti_infos_val.pkl")
    if not isinstance(data, list):
        raise ValueError(f"infos: {path}: expected a list of per-frame info dicts, got {type(data).__name__}")
    out: Dict[str, KittiObjects] = {}
    for n, info in enumerate(data):
        where = f"infos: {path}[{n}]"
        if not isinstance(info, dict) or "annos" not in info or "lidar_idx" not in info.get("point_cloud", {}):
            keys = sorted(info)[:8] if isinstance(info, dict) else type(info).__name__
            raise ValueError(f"{where}: expected a KITTI info with 'point_cloud.lidar_idx' and 'annos', got {keys}")
        a = info["annos"]
        boxes = np.asarray(a.get("gt_boxes_lidar", np.zeros((0, 7))), np.float64).reshape(-1, 7)
        m = boxes.shape[0]
        names = [str(x) for x in np.asarray(a["name"])[:m]]
        if "DontCare" in names:
            raise ValueError(f"{where}: DontCare among the first {m} names (gt_boxes_lidar rows); not an OpenPCDet "
                             f"KITTI info")
        out[str(info["point_cloud"]["lidar_idx"])] = KittiObjects(
            boxes, names, _rows(a["bbox"], m, 4, f"{where}.annos.bbox"),
            _rows(a["truncated"], m, None, f"{where}.annos.truncated"),
            _rows(a["occluded"], m, None, f"{where}.annos.occluded").astype(np.int64), None)
    return out


def read_openpcdet_kitti_results(path: PathLike) -> Dict[str, KittiObjects]:
    """``frame id -> KittiObjects`` (with ``score``) from OpenPCDet's KITTI ``result.pkl`` (the
    ``det_annos`` its ``generate_prediction_dicts`` writes: ``frame_id``, ``name``, ``score``,
    ``boxes_lidar``, ``bbox``). Truncation and occlusion are unknown for detections (zeros).

    >>> import tempfile, pickle
    >>> det = {"frame_id": "000007", "name": np.array(["Car"]), "score": np.array([0.9]),
    ...        "boxes_lidar": np.array([[10.0, 0, -1, 4, 2, 1.5, 0]]), "bbox": np.array([[0, 10, 50, 40]])}
    >>> f = Path(tempfile.mkdtemp()) / "result.pkl"
    >>> _ = f.write_bytes(pickle.dumps([det]))
    >>> r = read_openpcdet_kitti_results(f)["000007"]
    >>> r.names, r.score.tolist()
    (['Car'], [0.9])
    """
    data = _load(path, "results")
    if not isinstance(data, list):
        raise ValueError(f"results: {path}: expected a list of per-frame detection dicts, got {type(data).__name__}")
    out: Dict[str, KittiObjects] = {}
    for n, d in enumerate(data):
        where = f"results: {path}[{n}]"
        need = ("frame_id", "name", "score", "boxes_lidar", "bbox")
        if not isinstance(d, dict) or any(k not in d for k in need):
            got = sorted(d)[:8] if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"{where}: expected keys {list(need)}, got {got}")
        boxes = np.asarray(d["boxes_lidar"], np.float64).reshape(-1, 7)
        m = boxes.shape[0]
        out[str(d["frame_id"])] = KittiObjects(boxes, [str(x) for x in np.asarray(d["name"])[:m]],
                                              _rows(d["bbox"], m, 4, f"{where}.bbox"), np.zeros(m),
                                              np.zeros(m, np.int64), _rows(d["score"], m, None, f"{where}.score"))
    return out


class KittiAPInputs(NamedTuple):
    """Result of :func:`kitti_ap_inputs`.

    frame_ids: the frames, in order; ground_truths / predictions: one tuple per frame for
    :func:`simfuse.metrics.average_precision` (``predictions`` None when no detections were given)
    class_labels: {name: label}, the evaluated classes first; neighbours: {label: (labels,)}

    >>> KittiAPInputs([], [], None, {"Car": 1}, {}).class_labels
    {'Car': 1}
    """

    frame_ids: List[str]
    ground_truths: List[Tuple[Any, ...]]
    predictions: Optional[List[Tuple[Any, ...]]]
    class_labels: Dict[str, int]
    neighbours: Dict[int, Tuple[int, ...]]


def kitti_ap_inputs(ground_truth: Mapping[str, KittiObjects], detections: Optional[Mapping[str, KittiObjects]] = None,
                    *, classes: Sequence[str] = KITTI_EVAL_CLASSES) -> KittiAPInputs:
    """Per-frame ``average_precision`` inputs from KITTI-style records.

    ground_truth: ``frame id -> KittiObjects`` with ``bbox``/``truncated``/``occluded`` (from
        :func:`read_openpcdet_kitti_infos` or :func:`~simfuse.io.read_kitti_objects`).
    detections: optional ``frame id -> KittiObjects`` with ``score`` (and ``bbox`` for a difficulty);
        a frame without detections has none.
    classes: the classes to evaluate; they get labels 1..C, the other KITTI types (and any unknown
        name, as one "other" label) the next ones. Evaluate with ``classes=range(1, C + 1)`` and
        ``neighbours=result.neighbours``.

    >>> boxes = np.array([[10.0, 0, -1, 4, 2, 1.5, 0], [20.0, 0, -1, 4, 2, 1.5, 0]])
    >>> gt = {"0": KittiObjects(boxes, ["Car", "Van"], np.array([[0, 0, 9, 50], [0, 0, 9, 50.0]]),
    ...                        np.zeros(2), np.zeros(2, int))}
    >>> inp = kitti_ap_inputs(gt)
    >>> inp.ground_truths[0][1].tolist(), inp.ground_truths[0][3].tolist(), inp.neighbours
    ([1, 4], [50.0, 50.0], {1: (4,), 2: (5,)})
    """
    classes = [str(c) for c in classes]
    if not classes or len(set(classes)) != len(classes):
        raise ValueError(f"classes: expected distinct class names, got {classes}")
    names = classes + [t for t in _KITTI_TYPES if t not in classes]
    labels = {n: i + 1 for i, n in enumerate(names)}
    other = len(names) + 1
    neighbours = {labels[c]: tuple(labels[n] for n in KITTI_NEIGHBOURS[c]) for c in classes if c in KITTI_NEIGHBOURS}

    def label_of(ns: Sequence[str]) -> np.ndarray:
        return np.array([labels.get(n, other) for n in ns], dtype=np.int64)

    def height(lab: KittiObjects) -> Optional[np.ndarray]:
        return None if lab.bbox is None else np.asarray(lab.bbox, np.float64)[:, 3] - np.asarray(lab.bbox)[:, 1]

    ids = list(ground_truth)
    gts, preds = [], [] if detections is not None else None
    for fid in ids:
        g = ground_truth[fid]
        gts.append((g.boxes, label_of(g.names), None, height(g), g.occluded, g.truncated))
        if preds is not None:
            d = detections.get(fid)
            if d is None:
                preds.append((np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0)))
                continue
            if d.score is None:
                raise ValueError(f"detections[{fid!r}]: no scores (a GT label file, not a detection file?)")
            # the official tool takes detection heights unsigned: abs(y2 - y1)
            h = None if d.bbox is None else np.abs(np.asarray(d.bbox, np.float64)[:, 3] - np.asarray(d.bbox)[:, 1])
            preds.append((d.boxes, d.score, label_of(d.names), h))
    if detections is not None:
        extra = sorted(set(detections) - set(ground_truth))
        if extra:
            raise ValueError(f"detections: {len(extra)} frames have no ground truth, e.g. {extra[0]!r}")
    return KittiAPInputs(ids, gts, preds, {n: labels[n] for n in names}, neighbours)
