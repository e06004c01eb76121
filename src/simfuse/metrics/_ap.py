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
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ..boxes import iou_3d, iou_3d_naive, iou_bev, iou_bev_naive
from ._ap_exact import exact_ap, exact_ap_naive
from ._ap_inputs import (APGroundTruth, APPredictions, _check_ground_truths, _check_options, _check_predictions,
                         _GT, _hard_and_small, _Options, _Pred, _unevaluated, _warn_few)
from ._ap_kitti import DIFFICULTY_LIMITS, det_status, gt_status, kitti_ap, kitti_ap_naive

__all__ = ["APResult", "APGroundTruth", "APPredictions", "average_precision", "average_precision_naive"]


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

