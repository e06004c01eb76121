"""Inputs of :func:`simfuse.metrics.average_precision`: per-frame records, options, row statuses.

Private; the public records :class:`APGroundTruth` / :class:`APPredictions` are re-exported by
:mod:`simfuse.metrics`.
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .._validation import check_array, check_boxes, check_fraction, check_int, check_labels, check_scores
from ._ap_kitti import DIFFICULTY_LIMITS

__all__ = ["APGroundTruth", "APPredictions"]

_KINDS = ("bev", "3d")
_PROTOCOLS = ("kitti", "exact")
_GT_FIELDS = ("boxes", "labels", "ignore", "bbox_height", "occluded", "truncated")
_PRED_FIELDS = ("boxes", "scores", "labels", "bbox_height")


class APGroundTruth(NamedTuple):
    """One frame of ground truth for :func:`~simfuse.metrics.average_precision` (a plain tuple or any object with
    these attributes works too).

    boxes: (G, 7) float — docs/method.md §1 boxes; labels: (G,) int >= 1
    ignore: optional (G,) bool — GTs that absorb a detection but are not counted
    bbox_height: optional (G,) float — 2D box height in image pixels (KITTI ``y2 - y1``)
    occluded: optional (G,) int — KITTI occlusion level 0..3; truncated: optional (G,) float in [0, 1]

    >>> import numpy as np
    >>> g = APGroundTruth(np.zeros((1, 7)) + [0, 0, 0, 4, 2, 1.5, 0], np.array([1]), bbox_height=np.array([30.0]))
    >>> g.occluded is None, g.bbox_height.tolist()
    (True, [30.0])
    """

    boxes: Any
    labels: Any
    ignore: Any = None
    bbox_height: Any = None
    occluded: Any = None
    truncated: Any = None


class APPredictions(NamedTuple):
    """One frame of predictions for :func:`~simfuse.metrics.average_precision`.

    boxes: (P, 7) float; scores: (P,) float in [0, 1]; labels: (P,) int >= 1
    bbox_height: optional (P,) float — 2D box height in pixels (needed for a KITTI difficulty)

    >>> import numpy as np
    >>> APPredictions(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int)).bbox_height is None
    True
    """

    boxes: Any
    scores: Any
    labels: Any
    bbox_height: Any = None


class _Pred(NamedTuple):
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    height: Optional[np.ndarray]


class _GT(NamedTuple):
    boxes: np.ndarray
    labels: np.ndarray
    ignore: np.ndarray
    height: Optional[np.ndarray]
    occluded: Optional[np.ndarray]
    truncated: Optional[np.ndarray]


def _fields(item: Any, name: str, attrs: Sequence[str], n_required: int) -> List[Any]:
    """``item``'s named attributes / keys (e.g. a PseudoLabels, Scene or dict) or its sequence entries."""
    if isinstance(item, Mapping) and all(a in item for a in attrs[:n_required]):
        return [item.get(a) for a in attrs]
    if all(hasattr(item, a) for a in attrs[:n_required]):
        return [getattr(item, a, None) for a in attrs]
    if isinstance(item, (list, tuple)) and n_required <= len(item) <= len(attrs):
        return list(item) + [None] * (len(attrs) - len(item))
    opt = attrs[n_required:]
    want = "(" + ", ".join(attrs[:n_required]) + (", [" + ", ".join(opt) + "]" if opt else "") + ")"
    got = type(item).__name__ + (f" of length {len(item)}" if isinstance(item, (list, tuple)) else "")
    raise TypeError(f"{name}: expected an object with attributes {', '.join(attrs[:n_required])} or a tuple "
                    f"{want}, got {got}")


def _sequence(x: Any, name: str) -> Sequence[Any]:
    if isinstance(x, (list, tuple)):
        return x
    raise TypeError(f"{name}: expected a list or tuple with one entry per frame, got {type(x).__name__}")


def _optional(x: Any, name: str, n: int, dtype: Any = np.float64) -> Optional[np.ndarray]:
    if x is None:
        return None
    return check_array(x, name, shape=(n,), dtype=dtype, kind="float" if dtype == np.float64 else "int")


