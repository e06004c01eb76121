"""A small logistic acceptance model per support bin for the verified gate (private; used by
:mod:`simfuse.gate._calibrate` and :mod:`simfuse.gate._verified`).

Beyond the paper (issue 11; docs/decisions.md D-11.13). ``VerifiedGate(rule="logistic")`` accepts
a verified candidate (one was posed, its coverage is > 0 and the vote found a class) when
``w . f + b >= t`` for its support bin, with the features below, all already computed by the gate:

    f = (coverage, free_space, 20 (cosine - 0.97), 20 (top-1 cosine - 0.97), log(1 + support) / 5)

(the fixed offsets and scales only put every feature on a unit-ish range so that one L2 penalty
fits them all). ``w, b`` are fitted by :func:`simfuse.gate.calibrate` on the same source-only
queries as the per-bin thresholds, by L2-penalised logistic regression (Newton's method,
:func:`fit_logistic`; :func:`fit_logistic_naive` is the gradient-descent reference), and ``t``
maximises ``TPR - negative_weight * FPR`` over the bin's queries, as for the thresholds.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

from ..memory._calibration import LOGISTIC_FEATURES

__all__ = ["N_FEATURES", "BUILTIN_LOGISTIC", "features", "fit_logistic", "fit_logistic_naive", "best_threshold",
           "fit_bin_logistic", "fit_bins", "logistic_scores"]

N_FEATURES = LOGISTIC_FEATURES  # the stored record validates rows of this width
#: Built-in ``(b, w_1 .. w_5, t)`` per support bin of ``VerifiedGate().bins``, the fallback of
#: ``rule="logistic"`` for a memory without calibration (``thresholds="auto"`` warns when it uses
#: them). The source-only calibration of a synthetic hard-world ``vehicle`` memory (60 scenes, seeds
#: 0-59, 1,509 entries; ``simfuse.gate.calibrate`` with its defaults on 60 further vehicle scenes,
#: seeds 60-119; docs/decisions.md D-11.13).
BUILTIN_LOGISTIC: Tuple[Tuple[float, ...], ...] = (
    (0.538442, 0.432346, -0.503869, 0.811019, 0.885764, 0.224928, -0.554062),
    (0.561447, 1.329454, -2.450511, 0.224495, 0.348712, -0.214929, -1.118131),
    (1.397150, 1.473203, -3.689698, 0.642839, 0.655800, -0.549420, -1.151417),
    (2.577948, 2.600820, -5.522562, 1.089719, 1.085914, -1.743549, -1.179270),
)
_L2 = 1.0  # penalty on the weights (not the intercept); features are unit-ish, so 1.0 is mild


def features(coverage: np.ndarray, free_space: np.ndarray, cosine: np.ndarray, top1: np.ndarray,
             support: np.ndarray) -> np.ndarray:
    """(Q, 5) float64 — the model's features (module docstring); every argument is (Q,)."""
    return np.stack([np.asarray(coverage, np.float64), np.asarray(free_space, np.float64),
                     20.0 * (np.asarray(cosine, np.float64) - 0.97), 20.0 * (np.asarray(top1, np.float64) - 0.97),
                     np.log1p(np.maximum(np.asarray(support, np.float64), 0.0)) / 5.0], axis=1)


def _loss_grad(beta: np.ndarray, xb: np.ndarray, y: np.ndarray, lam: float):
    from scipy.special import expit

    z = xb @ beta
    p = expit(z)  # no overflow warning for large |z|
    pen = np.r_[0.0, beta[1:]]
    loss = float(np.sum(np.logaddexp(0.0, z) - y * z) + 0.5 * lam * pen @ pen)
    return loss, xb.T @ (p - y) + lam * pen, p


def fit_logistic(x: np.ndarray, y: np.ndarray, lam: float = _L2, max_iter: int = 100) -> np.ndarray:
    """``(1 + D,)`` float64 — intercept then weights minimising the L2-penalised logistic loss
    ``sum(log(1 + e^z) - y z) + lam/2 |w|^2``, ``z = b + x w``, by Newton's method with step
    halving (the loss is strictly convex for ``lam > 0``). x: (Q, D) float; y: (Q,) bool."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    xb = np.c_[np.ones(x.shape[0]), x]
    beta = np.zeros(xb.shape[1])
    reg = lam * np.diag(np.r_[0.0, np.ones(x.shape[1])])
    loss, g, p = _loss_grad(beta, xb, y, lam)
    for _ in range(max_iter):
        h = (xb * (p * (1.0 - p))[:, None]).T @ xb + reg + 1e-9 * np.eye(xb.shape[1])
        step = np.linalg.solve(h, g)
        t = 1.0
        while True:
            cand = beta - t * step
            c_loss, c_g, c_p = _loss_grad(cand, xb, y, lam)
            if c_loss <= loss + 1e-12 or t < 1e-6:
                break
            t *= 0.5
        beta, loss, g, p = cand, c_loss, c_g, c_p
        if np.max(np.abs(t * step)) < 1e-10:
            break
    return beta


def fit_logistic_naive(x: np.ndarray, y: np.ndarray, lam: float = _L2, iters: int = 20000, lr: float = 0.5):
    """Reference for :func:`fit_logistic`: plain gradient descent on the mean loss (slow)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    xb = np.c_[np.ones(x.shape[0]), x]
    beta = np.zeros(xb.shape[1])
    n = max(x.shape[0], 1)
    for _ in range(iters):
        _, g, _ = _loss_grad(beta, xb, y, lam)
        beta = beta - lr * g / n
    return beta


