"""The official KITTI protocol of :func:`simfuse.metrics.average_precision` (``protocol="kitti"``).

Private; the rules are stated in :mod:`simfuse.metrics._ap` and docs/decisions.md D-13.1. They
follow the statistics of OpenPCDet's ``kitti_object_eval_python/eval.py`` (the code behind
``get_official_eval_result``), re-implemented here and checked equal on seeded random cases.

Row statuses, per evaluated class ``c`` (the official ``ignored_gt`` / ``ignored_det``):

- GT: ``0`` counted (class ``c``, not ignored, within the difficulty); ``1`` ignored but matchable
  (class ``c`` outside the difficulty or under the caller's ``ignore`` mask, or a neighbouring
  class such as Van for Car): it absorbs one detection, which then counts as neither TP nor FP;
  ``-1`` absent (any other class, DontCare).
- detection: ``1`` when the difficulty's minimum 2D height is set and its box is lower (any
  class); else ``0`` for class ``c``, ``-1`` otherwise.
"""

from __future__ import annotations

import math
from typing import List, Sequence, Tuple

import numba
import numpy as np

__all__: List[str] = []

#: Per difficulty: (minimum 2D box height in px, maximum occlusion level, maximum truncation).
#: KITTI devkit / OpenPCDet ``clean_data``; ``all`` applies no limit.
DIFFICULTY_LIMITS = {
    "easy": (40.0, 0, 0.15),
    "moderate": (25.0, 1, 0.30),
    "hard": (25.0, 2, 0.50),
    "all": (-math.inf, math.inf, math.inf),
}

#: Score thresholds sampled by the official tool: 41 recall positions 0, 1/40, ..., 1.
N_SAMPLE = 41


def gt_status(labels: np.ndarray, ignore: np.ndarray, hard: np.ndarray, c: int, neighbours: Sequence[int]) -> np.ndarray:
    """(G,) int64 status of GT rows for class ``c`` (module docstring)."""
    own = labels == c
    out = np.full(labels.shape[0], -1, dtype=np.int64)
    out[own] = np.where(ignore[own] | hard[own], 1, 0)
    out[~own & np.isin(labels, np.asarray(list(neighbours), dtype=np.int64))] = 1
    return out


def det_status(labels: np.ndarray, small: np.ndarray, c: int) -> np.ndarray:
    """(P,) int64 status of detections for class ``c`` (module docstring)."""
    return np.where(small, 1, np.where(labels == c, 0, -1)).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Fast implementation


@numba.njit(cache=True)
def _kitti_match_kernel(iou, gts, dets, scores, thr, tau, by_overlap, tp_scores, n_tp):  # pragma: no cover - numba
    """One frame. ``iou`` (P, G) rows in the caller's order; GTs visited in row order.

    ``by_overlap=False`` (the pass that collects TP scores): each GT takes the untaken detection
    of highest score with IoU > thr (ties: lower row). ``True`` (the pass at score threshold
    ``tau``): among detections with score >= tau, the untaken status-0 detection of highest IoU
    (ties: lower row), else the first status-1 one. Returns (tp, fp, fn, n_tp) and appends TP
    scores to ``tp_scores[n_tp:]``."""
    p, g = iou.shape
    taken = np.zeros(p, dtype=np.bool_)
    tp = 0
    fn = 0
    for i in range(g):
        if gts[i] == -1:
            continue
        best = -1
        best_v = 0.0
        best_small = False
        for j in range(p):
            if dets[j] == -1 or taken[j] or scores[j] < tau or not iou[j, i] > thr:
                continue
            if not by_overlap:
                if best < 0 or scores[j] > best_v:
                    best, best_v = j, scores[j]
            elif dets[j] == 0:
                if best < 0 or best_small or iou[j, i] > best_v:
                    best, best_v, best_small = j, iou[j, i], False
            elif best < 0:
                best, best_small = j, True
        if best < 0:
            if gts[i] == 0:
                fn += 1
            continue
        taken[best] = True
        if gts[i] == 0 and dets[best] == 0:
            tp += 1
            tp_scores[n_tp] = scores[best]
            n_tp += 1
    fp = 0
    for j in range(p):
        if dets[j] == 0 and not taken[j] and scores[j] >= tau:
            fp += 1
    return tp, fp, fn, n_tp


