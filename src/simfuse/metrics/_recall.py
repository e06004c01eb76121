"""Recall by ground-truth point support (the paper's Table "recall by target point support").

Re-exported by :mod:`simfuse.metrics`; import from there. Matching is that of
:func:`simfuse.metrics.average_precision` with ``protocol="exact"`` (class-aware, descending score,
each GT taken once, ``IoU >= threshold``).
"""

from __future__ import annotations

import math
from typing import Any, Dict, NamedTuple, Sequence, Tuple

import numpy as np

from ._ap import _iou
from ._ap_inputs import _KINDS, _check_ground_truths, _check_predictions, _sequence
from ._ap_exact import _greedy_match_kernel
from .._validation import check_array, check_fraction

__all__ = ["RecallBySupport", "recall_by_support"]


class RecallBySupport(NamedTuple):
    """Result of :func:`recall_by_support` (B bins; the last entry of each array is "all").

    labels: B+1 row names (``"0-15"``, ``"16-30"``, ``">=31"``, ``"all"``)
    n_gt: (B+1,) int64 — GTs in each bin
    n_recalled: (B+1,) int64 — of those, matched by a prediction
    recall: (B+1,) float64 — percent, ``nan`` for an empty bin
    median_distance: (B+1,) float64 — median distance of the GT centres from ``origin``, metres

    >>> import numpy as np
    >>> r = RecallBySupport(("0-15", "all"), np.array([2, 2]), np.array([1, 1]), np.array([50.0, 50.0]),
    ...                     np.array([12.0, 12.0]))
    >>> r.as_dict()["all"]
    {'n_gt': 2, 'n_recalled': 1, 'recall': 50.0, 'median_distance': 12.0}
    """

    labels: Tuple[str, ...]
    n_gt: np.ndarray
    n_recalled: np.ndarray
    recall: np.ndarray
    median_distance: np.ndarray

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able ``{label: {"n_gt", "n_recalled", "recall", "median_distance"}}`` (nan -> None)."""
        nn = lambda v: None if math.isnan(v) else float(v)  # noqa: E731
        return {lab: {"n_gt": int(self.n_gt[i]), "n_recalled": int(self.n_recalled[i]), "recall": nn(self.recall[i]),
                      "median_distance": nn(self.median_distance[i])} for i, lab in enumerate(self.labels)}

    def table(self) -> str:
        """A plain-text table in the paper's form (GT pts., #GT, Dist., Recall)."""
        lines = [f"{'GT pts.':>8}  {'#GT':>6}  {'Dist. (m)':>9}  {'Recall':>7}"]
        for i, lab in enumerate(self.labels):
            lines.append(f"{lab:>8}  {int(self.n_gt[i]):>6}  {self.median_distance[i]:>9.2f}  {self.recall[i]:>7.2f}")
        return "\n".join(lines) + "\n"


def _check_bins(bins: Any) -> Tuple[Tuple[float, float], ...]:
    try:
        out = tuple((float(lo), float(hi)) for lo, hi in bins)
    except (TypeError, ValueError):
        raise TypeError(f"bins: expected a sequence of (low, high) pairs, got {bins!r}") from None
    if not out or any(not (0 <= lo <= hi) or math.isnan(hi) for lo, hi in out):
        raise ValueError(f"bins: expected non-empty (low, high) pairs with 0 <= low <= high, got {bins!r}")
    return out


def _bin_label(lo: float, hi: float) -> str:
    return f">={lo:g}" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def recall_by_support(predictions: Any, ground_truths: Any, gt_points: Any, *,
                      bins: Sequence[Tuple[float, float]] = ((0, 15), (16, 30), (31, math.inf)),
                      iou_threshold: float = 0.5, kind: str = "3d", score_threshold: float = 0.0,
                      origin: Any = (0.0, 0.0, 0.0)) -> RecallBySupport:
    """Recall per bin of GT point support (the paper's "recall by target point support" table).

    predictions, ground_truths: as for :func:`average_precision` (``ignore`` masks are not used).
    gt_points: per frame, (G,) int — points inside each GT box (e.g. ``Scene.num_points``).
    bins: inclusive ``(low, high)`` point-count ranges (``high`` may be ``inf``).
    Predictions with ``score >= score_threshold`` are matched to GTs of their class as in
    :func:`average_precision` at ``iou_threshold`` (``kind``: ``"bev"`` or ``"3d"``); a GT is
    recalled when a prediction takes it. Returns :class:`RecallBySupport` (recall in percent).

    >>> import numpy as np
    >>> gt = np.array([[10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0]], float)
    >>> pred = (gt[:1], np.array([0.9]), np.array([1]))
    >>> r = recall_by_support([pred], [(gt, np.array([1, 1]))], [np.array([5, 40])])
    >>> r.labels, r.recall.tolist()
    (('0-15', '16-30', '>=31', 'all'), [100.0, nan, 0.0, 50.0])
    """
    preds = _check_predictions(predictions)
    gts = _check_ground_truths(ground_truths, len(preds))
    pts_in = _sequence(gt_points, "gt_points")
    if len(pts_in) != len(preds):
        raise ValueError(f"gt_points: expected one entry per frame ({len(preds)}), got {len(pts_in)}")
    npts = []
    for f, (g, x) in enumerate(zip(gts, pts_in)):
        a = check_array(x, f"gt_points[{f}]", shape=(g.boxes.shape[0],), dtype=np.int64, kind="int")
        if a.size and a.min() < 0:
            raise ValueError(f"gt_points[{f}]: expected counts >= 0, got minimum {int(a.min())}")
        npts.append(a)
    b = _check_bins(bins)
    t = check_fraction(iou_threshold, "iou_threshold")
    if t == 0:
        raise ValueError(f"iou_threshold: expected a value in (0, 1], got {iou_threshold!r}")
    if kind not in _KINDS:
        raise ValueError(f"kind: expected one of {_KINDS}, got {kind!r}")
    st = check_fraction(score_threshold, "score_threshold")
    o = check_array(origin, "origin", shape=(3,))
    recalled, counts, dist = [], [], []
    for p, g, n in zip(preds, gts, npts):
        hit = np.zeros(g.boxes.shape[0], dtype=np.bool_)
        for c in np.unique(g.labels):
            gm = np.nonzero(g.labels == c)[0]
            pm = np.nonzero((p.labels == c) & (p.scores >= st))[0]
            pm = pm[np.argsort(-p.scores[pm], kind="stable")]
            _, match = _greedy_match_kernel(_iou(kind, p.boxes[pm], g.boxes[gm]), t, np.zeros(gm.size, np.bool_))
            hit[gm[match[match >= 0]]] = True
        recalled.append(hit)
        counts.append(n)
        dist.append(np.linalg.norm(g.boxes[:, :3] - o, axis=1))
    hit_all = np.concatenate(recalled) if recalled else np.zeros(0, bool)
    n_all = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    d_all = np.concatenate(dist) if dist else np.zeros(0)
    masks = [(n_all >= lo) & (n_all <= hi) for lo, hi in b] + [np.ones(n_all.size, dtype=np.bool_)]
    n_gt = np.array([int(m.sum()) for m in masks], dtype=np.int64)
    n_rec = np.array([int(hit_all[m].sum()) for m in masks], dtype=np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = np.where(n_gt > 0, 100.0 * n_rec / np.maximum(n_gt, 1), np.nan)
    med = np.array([float(np.median(d_all[m])) if m.any() else math.nan for m in masks])
    return RecallBySupport(tuple(_bin_label(lo, hi) for lo, hi in b) + ("all",), n_gt, n_rec, recall, med)
