"""The documented GT tie rule of average_precision (simfuse.metrics; protocols in
simfuse.metrics._ap), on hand cases whose answers are worked out from the documented rules.

- protocol "exact": predictions in descending score order each take the unmatched GT of highest
  IoU, **ties to the lower GT row**.
- protocol "kitti" (the official tool, where the installed simfuse has it): GTs are **visited in
  row order**, each taking the untaken detection of highest IoU, so a detection at equal IoU to
  two GTs goes to the lower row too.

Random frames never tie exactly and the naive reference makes the same choice as the fast path,
so only a hand case can catch a matcher that breaks the tie the other way.
"""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from simfuse.boxes import iou_bev
from simfuse.metrics import average_precision, average_precision_naive, match_to_gt

_HAS_PROTOCOL = "protocol" in inspect.signature(average_precision).parameters
PROTOCOLS = ("exact", "kitti") if _HAS_PROTOCOL else ("exact",)


def car(x, y):
    return np.array([x, y, 0.0, 4.0, 2.0, 1.5, 0.0])


# P and Q are 1 m apart side by side. A sits exactly between them: BEV IoU 6/10 = 0.6 with each
# (exact in float64: every coordinate is dyadic). B overlaps P only: IoU 5.5/10.5 = 0.524 with P,
# 2.75/13.25 = 0.21 with Q; A outranks B in score and in IoU with P.
P, Q, A, B = car(10, 0.5), car(10, -0.5), car(10, 0), car(11.25, 0.5)
PRED = (np.array([A, B]), np.array([0.9, 0.8]), np.array([1, 1]))
N_COPIES = 50  # 100 GTs: clear of the official tool's few-GT rounding (fewer than 41 GTs)


def _ap(fn, gt_rows, protocol):
    gt = (np.array(gt_rows), np.array([1, 1]))
    kw = {"protocol": protocol} if _HAS_PROTOCOL else {}
    r = fn([PRED] * N_COPIES, [gt] * N_COPIES, kinds=("bev",), iou_thresholds=(0.5,), **kw)
    return r.get(1, "bev", 0.5)


def test_the_hand_case_is_an_exact_tie():
    assert np.asarray(iou_bev(A[None], np.array([P, Q]))).tolist() == [[0.6, 0.6]]  # the tie the rule is about
    m = match_to_gt(A[None], np.array([P, Q]), iou="bev")
    assert m.gt_index[0] == 0  # match_to_gt documents the same rule: ties to the lower row
    assert match_to_gt(A[None], np.array([Q, P]), iou="bev").gt_index[0] == 0


@pytest.mark.parametrize("fn", [average_precision, average_precision_naive], ids=["fast", "naive"])
@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_gt_tie_goes_to_the_lower_row(fn, protocol):
    # GT rows (P, Q): A takes P (row 0) by the tie rule; B then finds only Q at IoU 0.21 < 0.5 and is
    # a false positive: recall 1/2 with precision 1. Were the tie broken to the higher row, A would
    # take Q, B would take P, and every GT would be found.
    p_first = _ap(fn, [P, Q], protocol)
    # GT rows (Q, P): A takes Q (row 0), B takes P: all found, no false positive.
    q_first = _ap(fn, [Q, P], protocol)
    assert q_first == 100.0
    # recall positions 1/40 .. 20/40 at precision 1, the rest 0 (the official tool's nearest-position
    # rule lands on 20/40 too: the final recall 1/2 is a position)
    assert p_first == 50.0