def best_threshold(scores: np.ndarray, positive: np.ndarray, valid: np.ndarray, negative_weight: float) -> float:
    """The threshold ``t`` maximising ``TPR - negative_weight * FPR`` of ``valid & (scores >= t)``
    over all queries (invalid ones are always rejected); ties to the lowest ``t``. ``inf`` (reject
    all) when nothing beats it. scores, positive, valid: (Q,)."""
    s = np.asarray(scores, np.float64)
    pos = np.asarray(positive, bool)
    val = np.asarray(valid, bool)
    n_p, n_n = max(int(pos.sum()), 1), max(int((~pos).sum()), 1)
    cand = np.unique(s[val])
    best_j, best_t = 0.0, float("inf")  # rejecting everything scores 0
    for t in cand:
        a = val & (s >= t)
        j = np.count_nonzero(a & pos) / n_p - negative_weight * np.count_nonzero(a & ~pos) / n_n
        if j > best_j + 1e-12:
            best_j, best_t = j, float(t)
    return best_t


def fit_bin_logistic(x: np.ndarray, positive: np.ndarray, valid: np.ndarray,
                     negative_weight: float) -> Tuple[float, ...]:
    """``(b, w_1 .. w_5, t)`` for one support bin: the model fitted on its valid queries and the
    threshold of :func:`best_threshold`. x: (Q, 5); positive, valid: (Q,) bool."""
    val = np.asarray(valid, bool)
    beta = fit_logistic(x[val], positive[val])
    t = best_threshold(logistic_scores(np.r_[beta, 0.0], x), positive, val, negative_weight)
    return tuple(float(v) for v in beta) + (t,)


def fit_bins(x: np.ndarray, positive: np.ndarray, valid: np.ndarray, bins: np.ndarray, eligible: Sequence[int],
             n_bins: int, negative_weight: float):
    """``(rows, rates)`` of the calibration: one :func:`fit_bin_logistic` row per bin among
    ``eligible`` (the bins that fit their own thresholds) holding two verified positives and a
    verified negative; the other bins inherit the nearest fitted bin's (ties to the denser side,
    as the thresholds do); when no bin qualifies, one model pooled over all queries serves every
    bin (few source frames can spread their verified positives too thinly over the bins);
    ``([], [])`` when even that is impossible. ``rates``: ``(accepted positives, accepted negatives)`` per bin.

    x: (Q, 5) float; positive, valid: (Q,) bool; bins: (Q,) int support bin of each query.
    """
    pos = np.asarray(positive, bool)
    val = np.asarray(valid, bool)
    bins = np.asarray(bins, np.int64)

    def fits(m: np.ndarray) -> bool:
        return int((pos & val & m).sum()) >= 2 and bool((~pos & val & m).any())

    fitted = {b: fit_bin_logistic(x[bins == b], pos[bins == b], val[bins == b], negative_weight)
              for b in eligible if fits(bins == b)}
    if not fitted and fits(np.ones(bins.shape[0], bool)):
        pooled = fit_bin_logistic(x, pos, val, negative_weight)
        fitted = {b: pooled for b in range(n_bins)}
    if not fitted:
        return [], []
    rows, rates = [], []
    for b in range(n_bins):
        row = fitted[b] if b in fitted else fitted[min(fitted, key=lambda c: (abs(c - b), -c))]
        rows.append(row)
        m = bins == b
        a = val & (logistic_scores(np.asarray(row), x) >= row[-1])
        rates.append((float(a[m & pos].mean()) if (m & pos).any() else 0.0,
                      float(a[m & ~pos].mean()) if (m & ~pos).any() else 0.0))
    return rows, rates


def logistic_scores(model: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(Q,) float64 — ``b + x w`` for ``model = (b, w_1 .. w_D, t)``; x: (Q, D)."""
    m = np.asarray(model, np.float64)
    return m[0] + np.asarray(x, np.float64) @ m[1:-1]
