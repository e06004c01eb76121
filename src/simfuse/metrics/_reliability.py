"""Pseudo-label reliability by teacher confidence x in-box point support (paper Fig. 5).

Re-exported by :mod:`simfuse.metrics`; import from there. ``Q`` is the fraction of pseudo boxes
whose best ground-truth match reaches ``IoU >= iou_threshold`` (paper §IV "Reliability analysis").
Bins are half-open ``[lo, hi)`` except the last, which is closed ``[lo, hi]``: with the default
point edges ``(0, 16, 31, 64, 128, inf)`` the columns are 0-15, 16-30, 31-63, 64-127, >=128 points
(the paper's 0-15 / 16-30 / >=31 split is the marginal over the last three). Values outside the
outermost edges are left out and counted in ``n_excluded``.
"""

from __future__ import annotations

import io
import math
from typing import Any, Dict, NamedTuple, Sequence, Tuple

import numpy as np

from .._validation import check_array, check_fraction, check_scores

__all__ = ["ReliabilityTable", "reliability_table", "plot_reliability"]


class ReliabilityTable(NamedTuple):
    """Result of :func:`reliability_table`: S score bins (rows) x B point bins (columns).

    counts, hits: (S, B) int64 — pseudo boxes per cell, and those with IoU >= threshold
    q: (S, B) float64 — ``hits / counts`` (``nan`` for an empty cell)
    q_by_score, counts_by_score: (S,) — row marginals; q_by_points, counts_by_points: (B,)
    q_all: the overall fraction; n_excluded: values outside the bin edges

    >>> t = reliability_table([0.8, 0.2], [0.95, 0.4], [40, 3], score_bins=(0, 0.5, 1),
    ...                       point_bins=(0, 16, 1000))
    >>> t.counts.tolist(), t.score_labels, t.point_labels, t.q_by_score.tolist()
    ([[1, 0], [0, 1]], ('0-0.5', '0.5-1'), ('0-15', '16-1000'), [0.0, 1.0])
    """

    score_bins: Tuple[float, ...]
    point_bins: Tuple[float, ...]
    iou_threshold: float
    counts: np.ndarray
    hits: np.ndarray
    q: np.ndarray
    q_by_score: np.ndarray
    counts_by_score: np.ndarray
    q_by_points: np.ndarray
    counts_by_points: np.ndarray
    q_all: float
    n_excluded: int

    @property
    def score_labels(self) -> Tuple[str, ...]:
        """Row names, e.g. ``"0.3-0.5"``."""
        e = self.score_bins
        return tuple(f"{e[i]:g}-{e[i + 1]:g}" for i in range(len(e) - 1))

    @property
    def point_labels(self) -> Tuple[str, ...]:
        """Column names, e.g. ``"0-15"``, ``">=128"`` (integer edges: ``[lo, hi)`` = lo..hi-1)."""
        e = self.point_bins
        out = []
        for i in range(len(e) - 1):
            lo, hi = e[i], e[i + 1]
            if math.isinf(hi):
                out.append(f">={lo:g}")
            elif float(lo).is_integer() and float(hi).is_integer() and i < len(e) - 2:
                out.append(f"{lo:g}-{hi - 1:g}")
            else:
                out.append(f"{lo:g}-{hi:g}")
        return tuple(out)

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able dict (arrays as nested lists, ``nan`` -> ``None``)."""
        nn = lambda a: [None if math.isnan(v) else float(v) for v in np.ravel(a)]  # noqa: E731
        s, b = self.counts.shape
        return {"score_bins": list(self.score_bins),
                "point_bins": [None if math.isinf(v) else v for v in self.point_bins],
                "score_labels": list(self.score_labels), "point_labels": list(self.point_labels),
                "iou_threshold": self.iou_threshold, "counts": self.counts.tolist(), "hits": self.hits.tolist(),
                "q": [nn(self.q[i]) for i in range(s)], "q_by_score": nn(self.q_by_score),
                "counts_by_score": self.counts_by_score.tolist(), "q_by_points": nn(self.q_by_points),
                "counts_by_points": self.counts_by_points.tolist(),
                "q_all": None if math.isnan(self.q_all) else self.q_all, "n_excluded": self.n_excluded}


def _edges(bins: Any, name: str) -> np.ndarray:
    e = check_array(bins, name, shape=(None,), finite=False)
    if e.size < 2 or np.any(np.isnan(e)) or np.any(np.diff(e) <= 0) or np.isinf(e[0]):
        raise ValueError(f"{name}: expected >= 2 strictly increasing edges (finite first), "
                         f"got {np.asarray(bins).tolist()}")
    return e


def _bin_index(x: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Bin of each value (``[lo, hi)``, the last bin closed), -1 outside."""
    i = np.searchsorted(e, x, side="right") - 1
    i = np.where(x == e[-1], e.size - 2, i)
    return np.where((x < e[0]) | (x > e[-1]), -1, i)


def _ratio(h: np.ndarray, n: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, h / np.maximum(n, 1), np.nan)


