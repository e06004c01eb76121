"""KITTI-style average precision with 40 recall positions (R40), BEV and 3D.

Re-exported by :mod:`simfuse.metrics`; import from there. The protocol (docs/decisions.md
"Evaluation"):

- Per class, per IoU kind (``"bev"``: :func:`~simfuse.boxes.iou_bev`, ``"3d"``:
  :func:`~simfuse.boxes.iou_3d`) and per IoU threshold. Only predictions and GTs of the class take
  part (class-aware).
- Matching, frame by frame: predictions in descending score order (ties: the earlier row first);
  each takes the unmatched GT of highest IoU with ``IoU >= threshold`` (ties: the lower GT row),
  preferring GTs that are not ignored. A prediction that takes a GT is a true positive, one
  that takes an *ignored* GT is dropped (neither TP nor FP), one that takes none is a false
  positive — so a duplicate of an already-matched object is a false positive. Every GT is taken
  at most once.
- Precision/recall over all frames pooled, evaluated at every distinct score (tied scores enter
  together, so the result does not depend on frame or row order). Recall = TP / (GTs not
  ignored). Interpolated precision ``p(r) = max{precision at points with recall >= r}`` (0 when
  recall never reaches ``r``); AP = the mean of ``p(r)`` over ``r = 1/R, 2/R, ..., R/R`` (KITTI R40
  for ``R = 40``: ``r = 0`` excluded), in percent. Recall comparisons are exact (integers).
- No difficulty levels, no DontCare regions, no minimum box height: the synthetic world has none.
  Instead a per-GT ``ignore`` mask (e.g. GTs with fewer than N points) can be passed.
- A class without (non-ignored) GT has AP ``nan``.

The official KITTI tool picks 41 score thresholds from the true-positive scores and interpolates
between them; here the interpolation is exact at every recall position, which is the definition
that tool approximates (Simonelli et al., "Disentangling Monocular 3D Object Detection", 2019).
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numba
import numpy as np

from .._validation import check_array, check_boxes, check_fraction, check_int, check_labels, check_scores
from ..boxes import iou_3d, iou_3d_naive, iou_bev, iou_bev_naive

__all__ = ["APResult", "average_precision", "average_precision_naive"]

_KINDS = ("bev", "3d")


# --------------------------------------------------------------------------------------------
# Input handling


class _Pred(NamedTuple):
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray


class _GT(NamedTuple):
    boxes: np.ndarray
    labels: np.ndarray
    ignore: np.ndarray


def _fields(item: Any, name: str, attrs: Sequence[str], n_required: int) -> List[Any]:
    """``item``'s named attributes (e.g. a PseudoLabels or Scene) or its sequence entries."""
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


def _check_predictions(predictions: Any) -> List[_Pred]:
    out = []
    for f, item in enumerate(_sequence(predictions, "predictions")):
        name = f"predictions[{f}]"
        boxes, scores, labels = _fields(item, name, ("boxes", "scores", "labels"), 3)
        b = check_boxes(boxes, f"{name}.boxes")
        s = check_scores(scores, f"{name}.scores", n=b.shape[0])
        lab = check_labels(labels, f"{name}.labels", n=b.shape[0])
        out.append(_Pred(b, s, lab))
    return out


def _check_ground_truths(ground_truths: Any, n_frames: int) -> List[_GT]:
    gts = _sequence(ground_truths, "ground_truths")
    if len(gts) != n_frames:
        raise ValueError(f"ground_truths: expected one entry per frame of predictions ({n_frames}), got {len(gts)}")
    out = []
    for f, item in enumerate(gts):
        name = f"ground_truths[{f}]"
        boxes, labels, ignore = _fields(item, name, ("boxes", "labels", "ignore"), 2)
        b = check_boxes(boxes, f"{name}.boxes")
        lab = check_labels(labels, f"{name}.labels", n=b.shape[0])
        if ignore is None:
            ig = np.zeros(b.shape[0], dtype=np.bool_)
        else:
            ig = check_array(ignore, f"{name}.ignore", shape=(b.shape[0],), dtype=np.int64, kind="int")
            if ig.size and (ig.min() < 0 or ig.max() > 1):
                raise ValueError(f"{name}.ignore: expected a bool mask, got values in [{ig.min()}, {ig.max()}]")
            ig = ig.astype(np.bool_)
        out.append(_GT(b, lab, ig))
    return out


def _check_options(iou_thresholds: Any, kinds: Any, classes: Any, recall_positions: Any, gts: List[_GT]):
    if isinstance(iou_thresholds, (int, float, np.number)):
        raise TypeError(f"iou_thresholds: expected a sequence of thresholds, got a scalar {iou_thresholds!r}")
    thr = tuple(check_fraction(t, "iou_thresholds") for t in iou_thresholds)
    if not thr or any(t == 0 for t in thr):
        raise ValueError(f"iou_thresholds: expected one or more values in (0, 1], got {tuple(iou_thresholds)!r}")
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
    r = check_int(recall_positions, "recall_positions", minimum=1)
    return thr, kinds, cls, r


