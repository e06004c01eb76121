"""Repair quality of :mod:`simfuse.metrics` (private; re-exported there): :func:`match_to_gt`,
:func:`yaw_error` and the per-frame / many-frame aggregate :func:`repair_report` /
:class:`RepairAccumulator` (definitions: docs/decisions.md, "Repair-quality metrics")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, NamedTuple

import numpy as np

from ._consistency import box_point_consistency
from .._validation import check_array, check_boxes, check_labels, check_points, check_vector, to_numpy
from ..boxes import iou_3d, iou_bev, points_in_boxes_mask

__all__ = ["MatchResult", "match_to_gt", "yaw_error", "Summary", "GroupStats", "RepairReport", "RepairAccumulator",
           "repair_report"]


class MatchResult(NamedTuple):
    """Result of :func:`match_to_gt` for M boxes.

    gt_index: (M,) int64 — the GT row of highest IoU (ties: the lower row), -1 when no GT overlaps
    iou: (M,) float64 — that IoU, 0 where ``gt_index == -1``

    >>> import numpy as np
    >>> m = MatchResult(np.array([1, -1]), np.array([0.8, 0.0]))
    >>> m.gt_index.tolist(), m.iou.tolist()
    ([1, -1], [0.8, 0.0])
    """

    gt_index: np.ndarray
    iou: np.ndarray


def match_to_gt(boxes: Any, gt_boxes: Any, *, iou: str = "3d", labels: Any = None,
                gt_labels: Any = None) -> MatchResult:
    """Best-IoU ground-truth box of every box (not one-to-one: two boxes may share a GT).

    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    gt_boxes: (G, 7) float — ground truth, same convention.
    iou: ``"3d"`` or ``"bev"``.
    labels, gt_labels: optional (M,), (G,) int — when both are given only same-class pairs match.
    Returns :class:`MatchResult`.

    >>> import numpy as np
    >>> gt = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> m = match_to_gt(np.array([[10, 0, 0, 4, 2, 1.5, 0], [50, 0, 0, 4, 2, 1.5, 0]], float), gt)
    >>> m.gt_index.tolist(), m.iou.tolist()
    ([1, -1], [1.0, 0.0])
    """
    b = check_boxes(boxes, "boxes")
    g = check_boxes(gt_boxes, "gt_boxes")
    if iou not in ("3d", "bev"):
        raise ValueError(f"iou: expected '3d' or 'bev', got {iou!r}")
    if (labels is None) != (gt_labels is None):
        raise ValueError("labels, gt_labels: expected both or neither, got only "
                         + ("labels" if labels is not None else "gt_labels"))
    idx = np.full(b.shape[0], -1, dtype=np.int64)
    val = np.zeros(b.shape[0], dtype=np.float64)
    if b.shape[0] == 0 or g.shape[0] == 0:
        return MatchResult(idx, val)
    m = np.array(iou_3d(b, g) if iou == "3d" else iou_bev(b, g), dtype=np.float64)
    if labels is not None:
        la = check_labels(labels, "labels", n=b.shape[0])
        lg = check_labels(gt_labels, "gt_labels", n=g.shape[0])
        m[la[:, None] != lg[None, :]] = 0.0
    best = np.argmax(m, axis=1)
    bv = m[np.arange(b.shape[0]), best]
    ok = bv > 0
    idx[ok] = best[ok]
    val[ok] = bv[ok]
    return MatchResult(idx, val)


def yaw_error(boxes: Any, gt_boxes: Any, *, flip_invariant: bool = False) -> Any:
    """Absolute yaw error of each box against the GT box in the same row.

    boxes, gt_boxes: (M, 7) float — docs/method.md §1 boxes, row i is compared with row i.
    flip_invariant: False — the heading error, the difference wrapped to (-pi, pi] (docs/method.md §1)
        then absolute, in [0, pi]; True — the axis error, ``min(e, pi - e)`` in [0, pi/2]
        (``yaw`` and ``yaw + pi`` are the same solid).
    Returns (M,) float64 radians (torch ``boxes`` -> torch out).

    >>> import numpy as np
    >>> a = np.array([[0, 0, 0, 4, 2, 1.5, 3.0]]); g = np.array([[0, 0, 0, 4, 2, 1.5, -3.0]])
    >>> round(float(yaw_error(a, g)[0]), 6), round(float(yaw_error(a, a + [0, 0, 0, 0, 0, 0, np.pi])[0]), 6)
    (0.283185, 3.141593)
    """
    _, restore = to_numpy(boxes, "boxes")
    b = check_boxes(boxes, "boxes")
    g = check_boxes(gt_boxes, "gt_boxes")
    if g.shape != b.shape:
        raise ValueError(f"gt_boxes: expected shape {b.shape} (one GT per row of boxes), got {g.shape}")
    if not isinstance(flip_invariant, (bool, np.bool_)):
        raise TypeError(f"flip_invariant: expected a bool, got {type(flip_invariant).__name__}")
    d = np.remainder(b[:, 6] - g[:, 6], 2.0 * np.pi)  # [0, 2pi)
    e = np.where(d > np.pi, 2.0 * np.pi - d, d)  # |wrap to (-pi, pi]|, in [0, pi]
    if flip_invariant:
        e = np.minimum(e, np.pi - e)
    return restore(e)


# --------------------------------------------------------------------------------------------
# Repair report


class Summary(NamedTuple):
    """Mean and median of n values (``nan`` when n == 0).

    >>> s = Summary.of([1.0, 2.0, 6.0])
    >>> s, Summary.of([]).as_dict()
    (Summary(mean=3.0, median=2.0, n=3), {'mean': None, 'median': None, 'n': 0})
    """

    mean: float
    median: float
    n: int

    @staticmethod
    def of(values: np.ndarray) -> "Summary":
        v = np.asarray(values, dtype=np.float64)
        if v.size == 0:
            return Summary(math.nan, math.nan, 0)
        return Summary(float(v.mean()), float(np.median(v)), int(v.size))

    def as_dict(self) -> Dict[str, Any]:
        nn = lambda x: None if math.isnan(x) else x  # noqa: E731
        return {"mean": nn(self.mean), "median": nn(self.median), "n": self.n}


_PER_ROW = ("iou_bev_before", "iou_bev_after", "iou_3d_before", "iou_3d_after", "yaw_error_before",
            "yaw_error_after", "yaw_axis_error_before", "yaw_axis_error_after", "points_before", "points_after",
            "consistency_before", "consistency_after")
_NEEDS_GT = frozenset(_PER_ROW[:8])


class GroupStats(NamedTuple):
    """Before/after summaries of one group of pseudo objects (all, simulated or kept).

    IoU and yaw fields summarise the rows with an assigned GT (see :class:`RepairReport`); points
    (in-box point counts) and consistency (:func:`box_point_consistency`) summarise every row.

    >>> import numpy as np
    >>> gt = np.array([[10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> no_points = np.zeros((0, 4), np.float32)
    >>> shifted = gt + [0.5, 0, 0, 0, 0, 0, 0]
    >>> g = repair_report(gt, shifted, gt, np.array([True]), no_points, no_points).simulated
    >>> g.n, g.n_with_gt, round(g.iou_bev_before.mean, 4), g.iou_bev_after.median, g.points_after.mean
    (1, 1, 0.7778, 1.0, 0.0)
    """

    n: int
    n_with_gt: int
    iou_bev_before: Summary
    iou_bev_after: Summary
    iou_3d_before: Summary
    iou_3d_after: Summary
    yaw_error_before: Summary
    yaw_error_after: Summary
    yaw_axis_error_before: Summary
    yaw_axis_error_after: Summary
    points_before: Summary
    points_after: Summary
    consistency_before: Summary
    consistency_after: Summary

    def as_dict(self) -> Dict[str, Any]:
        return {k: (v.as_dict() if isinstance(v, Summary) else v) for k, v in self._asdict().items()}


@dataclass(frozen=True)
class RepairReport:
    """Repair quality over one or many frames (:func:`repair_report`, :class:`RepairAccumulator`).

    Each pseudo object is assigned the GT box its *original* pseudo box overlaps most in BEV
    (:func:`match_to_gt`, ``iou="bev"``); when it overlaps none, the GT its repaired box overlaps
    most; else it has no GT (a false positive) and is left out of the IoU and yaw summaries. Before
    and after are measured against the same GT, so each object is a paired comparison.
    ``match_rate`` = simulated / pseudo objects (the fraction Target Simulation replaced).

    >>> import numpy as np
    >>> gt = np.array([[10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> pseudo = np.array([[10.5, 0, 0, 4, 2, 1.5, 0], [40, 0, 0, 4, 2, 1.5, 0]])  # the 2nd is a false positive
    >>> no_points = np.zeros((0, 4), np.float32)
    >>> repaired = np.vstack([gt, pseudo[1:]])
    >>> r = repair_report(gt, pseudo, repaired, np.array([True, False]), no_points, no_points)
    >>> r.n_pseudo, r.n_simulated, r.match_rate, r.kept.n, r.kept.n_with_gt
    (2, 1, 0.5, 1, 0)
    >>> r.as_dict()["all"]["iou_3d_after"]
    {'mean': 1.0, 'median': 1.0, 'n': 1}
    """

    n_frames: int
    n_gt: int
    n_pseudo: int
    n_simulated: int
    match_rate: float
    all: GroupStats
    simulated: GroupStats
    kept: GroupStats

    def as_dict(self) -> Dict[str, Any]:
        """JSON-able nested dict (``nan`` -> ``None``)."""
        return {"n_frames": self.n_frames, "n_gt": self.n_gt, "n_pseudo": self.n_pseudo,
                "n_simulated": self.n_simulated, "match_rate": None if math.isnan(self.match_rate) else self.match_rate,
                "all": self.all.as_dict(), "simulated": self.simulated.as_dict(), "kept": self.kept.as_dict()}


def _in_box_counts(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(points_in_boxes_mask(points, boxes)).sum(axis=1).astype(np.int64)


class RepairAccumulator:
    """Collects per-object repair metrics frame by frame; :meth:`report` aggregates them.

    >>> import numpy as np
    >>> gt = np.array([[10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> acc = RepairAccumulator()
    >>> acc.add(gt, gt + [0.5, 0, 0, 0, 0, 0, 0], gt, np.array([True]), np.zeros((0, 4), np.float32),
    ...         np.zeros((0, 4), np.float32))
    >>> r = acc.report(); r.match_rate, round(r.all.iou_3d_before.mean, 4), r.all.iou_3d_after.mean
    (1.0, 0.7778, 1.0)
    """

    def __init__(self) -> None:
        self._rows: Dict[str, List[np.ndarray]] = {k: [] for k in _PER_ROW + ("simulated", "has_gt")}
        self._n_frames = 0
        self._n_gt = 0

    def add(self, gt_boxes: Any, pseudo_boxes: Any, repaired_boxes: Any, simulated: Any, points_before: Any,
            points_after: Any, *, origin: Any = (0.0, 0.0, 0.0), cell: float = 0.2, band: float = 0.2) -> None:
        """Add one frame (arguments as for :func:`repair_report`)."""
        g = check_boxes(gt_boxes, "gt_boxes")
        pb = check_boxes(pseudo_boxes, "pseudo_boxes")
        rb = check_boxes(repaired_boxes, "repaired_boxes")
        if rb.shape != pb.shape:
            raise ValueError(f"repaired_boxes: expected shape {pb.shape} (one per pseudo box), got {rb.shape}")
        sim = check_array(simulated, "simulated", shape=(pb.shape[0],), dtype=np.int64, kind="int")
        if sim.size and (sim.min() < 0 or sim.max() > 1):
            raise ValueError(f"simulated: expected a bool mask, got values in [{sim.min()}, {sim.max()}]")
        sim = sim.astype(np.bool_)
        p0 = check_points(points_before, "points_before")
        p1 = check_points(points_after, "points_after")
        o = check_vector(origin, "origin")
        before = match_to_gt(pb, g, iou="bev")
        after = match_to_gt(rb, g, iou="bev")
        gi = np.where(before.gt_index >= 0, before.gt_index, after.gt_index)
        has = gi >= 0
        gm = g[gi[has]]
        row: Dict[str, np.ndarray] = {}
        for when, boxes in (("before", pb[has]), ("after", rb[has])):
            k = np.arange(gm.shape[0])
            row[f"iou_bev_{when}"] = np.asarray(iou_bev(boxes, gm))[k, k] if k.size else np.zeros(0)
            row[f"iou_3d_{when}"] = np.asarray(iou_3d(boxes, gm))[k, k] if k.size else np.zeros(0)
            row[f"yaw_error_{when}"] = yaw_error(boxes, gm)
            row[f"yaw_axis_error_{when}"] = yaw_error(boxes, gm, flip_invariant=True)
        row["points_before"] = _in_box_counts(p0, pb)
        row["points_after"] = _in_box_counts(p1, rb)
        row["consistency_before"] = box_point_consistency(p0, pb, origin=o, cell=cell, band=band)
        row["consistency_after"] = box_point_consistency(p1, rb, origin=o, cell=cell, band=band)
        row["simulated"] = sim
        row["has_gt"] = has
        for k, v in row.items():
            self._rows[k].append(np.asarray(v))
        self._n_frames += 1
        self._n_gt += g.shape[0]

    def per_object(self) -> Dict[str, np.ndarray]:
        """Per-object arrays so far: ``simulated``/``has_gt`` (M,) bool, points/consistency (M,),
        IoU/yaw (M_gt,) for the rows with ``has_gt`` (in row order)."""
        return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in self._rows.items()}

    def report(self) -> RepairReport:
        """Aggregate everything added so far."""
        rows = self.per_object()
        sim = rows["simulated"].astype(bool)
        has = rows["has_gt"].astype(bool)

        def group(mask: np.ndarray) -> GroupStats:
            stats = {}
            for k in _PER_ROW:
                stats[k] = Summary.of(rows[k][mask[has]] if k in _NEEDS_GT else rows[k][mask])
            return GroupStats(n=int(mask.sum()), n_with_gt=int((mask & has).sum()), **stats)

        n = int(sim.size)
        return RepairReport(n_frames=self._n_frames, n_gt=self._n_gt, n_pseudo=n, n_simulated=int(sim.sum()),
                            match_rate=float(sim.mean()) if n else math.nan, all=group(np.ones(n, bool)),
                            simulated=group(sim), kept=group(~sim))


def repair_report(gt_boxes: Any, pseudo_boxes: Any, repaired_boxes: Any, simulated: Any, points_before: Any,
                  points_after: Any, *, origin: Any = (0.0, 0.0, 0.0), cell: float = 0.2,
                  band: float = 0.2) -> RepairReport:
    """Repair quality of one frame; for many frames use :class:`RepairAccumulator` (or pass lists).

    gt_boxes: (G, 7) float — ground truth (docs/method.md §1).
    pseudo_boxes: (M, 7) float — pseudo boxes before repair.
    repaired_boxes: (M, 7) float — after repair (``RepairedScan.boxes``: replacements where simulated).
    simulated: (M,) bool — rows replaced by Target Simulation (``RepairedScan.simulated``).
    points_before: (N, 3+C) float — the raw scan; points_after: (N', 3+C) — the repaired scan.
    origin: (3,) float — sensor position; cell, band: as for :func:`box_point_consistency`.
    Lists (one entry per frame) of each of the six arguments are accepted too.
    Returns :class:`RepairReport`.

    >>> import numpy as np
    >>> gt = np.array([[10, 0, 0, 4, 2, 1.5, 0]], float)
    >>> scan = np.float32([[8.0, 0, 0, 0.5], [9.0, 0.5, 0, 0.5]])  # both points in the repaired box only
    >>> r = repair_report(gt, gt + [1.5, 0, 0, 0, 0, 0, 0], gt, np.array([True]), scan, scan)
    >>> r.all.points_before.mean, r.all.points_after.mean, round(r.all.iou_3d_before.mean, 4)
    (0.0, 2.0, 0.4545)
    >>> repair_report([gt, gt], [gt, gt], [gt, gt], [np.array([False])] * 2, [scan] * 2, [scan] * 2).n_frames
    2
    """
    acc = RepairAccumulator()
    if isinstance(gt_boxes, list):
        args = (gt_boxes, pseudo_boxes, repaired_boxes, simulated, points_before, points_after)
        names = ("gt_boxes", "pseudo_boxes", "repaired_boxes", "simulated", "points_before", "points_after")
        for a, nm in zip(args, names):
            if not isinstance(a, list) or len(a) != len(gt_boxes):
                got = f"a list of length {len(a)}" if isinstance(a, list) else type(a).__name__
                raise ValueError(f"{nm}: expected a list of {len(gt_boxes)} frames like gt_boxes, got {got}")
        for frame in zip(*args):
            acc.add(*frame, origin=origin, cell=cell, band=band)
    else:
        acc.add(gt_boxes, pseudo_boxes, repaired_boxes, simulated, points_before, points_after, origin=origin,
                cell=cell, band=band)
    return acc.report()