def _check_predictions(predictions: Any) -> List[_Pred]:
    out = []
    for f, item in enumerate(_sequence(predictions, "predictions")):
        name = f"predictions[{f}]"
        boxes, scores, labels, height = _fields(item, name, _PRED_FIELDS, 3)
        b = check_boxes(boxes, f"{name}.boxes")
        s = check_scores(scores, f"{name}.scores", n=b.shape[0])
        lab = check_labels(labels, f"{name}.labels", n=b.shape[0])
        out.append(_Pred(b, s, lab, _optional(height, f"{name}.bbox_height", b.shape[0])))
    return out


def _check_ground_truths(ground_truths: Any, n_frames: int) -> List[_GT]:
    gts = _sequence(ground_truths, "ground_truths")
    if len(gts) != n_frames:
        raise ValueError(f"ground_truths: expected one entry per frame of predictions ({n_frames}), got {len(gts)}")
    out = []
    for f, item in enumerate(gts):
        name = f"ground_truths[{f}]"
        boxes, labels, ignore, height, occluded, truncated = _fields(item, name, _GT_FIELDS, 2)
        b = check_boxes(boxes, f"{name}.boxes")
        g = b.shape[0]
        lab = check_labels(labels, f"{name}.labels", n=g)
        if ignore is None:
            ig = np.zeros(g, dtype=np.bool_)
        else:
            ig = check_array(ignore, f"{name}.ignore", shape=(g,), dtype=np.int64, kind="int")
            if ig.size and (ig.min() < 0 or ig.max() > 1):
                raise ValueError(f"{name}.ignore: expected a bool mask, got values in [{ig.min()}, {ig.max()}]")
            ig = ig.astype(np.bool_)
        out.append(_GT(b, lab, ig, _optional(height, f"{name}.bbox_height", g),
                       _optional(occluded, f"{name}.occluded", g), _optional(truncated, f"{name}.truncated", g)))
    return out


def _threshold_key(t: Any) -> float:
    """An IoU threshold as the float a person wrote: float32 0.7 (0.699999988...) -> 0.7."""
    v = check_fraction(t, "iou_thresholds")
    if isinstance(t, np.floating) and np.finfo(type(t)).bits < 64:
        v = float(str(t))  # numpy prints the shortest decimal that round-trips in t's own precision
    return v


class _Options(NamedTuple):
    thr: Tuple[float, ...]
    kinds: Tuple[str, ...]
    classes: Tuple[int, ...]
    r: int
    protocol: str
    difficulty: str
    neighbours: Dict[int, Tuple[int, ...]]


