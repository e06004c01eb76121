"""KITTI average precision (R40 / R11), BEV and 3D, two protocols.

Re-exported by :mod:`simfuse.metrics`; import from there. Decisions and evidence: docs/decisions.md
D6 and D-13.1 – D-13.4.

``protocol="kitti"`` (default) — the numbers of the official tool (OpenPCDet's
``kitti_object_eval_python``, ``get_official_eval_result``), equal to it to 1e-4:

- Per class ``c``, IoU kind and threshold ``t``, frame by frame, GTs visited in row order. Rows get a
  status (:mod:`simfuse.metrics._ap_kitti`): counted GTs; *ignored* GTs (class ``c`` outside the
  difficulty, under the ``ignore`` mask, or of a neighbouring class such as Van for Car) which
  absorb one detection that then counts as neither TP nor FP; *ignored* detections (2D box lower
  than the difficulty's minimum, any class); other rows take no part. A match needs ``IoU > t``.
- Pass 1: each GT takes the untaken detection of highest score; the scores of the true positives
  give at most 41 score thresholds: recall position ``k/40`` takes the TP whose recall is nearest
  (the official rule, ties to the later TP), and the last TP is always taken — so a final recall
  between two positions credits one more position than the exact definition.
- Pass 2, at each threshold ``tau``: only detections with score ``>= tau``; each GT takes the
  untaken non-ignored detection of highest IoU (else the first ignored one); precision =
  TP / (TP + FP), FP = counted detections left untaken. The precision is interpolated as the max
  over this and later thresholds; R40 = mean over thresholds 1..40 (position 0 excluded), R11 = mean
  over thresholds 0, 4, ..., 40. Missing thresholds count 0, so with ``n_gt <= 40`` counted GTs
  even a perfect detector scores ``100 * (n_gt - 1) / 40`` (R40): a warning says so.

``protocol="exact"`` — the definition the official tool approximates (Simonelli et al., 2019):

- Matching, frame by frame: predictions in descending score order (ties: the earlier row first);
  each takes the unmatched GT of highest IoU with ``IoU >= threshold`` (ties: the lower GT row),
  preferring GTs that are not ignored. A prediction that takes a GT is a true positive, one
  that takes an *ignored* GT is dropped (neither TP nor FP), one that takes none is a false
  positive — so a duplicate of an already-matched object is a false positive. Every GT is taken
  at most once. Detections under the difficulty's minimum height are dropped.
- Precision/recall over all frames pooled, evaluated at every distinct score (tied scores enter
  together, so the result does not depend on frame or row order). Recall = TP / (GTs not
  ignored). Interpolated precision ``p(r) = max{precision at points with recall >= r}`` (0 when
  recall never reaches ``r``); AP = the mean of ``p(r)`` over ``r = 1/R, 2/R, ..., R/R`` (any R),
  in percent. Recall comparisons are exact (integers).

Both: class-aware; a class without counted GT has AP ``nan`` (the official tool prints 0).
Difficulty (KITTI devkit): ``easy`` / ``moderate`` / ``hard`` ignore GTs whose 2D box height
(pixels) is ``<= 40 / 25 / 25``, occlusion level ``> 0 / 1 / 2`` or truncation ``> 0.15 / 0.3 /
0.5``, and detections lower than ``40 / 25 / 25`` px; ``all`` (default) applies no limit and needs
no image fields. DontCare rows only matter for 2D-box AP in the official tool, so for BEV / 3D
they are simply left out.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .._validation import check_array, check_boxes, check_fraction, check_int, check_labels, check_scores
from ..boxes import iou_3d, iou_3d_naive, iou_bev, iou_bev_naive
from ._ap_exact import exact_ap, exact_ap_naive
from ._ap_kitti import DIFFICULTY_LIMITS, det_status, gt_status, kitti_ap, kitti_ap_naive

__all__ = ["APResult", "APGroundTruth", "APPredictions", "average_precision", "average_precision_naive"]

_KINDS = ("bev", "3d")
_PROTOCOLS = ("kitti", "exact")
_GT_FIELDS = ("boxes", "labels", "ignore", "bbox_height", "occluded", "truncated")
_PRED_FIELDS = ("boxes", "scores", "labels", "bbox_height")


# --------------------------------------------------------------------------------------------
# Inputs


class APGroundTruth(NamedTuple):
    """One frame of ground truth for :func:`average_precision` (a plain tuple or any object with
    these attributes works too).

    boxes: (G, 7) float — method.md §1 boxes; labels: (G,) int >= 1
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
    """One frame of predictions for :func:`average_precision`.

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


# --------------------------------------------------------------------------------------------
# Result


class APResult(NamedTuple):
    """Result of :func:`average_precision`.

    ap: {(class, kind, threshold): AP in percent (``nan`` for a class without counted GT)}
    n_gt: {class: counted GTs}; n_pred: {class: predictions}
    protocol, difficulty: as passed; n_pred_unevaluated: {class: predictions of classes not evaluated}

    >>> import numpy as np
    >>> gt = np.array([[0, 0, 0, 4, 2, 1.5, 0]], float)
    >>> r = average_precision([(gt, np.array([0.9]), np.array([1]))], [(gt, np.array([1]))], kinds=("bev",),
    ...                       protocol="exact")
    >>> r.get(1, "bev", 0.5), r.get(1, "bev", np.float32(0.7)), r.n_gt, r.as_dict()["classes"]["1"]["bev@0.7"]
    (100.0, 100.0, {1: 1}, 100.0)
    >>> print(r.table(names={1: "Car"}))
    class  #GT  AP_BEV@0.7  AP_BEV@0.5
    Car      1      100.00      100.00
    <BLANKLINE>
    """

    ap: Dict[Tuple[int, str, float], float]
    n_gt: Dict[int, int]
    n_pred: Dict[int, int]
    classes: Tuple[int, ...]
    kinds: Tuple[str, ...]
    iou_thresholds: Tuple[float, ...]
    recall_positions: int
    protocol: str = "exact"
    difficulty: str = "all"
    n_pred_unevaluated: Optional[Dict[int, int]] = None

    def get(self, cls: int, kind: str, threshold: float) -> float:
        """AP in percent of one (class, kind, threshold); the threshold matches within 1e-6, so a
        float32 0.7 finds the 0.7 entry."""
        key = (int(cls), kind, float(threshold))
        if key in self.ap:
            return self.ap[key]
        for t in self.iou_thresholds:
            if abs(t - float(threshold)) <= 1e-6 and (key[0], kind, t) in self.ap:
                return self.ap[(key[0], kind, t)]
        raise KeyError(f"no AP for class {cls!r}, kind {kind!r}, threshold {threshold!r}: classes {self.classes}, "
                       f"kinds {self.kinds}, thresholds {self.iou_thresholds}")

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able: ``{"recall_positions": 40, "protocol": .., "difficulty": .., "classes": {"1":
        {"n_gt": .., "bev@0.7": ..}}, "n_pred_unevaluated": {..}}`` (``nan`` -> ``None``)."""
        out: Dict[str, Any] = {"recall_positions": self.recall_positions, "protocol": self.protocol,
                               "difficulty": self.difficulty, "classes": {},
                               "n_pred_unevaluated": {str(k): v for k, v in (self.n_pred_unevaluated or {}).items()}}
        for c in self.classes:
            d: Dict[str, Any] = {"n_gt": self.n_gt[c], "n_pred": self.n_pred[c]}
            for k in self.kinds:
                for t in self.iou_thresholds:
                    v = self.ap[(c, k, t)]
                    d[f"{k}@{t:g}"] = None if math.isnan(v) else v
            out["classes"][str(c)] = d
        return out

    def table(self, names: Optional[Dict[int, str]] = None) -> str:
        """A plain-text table: one row per class, one column per (kind, threshold)."""
        cols = [f"AP_{k.upper()}@{t:g}" for k in self.kinds for t in self.iou_thresholds]
        head = ["class", "#GT"] + cols
        rows = []
        for c in self.classes:
            vals = [self.ap[(c, k, t)] for k in self.kinds for t in self.iou_thresholds]
            rows.append([(names or {}).get(c, str(c)), str(self.n_gt[c])] + [f"{v:.2f}" for v in vals])
        widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]

        def fmt(r: List[str]) -> str:
            return "  ".join(v.rjust(w) if i else v.ljust(w) for i, (v, w) in enumerate(zip(r, widths)))

        return "\n".join([fmt(head)] + [fmt(r) for r in rows]) + "\n"