@numba.njit(cache=True)
def _kitti_counts_kernel(iou_flat, iou_off, p_off, g_off, gts, dets, scores, thr, taus):  # pragma: no cover
    """Pass 2 over all frames: (T, 3) int64 (tp, fp, fn) at each score threshold ``taus[t]``."""
    counts = np.zeros((taus.shape[0], 3), dtype=np.int64)
    scratch = np.empty(g_off[-1] + 1, dtype=np.float64)
    for f in range(p_off.shape[0] - 1):
        p0, p1, g0, g1 = p_off[f], p_off[f + 1], g_off[f], g_off[f + 1]
        iou = iou_flat[iou_off[f]:iou_off[f + 1]].reshape(p1 - p0, g1 - g0)
        for t in range(taus.shape[0]):
            tp, fp, fn, _ = _kitti_match_kernel(iou, gts[g0:g1], dets[p0:p1], scores[p0:p1], thr, taus[t], True,
                                                scratch, 0)
            counts[t, 0] += tp
            counts[t, 1] += fp
            counts[t, 2] += fn
    return counts


@numba.njit(cache=True)
def _kitti_tp_scores_kernel(iou_flat, iou_off, p_off, g_off, gts, dets, scores, thr):  # pragma: no cover
    """Pass 1 over all frames: the scores of the true positives."""
    out = np.empty(g_off[-1] + 1, dtype=np.float64)
    n = 0
    for f in range(p_off.shape[0] - 1):
        p0, p1, g0, g1 = p_off[f], p_off[f + 1], g_off[f], g_off[f + 1]
        iou = iou_flat[iou_off[f]:iou_off[f + 1]].reshape(p1 - p0, g1 - g0)
        _, _, _, n = _kitti_match_kernel(iou, gts[g0:g1], dets[p0:p1], scores[p0:p1], thr, -np.inf, False, out, n)
    return out[:n]


@numba.njit(cache=True)
def _kitti_thresholds_kernel(desc, n_gt):  # pragma: no cover - numba
    """The official choice of at most 41 score thresholds from TP scores in descending order.

    Position ``k`` (recall ``k/40``, accumulated in float64 as the official tool does) takes the
    first TP whose recall ``(i+1)/n_gt`` is not further from it than the next TP's; the last TP
    is always taken, so a final recall between two positions credits one more position."""
    out = np.empty(desc.shape[0], dtype=np.float64)
    k = 0
    target = 0.0
    n = desc.shape[0]
    for i in range(n):
        here = (i + 1) / n_gt
        nxt = (i + 2) / n_gt if i < n - 1 else here
        if i < n - 1 and (nxt - target) < (target - here):
            continue
        out[k] = desc[i]
        k += 1
        target += 1.0 / (N_SAMPLE - 1.0)
    return out[:k]


def _pack(frames):
    p_off = np.zeros(len(frames) + 1, dtype=np.int64)
    g_off = np.zeros(len(frames) + 1, dtype=np.int64)
    iou_off = np.zeros(len(frames) + 1, dtype=np.int64)
    for f, (m, gs, ds, _) in enumerate(frames):
        p_off[f + 1] = p_off[f] + ds.size
        g_off[f + 1] = g_off[f] + gs.size
        iou_off[f + 1] = iou_off[f] + m.size
    cat = lambda xs, dt: np.concatenate([np.asarray(x, dt).ravel() for x in xs] + [np.zeros(0, dt)])  # noqa: E731
    return (cat([m for m, _, _, _ in frames], np.float64), iou_off, p_off, g_off,
            cat([g for _, g, _, _ in frames], np.int64), cat([d for _, _, d, _ in frames], np.int64),
            cat([s for _, _, _, s in frames], np.float64))


def _ap_from_precision(prec: np.ndarray, recall_positions: int) -> float:
    """R40: mean over positions 1..40 of the 41 interpolated precisions; R11: positions 0, 4, .., 40."""
    idx = range(1, N_SAMPLE) if recall_positions == 40 else range(0, N_SAMPLE, 4)
    total = 0.0
    for i in idx:
        total += float(prec[i])
    return total / recall_positions * 100.0