def reliability_table(ious: Any, scores: Any, n_points: Any, *,
                      score_bins: Sequence[float] = (0.0, 0.3, 0.5, 0.7, 0.9, 1.0),
                      point_bins: Sequence[float] = (0, 16, 31, 64, 128, math.inf),
                      iou_threshold: float = 0.5) -> ReliabilityTable:
    """Fraction of pseudo boxes with ``IoU >= iou_threshold`` per confidence x point-support bin.

    ious: (M,) float in [0, 1] — each pseudo box's best IoU to GT (:func:`match_to_gt` ``.iou``)
    scores: (M,) float in [0, 1] — teacher confidences
    n_points: (M,) int >= 0 — points inside each pseudo box
    Returns :class:`ReliabilityTable`.

    >>> t = reliability_table([0.8, 0.2, 0.6], [0.95, 0.95, 0.1], [40, 40, 3])
    >>> t.q_all, int(t.counts[4, 2]), float(t.q[4, 2]), float(t.q[0, 0])
    (0.6666666666666666, 2, 0.5, 1.0)
    """
    iou = check_array(ious, "ious", shape=(None,))
    if iou.size and (iou.min() < 0 or iou.max() > 1):
        raise ValueError(f"ious: expected values in [0, 1], got range [{iou.min():.6g}, {iou.max():.6g}]")
    s = check_scores(scores, "scores", n=iou.size)
    n = check_array(n_points, "n_points", shape=(iou.size,), kind="int")
    if n.size and n.min() < 0:
        raise ValueError(f"n_points: expected counts >= 0, got minimum {n.min():g}")
    se = _edges(score_bins, "score_bins")
    pe = _edges(point_bins, "point_bins")
    t = check_fraction(iou_threshold, "iou_threshold")
    si, pi = _bin_index(s, se), _bin_index(n, pe)
    ok = (si >= 0) & (pi >= 0)
    good = iou >= t
    shape = (se.size - 1, pe.size - 1)
    counts = np.zeros(shape, np.int64)
    hits = np.zeros(shape, np.int64)
    np.add.at(counts, (si[ok], pi[ok]), 1)
    np.add.at(hits, (si[ok], pi[ok]), good[ok].astype(np.int64))
    n_all = int(counts.sum())
    return ReliabilityTable(
        score_bins=tuple(float(v) for v in se), point_bins=tuple(float(v) for v in pe), iou_threshold=t,
        counts=counts, hits=hits, q=_ratio(hits, counts),
        q_by_score=_ratio(hits.sum(1), counts.sum(1)), counts_by_score=counts.sum(1),
        q_by_points=_ratio(hits.sum(0), counts.sum(0)), counts_by_points=counts.sum(0),
        q_all=float(hits.sum() / n_all) if n_all else math.nan, n_excluded=int((~ok).sum()))


def plot_reliability(table: ReliabilityTable, path: Any, *, title: str = "Pseudo-label reliability") -> Any:
    """Write ``table`` as a heat map (cells: Q in percent and n), atomically; returns the Path.

    The format follows the suffix of ``path`` (``.png``, ``.svg``, ``.pdf``).

    table: a :class:`ReliabilityTable`; path: the output file (``.png``, ``.svg`` or ``.pdf``).

    >>> import os, tempfile
    >>> t = reliability_table([0.8, 0.2, 0.6], [0.95, 0.95, 0.1], [40, 40, 3])
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = plot_reliability(t, os.path.join(d, "reliability.svg"))
    ...     p.name, p.stat().st_size > 1000
    ('reliability.svg', True)
    """
    from .._atomic import as_path, atomic_write_bytes

    if not isinstance(table, ReliabilityTable):
        raise TypeError(f"table: expected a ReliabilityTable, got {type(table).__name__}")
    p = as_path(path, "path")
    fmt = p.suffix.lstrip(".").lower()
    if fmt not in ("png", "svg", "pdf"):
        raise ValueError(f"path: expected a .png, .svg or .pdf file name, got {str(p)!r}")
    if not isinstance(title, str):
        raise TypeError(f"title: expected a str, got {type(title).__name__}")
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # no pyplot: the global backend is untouched
    from matplotlib.figure import Figure

    s, b = table.counts.shape
    fig = Figure(figsize=(1.3 * b + 2.2, 0.75 * s + 1.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    q = np.ma.masked_invalid(100.0 * table.q)
    im = ax.imshow(q, origin="lower", cmap="viridis", vmin=0.0, vmax=100.0, aspect="auto")
    for i in range(s):
        for j in range(b):
            v = table.q[i, j]
            text = ("-" if math.isnan(v) else f"{100 * v:.1f}%") + f"\nn={table.counts[i, j]}"
            ax.text(j, i, text, ha="center", va="center", fontsize=8,
                    color="black" if (not math.isnan(v) and v > 0.6) else "white")
    ax.set_xticks(range(b), labels=list(table.point_labels))
    ax.set_yticks(range(s), labels=list(table.score_labels))
    ax.set_xlabel("points in pseudo box")
    ax.set_ylabel("teacher confidence")
    ax.set_facecolor("0.35")
    ax.set_title(f"{title} (Q@IoU>={table.iou_threshold:g})")
    fig.colorbar(im, ax=ax, label="Q (%)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt)
    return atomic_write_bytes(p, buf.getvalue())
