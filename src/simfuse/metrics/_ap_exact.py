"""The exact-interpolation protocol of :func:`simfuse.metrics.average_precision` (``protocol="exact"``).

Private; the rules are stated in :mod:`simfuse.metrics._ap`. Matching is prediction-driven
(descending score, each takes the best untaken GT at ``IoU >= threshold``) and the precision
envelope is evaluated exactly at every recall position ``k/R``.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import List

import numba
import numpy as np

__all__: List[str] = []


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


def exact_ap(frames, thr: float, r: int) -> float:
    """AP in percent. frames: per frame ``(iou (P, G) with rows in descending score order,
    scores (P,) in that order, GT ignore (G,) bool)``."""
    n_gt = int(sum(int((~ig).sum()) for _, _, ig in frames))
    scores, tps = [], []
    for m, ps, ig in frames:
        status, _ = _greedy_match_kernel(m, thr, ig)
        keep = status >= 0
        scores.append(ps[keep])
        tps.append(status[keep] == 1)
    return _ap_from_records(np.concatenate(scores) if scores else np.zeros(0),
                            np.concatenate(tps) if tps else np.zeros(0, bool), n_gt, r)


def exact_ap_naive(frames, thr: float, r: int) -> float:
    """Plain-Python reference of :func:`exact_ap` (same arguments; exact fractions for recall)."""
    n_gt = sum(1 for _, _, ig in frames for v in ig if not v)
    records = []  # (score, is_tp) of counted predictions
    for m, ps, ig in frames:
        taken = [False] * len(ig)
        for a in range(len(ps)):
            choice = None
            for want_ignored in (False, True):
                best_v = None
                for b in range(len(ig)):
                    if taken[b] or bool(ig[b]) != want_ignored:
                        continue
                    if m[a, b] >= thr and (best_v is None or m[a, b] > best_v):
                        choice, best_v = b, m[a, b]
                if choice is not None:
                    break
            if choice is None:
                records.append((ps[a], False))
            else:
                taken[choice] = True
                if not ig[choice]:
                    records.append((ps[a], True))
    if n_gt == 0:
        return math.nan
    curve = []  # (recall as a Fraction, precision) at every distinct score
    for s in sorted({sc for sc, _ in records}, reverse=True):
        n_tp = sum(1 for sc, ok in records if sc >= s and ok)
        n_all = sum(1 for sc, ok in records if sc >= s)
        curve.append((Fraction(n_tp, n_gt), n_tp / n_all))
    total = 0.0
    for q in range(1, r + 1):
        reached = [prec for rec, prec in curve if rec >= Fraction(q, r)]
        total += max(reached) if reached else 0.0
    return 100.0 * total / r
