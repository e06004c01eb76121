"""Metrics: repair quality, pseudo-label reliability, KITTI-style AP and recall by point support.

Repair quality (:mod:`simfuse.metrics._report`): :func:`match_to_gt`, :func:`yaw_error`, :func:`box_point_consistency`
and the per-frame / many-frame aggregate :func:`repair_report` / :class:`RepairAccumulator`.
Pseudo-label reliability (paper Fig. 5): :func:`reliability_table`, :func:`plot_reliability`.
Detection evaluation (paper §IV): :func:`average_precision` (the official KITTI R40 / R11 protocol
by default, or exact interpolation; easy / moderate / hard), :func:`recall_by_support`. Definitions and the reasons for them: docs/decisions.md
("Repair-quality metrics", "Evaluation").

Conventions: IoU is in [0, 1], rates and the reliability ``Q`` are fractions; AP and recall are in
percent (as in the paper's tables and the KITTI tools). Yaw errors are radians; the reports give
the *heading* error (modulo 2 pi, in [0, pi]: a flipped heading is an error for a detector with a
direction classifier) and the *axis* error (modulo pi, in [0, pi/2]) side by side.
"""

from __future__ import annotations

from ._ap import APGroundTruth, APPredictions, APResult, average_precision, average_precision_naive
from ._consistency import box_point_consistency, box_point_consistency_naive
from ._recall import RecallBySupport, recall_by_support
from ._reliability import ReliabilityTable, plot_reliability, reliability_table
from ._report import (GroupStats, MatchResult, RepairAccumulator, RepairReport, Summary, match_to_gt,
                      repair_report, yaw_error)

__all__ = [
    "MatchResult",
    "match_to_gt",
    "yaw_error",
    "box_point_consistency",
    "box_point_consistency_naive",
    "Summary",
    "GroupStats",
    "RepairReport",
    "RepairAccumulator",
    "repair_report",
    "ReliabilityTable",
    "reliability_table",
    "plot_reliability",
    "APResult",
    "APGroundTruth",
    "APPredictions",
    "average_precision",
    "average_precision_naive",
    "RecallBySupport",
    "recall_by_support",
]