def _precision(counts: np.ndarray) -> np.ndarray:
    """Interpolated precision at the 41 sample positions from (T, 3) (tp, fp, fn) counts."""
    tp, fp = counts[:, 0].astype(np.float64), counts[:, 1].astype(np.float64)
    # tp + fp == 0 needs a detection taken by an ignored GT at every score: 0 (the official tool: nan)
    p = np.divide(tp, tp + fp, out=np.zeros_like(tp), where=(tp + fp) > 0)
    out = np.zeros(N_SAMPLE)
    if p.size:
        out[:p.size] = np.maximum.accumulate(p[::-1])[::-1]
    return out


def kitti_ap(frames: List[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], thr: float,
             recall_positions: int) -> float:
    """AP in percent. frames: per frame ``(iou (P, G), gt status (G,), det status (P,), scores (P,))``."""
    n_gt = int(sum(int((gs == 0).sum()) for _, gs, _, _ in frames))
    if n_gt == 0:
        return math.nan
    packed = _pack(frames)
    tps = _kitti_tp_scores_kernel(*packed, float(thr))
    taus = _kitti_thresholds_kernel(np.sort(tps)[::-1].copy(), n_gt)
    if taus.size == 0:
        return 0.0
    return _ap_from_precision(_precision(_kitti_counts_kernel(*packed, float(thr), taus)), recall_positions)


# --------------------------------------------------------------------------------------------
# Slow reference: the same rules as plain loops over Python lists


def _match_naive(iou, gts, dets, scores, thr, tau, by_overlap):
    """(tp, fp, fn, TP scores) of one frame; lists in, lists out (rules in the kernel docstring)."""
    taken = set()
    tp, fn, tp_scores = 0, 0, []
    for i, gs in enumerate(gts):
        if gs == -1:
            continue
        ok = [j for j in range(len(dets)) if dets[j] != -1 and j not in taken and scores[j] >= tau
              and iou[j][i] > thr]
        if not ok:
            chosen = None
        elif not by_overlap:
            chosen = max(ok, key=lambda j: (scores[j], -j))
        else:
            full = [j for j in ok if dets[j] == 0]
            chosen = max(full, key=lambda j: (iou[j][i], -j)) if full else ok[0]
        if chosen is None:
            fn += gs == 0
            continue
        taken.add(chosen)
        if gs == 0 and dets[chosen] == 0:
            tp += 1
            tp_scores.append(scores[chosen])
    fp = sum(1 for j in range(len(dets)) if dets[j] == 0 and j not in taken and scores[j] >= tau)
    return tp, fp, fn, tp_scores


def kitti_ap_naive(frames, thr: float, recall_positions: int) -> float:
    """Plain-Python reference of :func:`kitti_ap` (same arguments)."""
    frames = [([list(map(float, row)) for row in np.asarray(m).tolist()], list(map(int, gs)), list(map(int, ds)),
               list(map(float, sc))) for m, gs, ds, sc in frames]
    n_gt = sum(gs.count(0) for _, gs, _, _ in frames)
    if n_gt == 0:
        return math.nan
    tp_scores = sorted((s for m, gs, ds, sc in frames for s in _match_naive(m, gs, ds, sc, thr, -math.inf, False)[3]),
                       reverse=True)
    taus, target = [], 0.0
    for i, s in enumerate(tp_scores):
        last = i == len(tp_scores) - 1
        here, nxt = (i + 1) / n_gt, (i + 2) / n_gt
        if not last and (nxt - target) < (target - here):
            continue  # the next TP is nearer to this recall position
        taus.append(s)
        target += 1.0 / (N_SAMPLE - 1.0)
    precision = []
    for tau in taus:
        tp = fp = 0
        for m, gs, ds, sc in frames:
            a, b, _, _ = _match_naive(m, gs, ds, sc, thr, tau, True)
            tp, fp = tp + a, fp + b
        precision.append(tp / (tp + fp) if tp + fp else 0.0)
    interp = [max(precision[i:]) if i < len(precision) else 0.0 for i in range(N_SAMPLE)]
    return _ap_from_precision(np.array(interp), recall_positions)