# --------------------------------------------------------------------------------------------
# Fast implementation


def _iou(kind: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    return np.asarray(iou_bev(a, b) if kind == "bev" else iou_3d(a, b), dtype=np.float64)


def _statuses(preds: List[_Pred], gts: List[_GT], opt: _Options, c: int):
    """Per frame: (GT status (G,), detection status (P,)) for class ``c``."""
    for p, g in zip(preds, gts):
        hard, small = _hard_and_small(g, p, opt.difficulty)
        yield gt_status(g.labels, g.ignore, hard, c, opt.neighbours.get(c, ())), det_status(p.labels, small, c)


def average_precision(predictions: Any, ground_truths: Any, *, iou_thresholds: Sequence[float] = (0.7, 0.5),
                      kinds: Sequence[str] = ("bev", "3d"), classes: Optional[Sequence[int]] = None,
                      recall_positions: int = 40, protocol: str = "kitti", difficulty: str = "all",
                      neighbours: Optional[Mapping[int, Sequence[int]]] = None) -> APResult:
    """KITTI AP in percent (R40 by default; protocols and difficulty in the module docstring).

    predictions: per frame, ``(boxes (P, 7), scores (P,) in [0, 1], labels (P,) int >= 1[,
        bbox_height (P,)])``, an :class:`APPredictions`, or an object with those attributes (e.g.
        :class:`~simfuse.synthetic.PseudoLabels`).
    ground_truths: per frame, ``(boxes (G, 7), labels (G,)[, ignore (G,) bool, bbox_height (G,),
        occluded (G,), truncated (G,)])``, an :class:`APGroundTruth`, or an object with those
        attributes (e.g. a :class:`~simfuse.synthetic.Scene`); one entry per entry of ``predictions``.
    classes: the classes to evaluate; ``None`` = every label present in the ground truth (then
        predictions of other classes are counted in ``n_pred_unevaluated`` and warned about).
    recall_positions: 40 (R40) or 11 (R11) for ``"kitti"``; any R >= 1 for ``"exact"``.
    protocol: ``"kitti"`` (the official tool's numbers) or ``"exact"``.
    difficulty: ``"all"``, ``"easy"``, ``"moderate"`` or ``"hard"`` (the last three need
        ``bbox_height``/``occluded``/``truncated`` on the GT and ``bbox_height`` on predictions).
    neighbours: ``{class: (classes,)}`` GTs of the neighbouring classes are ignored GTs of the class,
        e.g. ``{car: (van,)}``, ``{pedestrian: (person_sitting,)}`` (KITTI's rule); default none.
    Returns :class:`APResult`.

    >>> import numpy as np
    >>> gt = np.array([[6.0 * i, 0, 0, 4, 2, 1.5, 0] for i in range(50)])  # 50 cars, 31 found: recall 0.62
    >>> found = [(gt[:31], np.linspace(0.9, 0.6, 31), np.ones(31, int))]
    >>> r = average_precision(found, [(gt, np.ones(50, int))], kinds="3d", iou_thresholds=[0.7])
    >>> r.get(1, "3d", 0.7), average_precision(found, [(gt, np.ones(50, int))], protocol="exact").get(1, "3d", 0.7)
    (62.5, 60.0)
    """
    preds = _check_predictions(predictions)
    gts = _check_ground_truths(ground_truths, len(preds))
    opt = _check_options(iou_thresholds, kinds, classes, recall_positions, protocol, difficulty, neighbours,
                         preds, gts)
    ap: Dict[Tuple[int, str, float], float] = {}
    n_gt: Dict[int, int] = {}
    n_pred: Dict[int, int] = {}
    for c in opt.classes:
        status = list(_statuses(preds, gts, opt, c))
        n_gt[c] = int(sum(int((gs == 0).sum()) for gs, _ in status))
        n_pred[c] = int(sum(int((p.labels == c).sum()) for p in preds))
        for k in opt.kinds:
            if opt.protocol == "kitti":
                frames = []
                for p, g, (gs, ds) in zip(preds, gts, status):
                    pm, gm = ds >= 0, gs >= 0
                    frames.append((_iou(k, p.boxes[pm], g.boxes[gm]), gs[gm], ds[pm], p.scores[pm]))
                for t in opt.thr:
                    ap[(c, k, t)] = kitti_ap(frames, t, opt.r)
            else:
                frames = []
                for p, g, (gs, ds) in zip(preds, gts, status):
                    pm = np.flatnonzero(ds == 0)
                    pm = pm[np.argsort(-p.scores[pm], kind="stable")]
                    gm = gs >= 0
                    frames.append((_iou(k, p.boxes[pm], g.boxes[gm]), p.scores[pm], gs[gm] == 1))
                for t in opt.thr:
                    ap[(c, k, t)] = exact_ap(frames, t, opt.r)
    _warn_few(n_gt, opt)
    return APResult(ap, n_gt, n_pred, opt.classes, opt.kinds, opt.thr, opt.r, opt.protocol, opt.difficulty,
                    _unevaluated(preds, gts, opt, warn=classes is None))


# --------------------------------------------------------------------------------------------
# Slow reference


def average_precision_naive(predictions: Any, ground_truths: Any, *, iou_thresholds: Sequence[float] = (0.7, 0.5),
                            kinds: Sequence[str] = ("bev", "3d"), classes: Optional[Sequence[int]] = None,
                            recall_positions: int = 40, protocol: str = "kitti", difficulty: str = "all",
                            neighbours: Optional[Mapping[int, Sequence[int]]] = None) -> APResult:
    """Plain-Python reference of :func:`average_precision` (loops, the pure-Python IoU references,
    row statuses written out one row at a time). Slow: for tests.

    Arguments as for :func:`average_precision`. Returns :class:`APResult`.

    >>> import numpy as np
    >>> gt = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> preds = [(gt[:1], np.array([0.9]), np.array([1]))]
    >>> average_precision_naive(preds, [(gt, np.array([1, 1]))], protocol="exact").get(1, "3d", 0.7)
    50.0
    """
    preds = _check_predictions(predictions)
    gts = _check_ground_truths(ground_truths, len(preds))
    opt = _check_options(iou_thresholds, kinds, classes, recall_positions, protocol, difficulty, neighbours,
                         preds, gts)
    min_h, max_occ, max_trunc = DIFFICULTY_LIMITS[opt.difficulty]
    ap: Dict[Tuple[int, str, float], float] = {}
    n_gt: Dict[int, int] = {}
    n_pred: Dict[int, int] = {}
    for c in opt.classes:
        status = []  # per frame: (GT statuses, detection statuses) as lists
        for p, g in zip(preds, gts):
            gs = []
            for j in range(len(g.labels)):
                if g.labels[j] == c:
                    hard = opt.difficulty != "all" and (g.occluded[j] > max_occ or g.truncated[j] > max_trunc
                                                        or g.height[j] <= min_h)
                    gs.append(1 if (g.ignore[j] or hard) else 0)
                else:
                    gs.append(1 if int(g.labels[j]) in opt.neighbours.get(c, ()) else -1)
            ds = []
            for i in range(len(p.labels)):
                if opt.difficulty != "all" and p.height[i] < min_h:
                    ds.append(1)
                else:
                    ds.append(0 if p.labels[i] == c else -1)
            status.append((gs, ds))
        n_gt[c] = sum(gs.count(0) for gs, _ in status)
        n_pred[c] = sum(1 for p in preds for lab in p.labels if lab == c)
        for k in opt.kinds:
            fn = iou_bev_naive if k == "bev" else iou_3d_naive
            for t in opt.thr:
                frames = []
                for p, g, (gs, ds) in zip(preds, gts, status):
                    if opt.protocol == "kitti":
                        prow = [i for i in range(len(ds)) if ds[i] != -1]
                    else:
                        prow = [i for i in range(len(ds)) if ds[i] == 0]
                        prow.sort(key=lambda i: -p.scores[i])  # stable: earlier row first on ties
                    grow = [j for j in range(len(gs)) if gs[j] != -1]
                    m = (np.asarray(fn(p.boxes[prow], g.boxes[grow]), dtype=np.float64) if prow and grow
                         else np.zeros((len(prow), len(grow))))
                    if opt.protocol == "kitti":
                        frames.append((m, [gs[j] for j in grow], [ds[i] for i in prow], [p.scores[i] for i in prow]))
                    else:
                        frames.append((m, [p.scores[i] for i in prow], [gs[j] == 1 for j in grow]))
                ap[(c, k, t)] = (kitti_ap_naive(frames, t, opt.r) if opt.protocol == "kitti"
                                 else exact_ap_naive(frames, t, opt.r))
    return APResult(ap, n_gt, n_pred, opt.classes, opt.kinds, opt.thr, opt.r, opt.protocol, opt.difficulty,
                    _unevaluated(preds, gts, opt, warn=False))