def _check_options(iou_thresholds: Any, kinds: Any, classes: Any, recall_positions: Any, protocol: Any,
                   difficulty: Any, neighbours: Any, preds: List[_Pred], gts: List[_GT]) -> _Options:
    if isinstance(iou_thresholds, (int, float, np.number)):
        raise TypeError(f"iou_thresholds: expected a sequence of thresholds, got a scalar {iou_thresholds!r}")
    thr = tuple(_threshold_key(t) for t in iou_thresholds)
    if not thr or any(t == 0 for t in thr):
        raise ValueError(f"iou_thresholds: expected one or more values in (0, 1], got {tuple(iou_thresholds)!r}")
    if any(abs(a - b) <= 1e-6 for i, a in enumerate(thr) for b in thr[:i]):
        raise ValueError(f"iou_thresholds: expected distinct values, got {thr!r}")
    if isinstance(kinds, str):
        kinds = (kinds,)
    kinds = tuple(kinds)
    if not kinds or any(k not in _KINDS for k in kinds):
        raise ValueError(f"kinds: expected a non-empty subset of {_KINDS}, got {kinds!r}")
    if classes is None:
        present = [g.labels for g in gts if g.labels.size]
        cls = tuple(int(c) for c in np.unique(np.concatenate(present))) if present else ()
    else:
        cls = tuple(int(c) for c in check_labels(classes, "classes"))
    if protocol not in _PROTOCOLS:
        raise ValueError(f"protocol: expected one of {_PROTOCOLS}, got {protocol!r}")
    r = check_int(recall_positions, "recall_positions", minimum=1)
    if protocol == "kitti" and r not in (40, 11):
        raise ValueError(f"recall_positions: protocol='kitti' samples the official 41 score thresholds, so 40 (R40) "
                         f"or 11 (R11); got {r} (protocol='exact' takes any number)")
    if difficulty not in DIFFICULTY_LIMITS:
        raise ValueError(f"difficulty: expected one of {tuple(DIFFICULTY_LIMITS)}, got {difficulty!r}")
    nb: Dict[int, Tuple[int, ...]] = {}
    if neighbours is not None:
        if not isinstance(neighbours, Mapping):
            raise TypeError(f"neighbours: expected a mapping class -> neighbouring classes, e.g. {{1: (4,)}}, "
                            f"got {type(neighbours).__name__}")
        for k, v in neighbours.items():
            key = int(check_labels([k], "neighbours")[0])
            vals = tuple(int(x) for x in check_labels(list(v), f"neighbours[{key}]"))
            if key in vals:
                raise ValueError(f"neighbours[{key}]: a class cannot be its own neighbour, got {vals}")
            nb[key] = vals
    if difficulty != "all":
        for f, g in enumerate(gts):
            for field, v in (("bbox_height", g.height), ("occluded", g.occluded), ("truncated", g.truncated)):
                if v is None and g.boxes.shape[0]:
                    raise ValueError(f"ground_truths[{f}].{field}: difficulty={difficulty!r} needs the 2D box height, "
                                     f"occlusion and truncation of every GT (KITTI label files and OpenPCDet infos "
                                     f"carry them); without them use difficulty='all'")
        for f, p in enumerate(preds):
            if p.height is None and p.boxes.shape[0]:
                raise ValueError(f"predictions[{f}].bbox_height: difficulty={difficulty!r} needs the 2D box height of "
                                 f"every detection (KITTI ignores detections under "
                                 f"{DIFFICULTY_LIMITS[difficulty][0]:g} px); without it use difficulty='all'")
    return _Options(thr, kinds, cls, r, protocol, difficulty, nb)


def _hard_and_small(g: _GT, p: _Pred, difficulty: str) -> Tuple[np.ndarray, np.ndarray]:
    """GT rows outside the difficulty, detections under its minimum height."""
    if difficulty == "all":
        return np.zeros(g.boxes.shape[0], np.bool_), np.zeros(p.boxes.shape[0], np.bool_)
    min_h, max_occ, max_trunc = DIFFICULTY_LIMITS[difficulty]
    if g.boxes.shape[0]:
        hard = (g.occluded > max_occ) | (g.truncated > max_trunc) | (g.height <= min_h)
    else:
        hard = np.zeros(0, np.bool_)
    small = p.height < min_h if p.boxes.shape[0] else np.zeros(0, np.bool_)
    return hard, small


def _unevaluated(preds: List[_Pred], gts: List[_GT], opt: _Options, warn: bool) -> Dict[int, int]:
    """Predictions of classes that are not evaluated, by class; warns about classes absent from the GT."""
    labels = np.concatenate([p.labels for p in preds] + [np.zeros(0, np.int64)])
    lab, cnt = np.unique(labels[~np.isin(labels, np.asarray(opt.classes, np.int64))], return_counts=True)
    out = {int(a): int(b) for a, b in zip(lab, cnt)}
    if out and warn:
        warnings.warn(f"average_precision: {sum(out.values())} predictions of classes {sorted(out)} that no ground "
                      f"truth has are not evaluated (counts {out}; pass classes=... to score them: AP nan)",
                      UserWarning, stacklevel=3)
    return out


def _warn_few(n_gt: Dict[int, int], opt: _Options) -> None:
    few = {c: n for c, n in n_gt.items() if 0 < n <= 40}
    if opt.protocol == "kitti" and few:
        warnings.warn(f"average_precision: classes {few} (class: counted GTs) have <= 40 counted GTs; the official "
                      f"KITTI sampling takes at most one threshold per true positive, so even a perfect detector "
                      f"scores below 100 there (R40 100*(n-1)/40); protocol='exact' has no such cap",
                      UserWarning, stacklevel=3)