# --------------------------------------------------------------------------------------------
# Fast implementation


@numba.njit(cache=True)
def _greedy_match_kernel(iou, thr, ignore):  # pragma: no cover - numba
    """Rows of ``iou`` (P, G) are predictions in descending score order. Returns (P,) int8 status:
    1 TP, 0 FP, -1 dropped (took an ignored GT), and (P,) int64 the GT taken (-1 none)."""
    p, g = iou.shape
    taken = np.zeros(g, dtype=np.bool_)
    status = np.zeros(p, dtype=np.int8)
    match = np.full(p, -1, dtype=np.int64)
    for i in range(p):
        best = -1
        for want_ignored in (False, True):
            best_v = -1.0
            for j in range(g):
                if taken[j] or ignore[j] != want_ignored:
                    continue
                v = iou[i, j]
                if v >= thr and v > best_v:
                    best = j
                    best_v = v
            if best >= 0:
                break
        if best >= 0:
            taken[best] = True
            match[i] = best
            status[i] = -1 if ignore[best] else 1
    return status, match


def _iou(kind: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    return np.asarray(iou_bev(a, b) if kind == "bev" else iou_3d(a, b))


def _ap_from_records(scores: np.ndarray, tp: np.ndarray, n_gt: int, r: int) -> float:
    """AP in percent from pooled (score, is_tp) records of counted predictions."""
    if n_gt == 0:
        return math.nan
    if scores.size == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    s = scores[order]
    t = tp[order].astype(np.int64)
    tp_cum = np.cumsum(t)
    n_cum = np.arange(1, s.size + 1)
    last = np.r_[s[1:] != s[:-1], True]  # end of each group of tied scores
    tp_at = tp_cum[last]
    prec = tp_at / n_cum[last]
    best_after = np.maximum.accumulate(prec[::-1])[::-1]  # max precision at recall >= this point's
    k = np.arange(1, r + 1, dtype=np.int64)
    first = np.searchsorted(tp_at * r, k * n_gt, side="left")  # first point with tp/n_gt >= k/r
    interp = np.where(first < prec.size, best_after[np.minimum(first, prec.size - 1)], 0.0)
    return float(100.0 * interp.mean())


class APResult(NamedTuple):
    """Result of :func:`average_precision`.

    ap: {(class, kind, threshold): AP in percent (``nan`` for a class without GT)}
    n_gt: {class: GTs not ignored}; n_pred: {class: predictions}

    >>> import numpy as np
    >>> gt = np.array([[0, 0, 0, 4, 2, 1.5, 0]], float)
    >>> r = average_precision([(gt, np.array([0.9]), np.array([1]))], [(gt, np.array([1]))], kinds=("bev",))
    >>> r.get(1, "bev", 0.5), r.n_gt, r.as_dict()["classes"]["1"]["bev@0.7"]
    (100.0, {1: 1}, 100.0)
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

    def get(self, cls: int, kind: str, threshold: float) -> float:
        """AP in percent of one (class, kind, threshold)."""
        return self.ap[(int(cls), kind, float(threshold))]

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able: ``{"recall_positions": 40, "classes": {"1": {"n_gt": .., "bev@0.7": ..}}}``
        (``nan`` -> ``None``)."""
        out: Dict[str, Any] = {"recall_positions": self.recall_positions, "classes": {}}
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


def _class_frames(preds: List[_Pred], gts: List[_GT], c: int):
    """Per frame: (pred boxes sorted by descending score, their scores, GT boxes, GT ignore)."""
    for p, g in zip(preds, gts):
        pm = p.labels == c
        pb, ps = p.boxes[pm], p.scores[pm]
        order = np.argsort(-ps, kind="stable")
        gm = g.labels == c
        yield pb[order], ps[order], g.boxes[gm], g.ignore[gm]


def average_precision(predictions: Any, ground_truths: Any, *, iou_thresholds: Sequence[float] = (0.7, 0.5),
                      kinds: Sequence[str] = ("bev", "3d"), classes: Optional[Sequence[int]] = None,
                      recall_positions: int = 40) -> APResult:
    """KITTI-style AP at ``recall_positions`` recall positions (R40), protocol in the module docstring.

    predictions: per frame, ``(boxes (P, 7), scores (P,) in [0, 1], labels (P,) int >= 1)`` or an
        object with those attributes (e.g. :class:`~simfuse.synthetic.PseudoLabels`).
    ground_truths: per frame, ``(boxes (G, 7), labels (G,)[, ignore (G,) bool])`` or an object with
        ``boxes``/``labels`` (and optionally ``ignore``) attributes (e.g. a
        :class:`~simfuse.synthetic.Scene`); one entry per entry of ``predictions``.
    classes: the classes to evaluate; ``None`` = every label present in the ground truth.
    Returns :class:`APResult` (AP in percent).

    >>> import numpy as np
    >>> gt = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> r = average_precision([(gt[:1], np.array([0.9]), np.array([1]))], [(gt, np.array([1, 1]))])
    >>> r.get(1, "3d", 0.7)  # one of two found, precision 1 up to recall 1/2
    50.0
    """
    preds = _check_predictions(predictions)
    gts = _check_ground_truths(ground_truths, len(preds))
    thr, kinds, cls, r = _check_options(iou_thresholds, kinds, classes, recall_positions, gts)
    ap: Dict[Tuple[int, str, float], float] = {}
    n_gt: Dict[int, int] = {}
    n_pred: Dict[int, int] = {}
    for c in cls:
        frames = list(_class_frames(preds, gts, c))
        n_gt[c] = int(sum(int((~ig).sum()) for _, _, _, ig in frames))
        n_pred[c] = int(sum(ps.size for _, ps, _, _ in frames))
        for k in kinds:
            ious = [_iou(k, pb, gb) for pb, _, gb, _ in frames]
            for t in thr:
                scores, tps = [], []
                for (_, ps, _, ig), m in zip(frames, ious):
                    status, _ = _greedy_match_kernel(m, t, ig)
                    keep = status >= 0
                    scores.append(ps[keep])
                    tps.append(status[keep] == 1)
                ap[(c, k, t)] = _ap_from_records(np.concatenate(scores) if scores else np.zeros(0),
                                                 np.concatenate(tps) if tps else np.zeros(0, bool), n_gt[c], r)
    return APResult(ap, n_gt, n_pred, cls, kinds, thr, r)


# --------------------------------------------------------------------------------------------
# Slow reference


def average_precision_naive(predictions: Any, ground_truths: Any, *, iou_thresholds: Sequence[float] = (0.7, 0.5),
                            kinds: Sequence[str] = ("bev", "3d"), classes: Optional[Sequence[int]] = None,
                            recall_positions: int = 40) -> APResult:
    """Plain-Python reference of :func:`average_precision` (loops, exact fractions for recall,
    the pure-Python IoU references). Slow: for tests.

    predictions, ground_truths: as for :func:`average_precision`. Returns :class:`APResult`.

    >>> import numpy as np
    >>> gt = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> preds = [(gt[:1], np.array([0.9]), np.array([1]))]
    >>> average_precision_naive(preds, [(gt, np.array([1, 1]))]).get(1, "3d", 0.7)
    50.0
    """
    preds = _check_predictions(predictions)
    gts = _check_ground_truths(ground_truths, len(preds))
    thr, kinds, cls, r = _check_options(iou_thresholds, kinds, classes, recall_positions, gts)
    ap: Dict[Tuple[int, str, float], float] = {}
    n_gt: Dict[int, int] = {}
    n_pred: Dict[int, int] = {}
    for c in cls:
        n_gt[c] = sum(1 for g in gts for lab, ig in zip(g.labels, g.ignore) if lab == c and not ig)
        n_pred[c] = sum(1 for p in preds for lab in p.labels if lab == c)
        for k in kinds:
            for t in thr:
                records = []  # (score, is_tp) of counted predictions
                for p, g in zip(preds, gts):
                    prow = [i for i in range(len(p.labels)) if p.labels[i] == c]
                    prow.sort(key=lambda i: -p.scores[i])  # stable: earlier row first on ties
                    grow = [j for j in range(len(g.labels)) if g.labels[j] == c]
                    if prow and grow:
                        fn = iou_bev_naive if k == "bev" else iou_3d_naive
                        m = np.asarray(fn(p.boxes[prow], g.boxes[grow]))
                    taken = [False] * len(grow)
                    for a, i in enumerate(prow):
                        choice = None
                        for want_ignored in (False, True):
                            best_v = None
                            for b, j in enumerate(grow):
                                if taken[b] or bool(g.ignore[j]) != want_ignored:
                                    continue
                                if m[a, b] >= t and (best_v is None or m[a, b] > best_v):
                                    choice, best_v = b, m[a, b]
                            if choice is not None:
                                break
                        if choice is None:
                            records.append((p.scores[i], False))
                        else:
                            taken[choice] = True
                            if not g.ignore[grow[choice]]:
                                records.append((p.scores[i], True))
                if n_gt[c] == 0:
                    ap[(c, k, t)] = math.nan
                    continue
                curve = []  # (recall as a Fraction, precision) at every distinct score
                for s in sorted({sc for sc, _ in records}, reverse=True):
                    n_tp = sum(1 for sc, ok in records if sc >= s and ok)
                    n_all = sum(1 for sc, ok in records if sc >= s)
                    curve.append((Fraction(n_tp, n_gt[c]), n_tp / n_all))
                total = 0.0
                for q in range(1, r + 1):
                    reached = [prec for rec, prec in curve if rec >= Fraction(q, r)]
                    total += max(reached) if reached else 0.0
                ap[(c, k, t)] = 100.0 * total / r
    return APResult(ap, n_gt, n_pred, cls, tuple(kinds), thr, r)
