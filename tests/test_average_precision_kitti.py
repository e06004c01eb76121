"""The official KITTI protocol of simfuse.metrics.average_precision (the default), difficulty levels,
neighbouring classes, threshold keys and the unevaluated-class count.

Expected values are derived by hand in the comments from the rules in simfuse.metrics._ap; the fast
implementation is compared with the plain reference on seeded random cases. (During development it
was also compared with OpenPCDet's own kitti_object_eval_python: docs/decisions.md D-13.1.)
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import iou_3d, iou_bev
from simfuse.metrics import APGroundTruth, APPredictions, average_precision, average_precision_naive

from .helpers import assert_same_ap

CAR = np.array([4.0, 2.0, 1.5])


def cars(n, spacing=10.0, y=0.0):
    return np.array([np.r_[spacing * i, y, 0.0, CAR, 0.0] for i in range(n)]).reshape(-1, 7)


def quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return fn(*args, **kwargs)


# --------------------------------------------------------------------------------------------
# Hand cases


def test_issue_example_official_sampling_credits_one_more_position():
    # 200 GT cars, the first 101 detected exactly with distinct scores, precision 1 throughout.
    # exact: positions k/40 <= 101/200 = 0.505 are k = 1..20 -> 50.0; R11: k/11 <= 0.505, k = 1..5.
    # kitti: the TP nearest each position k/40 for k = 0..20, plus the last TP (recall 0.505) as
    # a 22nd threshold: thresholds 1..21 of 1..40 have precision 1 -> 21/40; R11 takes
    # thresholds 0, 4, .., 20 -> 6 of 11.
    gt = cars(200)
    preds = [(gt[:101], np.linspace(0.99, 0.5, 101), np.ones(101, int))]
    gts = [(gt, np.ones(200, int))]
    r40 = average_precision(preds, gts)
    r11 = average_precision(preds, gts, recall_positions=11)
    assert r40.protocol == "kitti" and r40.difficulty == "all"
    assert all(v == pytest.approx(52.5, abs=1e-12) for v in r40.ap.values())
    assert all(v == pytest.approx(600 / 11, abs=1e-12) for v in r11.ap.values())
    ex40 = average_precision(preds, gts, protocol="exact")
    ex11 = average_precision(preds, gts, protocol="exact", recall_positions=11)
    assert all(v == 50.0 for v in ex40.ap.values())
    assert all(v == pytest.approx(500 / 11, abs=1e-12) for v in ex11.ap.values())


def test_recall_on_a_position_credits_nothing_extra():
    # 160 GT, 80 found: recall 0.5 is position 20; TP i = 4k - 1 is nearest position k, and
    # the last TP (i = 79) is position 20 itself -> 21 thresholds -> 20/40, as exact.
    gt = cars(160)
    preds = [(gt[:80], np.linspace(0.99, 0.5, 80), np.ones(80, int))]
    r = average_precision(preds, [(gt, np.ones(160, int))], kinds="bev", iou_thresholds=[0.7])
    assert r.get(1, "bev", 0.7) == pytest.approx(50.0, abs=1e-12)


@pytest.mark.parametrize("n, r40, r11", [(1, 0.0, 100 / 11), (2, 2.5, 100 / 11), (5, 10.0, 200 / 11),
                                         (40, 97.5, 1000 / 11), (41, 100.0, 100.0)])
def test_perfect_detector_is_capped_with_few_gts_and_warned(n, r40, r11):
    # one threshold per TP: n TPs fill thresholds 0..n-1, so R40 = (n - 1) / 40 and R11 counts
    # thresholds 0, 4, ... below n; 41 GTs are needed to reach 100
    gt = cars(n)
    preds = [(gt, np.linspace(0.99, 0.5, n), np.ones(n, int))]
    with pytest.warns(UserWarning, match="<= 40 counted GTs") if n <= 40 else warnings.catch_warnings():
        r = average_precision(preds, [(gt, np.ones(n, int))], kinds="3d", iou_thresholds=[0.7])
    assert r.get(1, "3d", 0.7) == pytest.approx(r40, abs=1e-12)
    r = quiet(average_precision, preds, [(gt, np.ones(n, int))], kinds="3d", iou_thresholds=[0.7],
              recall_positions=11)
    assert r.get(1, "3d", 0.7) == pytest.approx(r11, abs=1e-12)
    ex = average_precision(preds, [(gt, np.ones(n, int))], protocol="exact")
    assert all(v == 100.0 for v in ex.ap.values())


def test_match_needs_iou_strictly_above_the_threshold():
    # 41 cars 6 x 2 m, each predicted 2 m ahead: overlap 4 x 2 over a union of 8 x 2 -> IoU 0.5 exactly
    gt = np.array([[20.0 * i, 0, 0, 6, 2, 1.5, 0] for i in range(41)])
    pred = gt + [2, 0, 0, 0, 0, 0, 0]
    assert np.all(np.diag(np.asarray(iou_bev(pred, gt))) == 0.5) and np.all(np.diag(np.asarray(iou_3d(pred, gt))) == 0.5)
    preds = [(pred, np.linspace(0.99, 0.5, 41), np.ones(41, int))]
    gts = [(gt, np.ones(41, int))]
    r = average_precision(preds, gts, iou_thresholds=[0.5, 0.49])
    assert r.get(1, "bev", 0.5) == 0.0 and r.get(1, "3d", 0.5) == 0.0  # KITTI: IoU > t
    assert r.get(1, "bev", 0.49) == 100.0
    assert average_precision(preds, gts, iou_thresholds=[0.5], protocol="exact").get(1, "3d", 0.5) == 100.0  # >=


def _van_scene():
    # 80 cars found with scores 0.98 .. 0.5, and a Van (label 4) whose car-labelled detection
    # has the top score 0.99
    gt = cars(81)
    labels = np.r_[np.ones(80, int), 4]
    preds = [(gt, np.r_[np.linspace(0.98, 0.5, 80), 0.99], np.ones(81, int))]
    return preds, [(gt, labels)]


@pytest.mark.parametrize("protocol", ["kitti", "exact"])
def test_neighbouring_class_absorbs_a_detection(protocol):
    preds, gts = _van_scene()
    # as an ignored GT the Van takes the detection: neither TP nor FP -> precision 1 everywhere
    r = average_precision(preds, gts, classes=[1], neighbours={1: (4,)}, protocol=protocol)
    assert all(v == 100.0 for v in r.ap.values()) and r.n_gt == {1: 80}
    # without the rule the detection is an FP above every TP: at each threshold k TPs over k + 1
    # detections; the envelope is the last point, 80/81, at every position
    r = average_precision(preds, gts, classes=[1], protocol=protocol)
    assert all(v == pytest.approx(100 * 80 / 81, abs=1e-9) for v in r.ap.values())


def _kitti_gt(n, height, occluded=0, truncated=0.0):
    return APGroundTruth(cars(n, y=30.0), np.ones(n, int), bbox_height=np.full(n, float(height)),
                         occluded=np.full(n, occluded), truncated=np.full(n, float(truncated)))


@pytest.mark.parametrize("height, occluded, truncated, counted_in", [
    (40.0, 0, 0.0, ("moderate", "hard")),  # height <= 40 px is not easy
    (40.5, 0, 0.0, ("easy", "moderate", "hard")),
    (25.0, 0, 0.0, ()),  # <= 25 px is in no difficulty
    (30.0, 1, 0.3, ("moderate", "hard")),
    (30.0, 2, 0.3, ("hard",)),
    (30.0, 1, 0.31, ("hard",)),
    (50.0, 0, 0.15, ("easy", "moderate", "hard")),
    (50.0, 0, 0.51, ()),
    (50.0, 3, 0.0, ()),  # occlusion "unknown" is in no difficulty
])
def test_difficulty_limits(height, occluded, truncated, counted_in):
    gts = [_kitti_gt(3, height, occluded, truncated)]
    preds = [APPredictions(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), np.zeros(0))]
    for d in ("easy", "moderate", "hard"):
        r = quiet(average_precision, preds, gts, difficulty=d, classes=[1])
        assert r.n_gt == {1: 3 if d in counted_in else 0}, d
        assert r.difficulty == d
    assert quiet(average_precision, preds, gts, classes=[1]).n_gt == {1: 3}  # "all"


def test_difficulty_ignores_low_detections_and_hard_gts():
    # 80 easy cars (50 px) found, 80 moderate-only cars (30 px) missed, one extra detection of
    # 20 px with the top score and no GT.
    easy = _kitti_gt(80, 50.0)
    moderate = _kitti_gt(80, 30.0)
    gt = APGroundTruth(np.r_[easy.boxes, moderate.boxes + [0, 30, 0, 0, 0, 0, 0]], np.ones(160, int),
                       bbox_height=np.r_[easy.bbox_height, moderate.bbox_height], occluded=np.zeros(160, int),
                       truncated=np.zeros(160))
    extra = np.r_[-50.0, 0, 0, CAR, 0]
    pred = APPredictions(np.r_[easy.boxes, extra[None]], np.r_[np.linspace(0.98, 0.5, 80), 0.99], np.ones(81, int),
                         bbox_height=np.r_[np.full(80, 50.0), 20.0])
    # easy: the 30 px GTs are ignored, the 20 px detection too -> 100
    assert all(v == 100.0 for v in average_precision([pred], [gt], difficulty="easy").ap.values())
    # moderate: 160 counted GTs, 80 found at precision 1 (the low detection is still ignored):
    # recall 0.5 on position 20 -> 50
    r = average_precision([pred], [gt], difficulty="moderate")
    assert r.n_gt == {1: 160} and all(v == pytest.approx(50.0, abs=1e-12) for v in r.ap.values())
    # all: the low detection is an FP above every TP: thresholds 1..20 (i = 4k - 1) have precision
    # 4k / (4k + 1), the envelope is the last, 80/81 -> 20 * 80/81 / 40
    r = average_precision([pred], [gt])
    assert all(v == pytest.approx(100 * 20 * (80 / 81) / 40, abs=1e-9) for v in r.ap.values())


def test_low_detection_of_another_class_can_absorb_a_gt():
    # The official rule marks a detection under the minimum height as ignored whatever its class.
    # 41 cars (50 px); car 0 carries a 20 px *pedestrian* detection with the top score 0.99 and a
    # car detection with the lowest score 0.6; cars 1..40 are found with scores 0.98 .. 0.61.
    gt = _kitti_gt(41, 50.0)
    boxes = np.r_[gt.boxes[:1], gt.boxes[1:], gt.boxes[:1]]
    scores = np.r_[0.99, np.linspace(0.98, 0.61, 40), 0.6]
    pred = APPredictions(boxes, scores, np.r_[2, np.ones(41, int)], bbox_height=np.r_[20.0, np.full(41, 50.0)])
    # all: the pedestrian detection takes no part; 41 TPs at precision 1 -> 100
    assert all(v == 100.0 for v in average_precision([pred], [gt], classes=[1]).ap.values())
    # moderate: in the score pass car 0 takes the ignored pedestrian detection (highest score), so
    # only 40 TP scores give thresholds (all >= 0.61, so the 0.6 detection never enters):
    # thresholds 0..39 at precision 1 -> 39/40
    r = quiet(average_precision, [pred], [gt], classes=[1], difficulty="moderate")
    assert all(v == pytest.approx(100 * 39 / 40, abs=1e-12) for v in r.ap.values()) and r.n_gt == {1: 41}


def test_threshold_keys_are_robust_to_float32():
    gt = cars(3)
    r = quiet(average_precision, [(gt, np.array([0.9, 0.8, 0.7]), np.ones(3, int))], [(gt, np.ones(3, int))],
              iou_thresholds=np.array([0.7, 0.5], np.float32))
    assert r.iou_thresholds == (0.7, 0.5) and (1, "bev", 0.7) in r.ap
    assert r.get(1, "bev", 0.7) == r.get(1, "bev", np.float32(0.7)) == r.ap[(1, "bev", 0.7)]
    assert r.as_dict()["classes"]["1"]["bev@0.7"] == r.ap[(1, "bev", 0.7)]
    with pytest.raises(KeyError, match="thresholds"):
        r.get(1, "bev", 0.6)
    with pytest.raises(ValueError, match="distinct"):
        average_precision([], [], iou_thresholds=[0.7, np.float32(0.7)])


def test_predictions_of_classes_absent_from_the_gt_are_counted_and_warned():
    gt = cars(2)
    preds = [(np.r_[gt, gt], np.array([0.9, 0.8, 0.7, 0.6]), np.array([1, 1, 3, 3]))]
    with pytest.warns(UserWarning, match=r"2 predictions of classes \[3\]"):
        r = average_precision(preds, [(gt, np.ones(2, int))], protocol="exact")
    assert r.n_pred_unevaluated == {3: 2} and r.as_dict()["n_pred_unevaluated"] == {"3": 2}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = average_precision(preds, [(gt, np.ones(2, int))], classes=[1], protocol="exact")  # explicit: no warning
    assert r.n_pred_unevaluated == {3: 2}
    r = average_precision(preds, [(gt, np.ones(2, int))], classes=[1, 3], protocol="exact")
    assert r.n_pred_unevaluated == {} and math.isnan(r.get(3, "bev", 0.7))


def test_records_and_dicts_are_accepted():
    gt = cars(3)
    a = quiet(average_precision, [APPredictions(gt, np.array([0.9, 0.8, 0.7]), np.ones(3, int))],
              [APGroundTruth(gt, np.ones(3, int))])
    b = quiet(average_precision, [{"boxes": gt, "scores": [0.9, 0.8, 0.7], "labels": [1, 1, 1]}],
              [{"boxes": gt, "labels": [1, 1, 1]}])
    assert a.ap == b.ap


@pytest.mark.parametrize("kwargs, match", [
    (dict(protocol="official"), "protocol"),
    (dict(recall_positions=20), "recall_positions"),
    (dict(difficulty="medium"), "difficulty"),
    (dict(neighbours=[4]), "neighbours"),
    (dict(neighbours={1: (1,)}), r"neighbours\[1\]"),
    (dict(neighbours={1: (0,)}), r"neighbours\[1\]"),
    (dict(difficulty="moderate"), r"ground_truths\[0\].bbox_height"),
])
def test_validation(kwargs, match):
    gt = cars(1)
    with pytest.raises((ValueError, TypeError), match=match):
        average_precision([(gt, [0.5], [1])], [(gt, [1])], **kwargs)


def test_difficulty_needs_detection_heights():
    with pytest.raises(ValueError, match=r"predictions\[0\].bbox_height"):
        average_precision([(cars(1), [0.5], [1])], [_kitti_gt(1, 50.0)], difficulty="easy")
    with pytest.raises(ValueError, match=r"ground_truths\[0\].occluded"):
        average_precision([(cars(1), [0.5], [1], [50.0])], [APGroundTruth(cars(1), [1], bbox_height=[50.0])],
                          difficulty="easy")


# --------------------------------------------------------------------------------------------
# Seeded random cases against the plain reference


def random_frames(seed, n_frames=5, max_gt=7, difficulty=True):
    """Cars (1), pedestrians (2), vans (4), persons sitting (5) and a catch-all class 7 with missed,
    found, duplicated and mislabelled detections, false positives, tied scores, empty frames."""
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for _ in range(n_frames):
        g = int(rng.integers(0, max_gt + 1))
        xy = np.stack([rng.permutation(9)[:g] * 6.0, rng.uniform(-1, 1, g)], 1) if g else np.zeros((0, 2))
        size = CAR * rng.uniform(0.85, 1.15, (g, 3))
        gb = np.c_[xy, rng.uniform(-0.2, 0.2, g), size, rng.uniform(-np.pi, np.pi, g)].reshape(-1, 7)
        gl = rng.choice([1, 1, 1, 2, 2, 4, 5, 7], g)
        boxes, labels = [], []
        for j in range(g):
            for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):
                b = gb[j].copy()
                b[:3] += rng.normal(0, 0.35, 3)
                b[3:6] *= rng.uniform(0.85, 1.15, 3)
                b[6] += rng.normal(0, 0.15)
                boxes.append(b)
                lab = gl[j] if gl[j] in (1, 2) else int(rng.choice([1, 2]))
                labels.append(lab if rng.random() < 0.9 else 3 - lab)
        for _ in range(int(rng.integers(0, 3))):
            boxes.append(np.r_[rng.uniform(-5, 55), rng.uniform(-8, 8), 0.0, CAR, rng.uniform(-3, 3)])
            labels.append(int(rng.integers(1, 3)))
        n = len(boxes)
        scores = rng.random(n)
        tie = rng.random(n) < 0.3
        scores[tie] = np.round(scores[tie], 1)
        high = (lambda k: rng.uniform(15, 60, k)) if difficulty else (lambda k: np.full(k, 100.0))
        preds.append(APPredictions(np.array(boxes).reshape(-1, 7), scores, np.array(labels, np.int64), high(n)))
        gts.append(APGroundTruth(gb, gl, rng.random(g) < 0.1, high(g),
                                 rng.integers(0, 4, g) if difficulty else np.zeros(g, int),
                                 rng.uniform(0, 0.6, g) if difficulty else np.zeros(g)))
    return preds, gts


CASES = [(seed, d, p, r) for seed in range(8) for d, p, r in (("all", "kitti", 40), ("moderate", "kitti", 11),
                                                               ("easy", "kitti", 40), ("hard", "exact", 40))]


@pytest.mark.parametrize("seed, difficulty, protocol, r", CASES)
def test_matches_naive_reference_on_random_frames(seed, difficulty, protocol, r):
    preds, gts = random_frames(seed, difficulty=difficulty != "all")
    kw = dict(classes=[1, 2], difficulty=difficulty, protocol=protocol, recall_positions=r,
              neighbours={1: (4,), 2: (5,)})
    assert_same_ap(quiet(average_precision, preds, gts, **kw), quiet(average_precision_naive, preds, gts, **kw))


def test_many_gt_random_case_matches_naive_and_is_non_trivial():
    preds, gts = random_frames(99, n_frames=100, difficulty=False)  # ~110 counted cars: the sampling binds
    kw = dict(classes=[1], neighbours={1: (4,)}, kinds="bev")
    fast, slow = average_precision(preds, gts, **kw), average_precision_naive(preds, gts, **kw)
    assert_same_ap(fast, slow)
    assert fast.n_gt[1] > 80 and all(0 < v < 100 for v in fast.ap.values())
    exact = average_precision(preds, gts, protocol="exact", **kw)
    assert all(abs(fast.ap[k] - exact.ap[k]) < 2 for k in fast.ap)  # close, yet not the same definition
    assert any(fast.ap[k] != exact.ap[k] for k in fast.ap)


def test_random_cases_are_non_trivial():
    values = [v for s in range(8) for v in quiet(average_precision, *random_frames(s, difficulty=False),
                                                   classes=[1, 2]).ap.values() if not math.isnan(v)]
    assert sum(0 < v < 100 for v in values) > len(values) // 2


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_bounds_and_frame_permutation(seed):
    preds, gts = random_frames(seed)
    r = quiet(average_precision, preds, gts, difficulty="moderate", classes=[1, 2])
    assert all(0.0 <= v <= 100.0 for v in r.ap.values() if not math.isnan(v))
    perm = np.random.default_rng(seed).permutation(len(preds))
    again = quiet(average_precision, [preds[i] for i in perm], [gts[i] for i in perm], difficulty="moderate",
                  classes=[1, 2])
    assert r.ap.keys() == again.ap.keys()
    assert all((math.isnan(v) and math.isnan(again.ap[k])) or v == again.ap[k] for k, v in r.ap.items())


def test_inputs_not_modified():
    preds, gts = random_frames(3)
    copies = [[np.array(a, copy=True) for a in x if a is not None] for x in preds + gts]
    quiet(average_precision, preds, gts, difficulty="hard")
    for x, c in zip(preds + gts, copies):
        for a, b in zip([a for a in x if a is not None], c):
            np.testing.assert_array_equal(a, b)
