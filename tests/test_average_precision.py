"""AP with ``protocol="exact"`` (exact R40 interpolation) and recall by GT point support
(simfuse.metrics, protocols in simfuse.metrics._ap). The official KITTI protocol, the default, is
tested in tests/test_average_precision_kitti.py."""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.metrics import APResult, match_to_gt, recall_by_support
from simfuse.metrics import average_precision as _average_precision
from simfuse.metrics import average_precision_naive as _average_precision_naive
from simfuse.synthetic import emulate_teacher, generate_scene

from .helpers import assert_same_ap

# Every case in this file is about the exact protocol (the default is "kitti", whose hand cases
# and reference comparisons live in test_average_precision_kitti.py).
average_precision = functools.partial(_average_precision, protocol="exact")
average_precision_naive = functools.partial(_average_precision_naive, protocol="exact")

CAR = np.array([4.0, 2.0, 1.5])


def car(x, y=0.0, yaw=0.0, z=0.0):
    return np.r_[x, y, z, CAR, yaw]


def frame_gt(*xs, labels=None, ignore=None):
    boxes = np.array([car(x) for x in xs]).reshape(-1, 7)
    lab = np.ones(len(xs), np.int64) if labels is None else np.asarray(labels)
    return (boxes, lab) if ignore is None else (boxes, lab, np.asarray(ignore, bool))


def frame_pred(boxes, scores, labels=None):
    boxes = np.asarray(boxes, float).reshape(-1, 7)
    lab = np.ones(len(boxes), np.int64) if labels is None else np.asarray(labels)
    return boxes, np.asarray(scores, float), lab


def ap_values(result: APResult):
    return {k: v for k, v in result.ap.items()}


# --------------------------------------------------------------------------------------------
# Hand cases with known answers


def test_perfect_predictions_give_100_everywhere():
    gts = [frame_gt(0, 10, 20), frame_gt(5), frame_gt()]
    preds = [frame_pred(g[0], np.linspace(0.9, 0.5, len(g[0]))) for g in gts]
    r = average_precision(preds, gts)
    assert set(r.ap) == {(1, k, t) for k in ("bev", "3d") for t in (0.7, 0.5)}
    assert all(v == 100.0 for v in r.ap.values())
    assert r.n_gt == {1: 4} and r.n_pred == {1: 4}


def test_one_of_two_found_is_exactly_50():
    # recall reaches 1/2 with precision 1: positions 1/40..20/40 have precision 1, the rest 0
    gt = frame_gt(0, 10)
    r = average_precision([frame_pred(gt[0][:1], [0.8])], [gt])
    assert all(v == 50.0 for v in r.ap.values())


def test_one_of_three_found_is_the_exact_r40_value():
    # recall 1/3: positions k/40 <= 1/3 are k = 1..13 -> 13/40
    gt = frame_gt(0, 10, 20)
    r = average_precision([frame_pred(gt[0][:1], [0.8])], [gt])
    assert r.get(1, "3d", 0.7) == pytest.approx(100 * 13 / 40, abs=1e-12)


def test_score_ordering_matters():
    gt = frame_gt(0, 10)
    tp1, tp2, fp = car(0), car(10), car(50)
    # FP ranked between the two TPs: (r=1/2, p=1), (1/2, 1/2), (1, 2/3) -> 20*1 + 20*2/3
    mid = average_precision([frame_pred([tp1, fp, tp2], [0.9, 0.8, 0.7])], [gt])
    low = average_precision([frame_pred([tp1, fp, tp2], [0.9, 0.6, 0.7])], [gt])
    high = average_precision([frame_pred([tp1, fp, tp2], [0.5, 0.95, 0.7])], [gt])  # p = 1/2 at r = 1/2, 2/3 at 1
    assert mid.get(1, "bev", 0.7) == pytest.approx(100 * (20 + 20 * 2 / 3) / 40, abs=1e-12)
    assert low.get(1, "bev", 0.7) == 100.0
    assert high.get(1, "bev", 0.7) == pytest.approx(100 * 2 / 3, abs=1e-12)


def test_duplicate_detection_is_a_false_positive():
    gt = frame_gt(0, 10)
    clean = average_precision([frame_pred([car(0), car(10)], [0.9, 0.7])], [gt])
    dup = average_precision([frame_pred([car(0), car(0.1), car(10)], [0.9, 0.8, 0.7])], [gt])
    assert clean.get(1, "3d", 0.5) == 100.0
    # the duplicate (IoU 0.95 with the taken GT) counts as FP: (1/2, 1), (1/2, 1/2), (1, 2/3)
    assert dup.get(1, "3d", 0.5) == pytest.approx(100 * (20 + 20 * 2 / 3) / 40, abs=1e-12)


def test_iou_threshold_and_kind():
    gt = frame_gt(0)
    shifted = car(0.0, z=0.4)  # BEV IoU 1; 3D: z-overlap 1.1 of 1.5 -> IoU 1.1 / 1.9 = 0.579
    r = average_precision([frame_pred([shifted], [0.9])], [gt])
    assert r.get(1, "bev", 0.7) == 100.0 and r.get(1, "bev", 0.5) == 100.0
    assert r.get(1, "3d", 0.7) == 0.0 and r.get(1, "3d", 0.5) == 100.0


def test_classes_are_evaluated_separately():
    gt = frame_gt(0, 10, labels=[1, 2])
    pred = frame_pred([car(0), car(10)], [0.9, 0.9], labels=[2, 2])  # first has the wrong class
    r = average_precision([pred], [gt])
    assert r.classes == (1, 2)
    assert r.get(1, "3d", 0.7) == 0.0
    # class 2: an FP at score 0.9 tied with the TP -> one point (r=1, p=1/2)
    assert r.get(2, "3d", 0.7) == 50.0
    only2 = average_precision([pred], [gt], classes=[2], kinds="bev", iou_thresholds=[0.5])
    assert set(only2.ap) == {(2, "bev", 0.5)}


def test_ignored_gt_neither_fn_nor_fp():
    gt = frame_gt(0, 10, ignore=[False, True])
    pred = frame_pred([car(10), car(0)], [0.9, 0.5])  # the top-scored detection is on the ignored GT
    r = average_precision([pred], [gt])
    assert r.n_gt == {1: 1}
    assert r.get(1, "3d", 0.7) == 100.0  # counted as FP it would be 50
    # without the detection of the real GT: no TP, and nothing counted -> 0
    assert average_precision([frame_pred([car(10)], [0.9])], [gt]).get(1, "3d", 0.7) == 0.0
    # only ignored GT: AP undefined
    r = average_precision([frame_pred([car(10)], [0.9])], [frame_gt(10, ignore=[True])])
    assert math.isnan(r.get(1, "bev", 0.5))


def test_matching_prefers_gt_that_is_not_ignored():
    # one detection between an ignored GT (IoU higher) and a real one (IoU above threshold)
    gt = (np.array([car(0), car(1.0)]), np.array([1, 1]), np.array([True, False]))
    det = car(0.4)
    ious = match_to_gt(det[None], gt[0], iou="bev").iou
    assert ious[0] > 0.7
    r = average_precision([frame_pred([det], [0.9])], [gt], iou_thresholds=[0.5])
    assert r.get(1, "bev", 0.5) == 100.0


def test_empty_inputs():
    gt = frame_gt(0)
    assert average_precision([frame_pred(np.zeros((0, 7)), [])], [gt]).get(1, "3d", 0.7) == 0.0
    r = average_precision([frame_pred([car(0)], [0.5])], [frame_gt()], classes=[1])
    assert math.isnan(r.get(1, "3d", 0.7)) and r.as_dict()["classes"]["1"]["3d@0.7"] is None
    assert average_precision([], []).ap == {}


def test_accepts_scene_and_pseudolabels_objects():
    scene = generate_scene("vehicle", 5)
    pseudo = emulate_teacher(scene, 5)
    r = average_precision([pseudo], [scene])
    ref = average_precision([(pseudo.boxes, pseudo.scores, pseudo.labels)], [(scene.boxes, scene.labels)])
    assert r.ap == ref.ap
    assert 0.0 < r.get(1, "bev", 0.5) < 100.0


def test_as_dict_and_table():
    gt = frame_gt(0, 10)
    r = average_precision([frame_pred(gt[0][:1], [0.8])], [gt])
    d = json.loads(json.dumps(r.as_dict()))
    assert d["recall_positions"] == 40 and d["classes"]["1"]["bev@0.7"] == 50.0 and d["classes"]["1"]["n_gt"] == 2
    t = r.table(names={1: "Car"})
    assert "Car" in t and "AP_BEV@0.7" in t and "AP_3D@0.5" in t and "50.00" in t


def test_recall_positions_parameter():
    gt = frame_gt(0, 10, 20)
    r11 = average_precision([frame_pred(gt[0][:1], [0.8])], [gt], recall_positions=11)
    assert r11.get(1, "3d", 0.7) == pytest.approx(100 * 3 / 11, abs=1e-12)  # k/11 <= 1/3 for k = 1..3


def test_inputs_not_modified():
    gt = frame_gt(0, 10)
    pred = frame_pred([car(0.3), car(10)], [0.9, 0.7])
    copies = [a.copy() for a in gt + pred]
    average_precision([pred], [gt])
    for a, b in zip(gt + pred, copies):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("call, match", [
    (lambda: average_precision(np.zeros(3), []), "predictions"),
    (lambda: average_precision([frame_pred([car(0)], [0.5])], []), "ground_truths"),
    (lambda: average_precision([(np.zeros((1, 7)),)], [frame_gt(0)]), r"predictions\[0\]"),
    (lambda: average_precision([frame_pred([car(0)], [1.5])], [frame_gt(0)]), r"predictions\[0\].scores"),
    (lambda: average_precision([frame_pred([car(0)], [0.5, 0.4])], [frame_gt(0)]), r"predictions\[0\].scores"),
    (lambda: average_precision([frame_pred([car(0)], [0.5], [0])], [frame_gt(0)]), r"predictions\[0\].labels"),
    (lambda: average_precision([frame_pred([car(0)], [0.5])], [(np.zeros((1, 6)), [1])]),
     r"ground_truths\[0\].boxes"),
    (lambda: average_precision([frame_pred([car(0)], [0.5])], [(np.array([car(0)]), [1], [2])]), "ignore"),
    (lambda: average_precision([], [], kinds=("bev", "2d")), "kinds"),
    (lambda: average_precision([], [], iou_thresholds=(0.0,)), "iou_thresholds"),
    (lambda: average_precision([], [], iou_thresholds=0.7), "iou_thresholds"),
    (lambda: average_precision([], [], recall_positions=0), "recall_positions"),
])
def test_validation(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()


# --------------------------------------------------------------------------------------------
# Seeded random frames against the plain reference


def random_frames(seed, n_frames=4, max_gt=6):
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for _ in range(n_frames):
        g = int(rng.integers(0, max_gt + 1))
        xy = np.stack([rng.permutation(8)[:g] * 6.0, rng.uniform(-1.0, 1.0, g)], 1) if g else np.zeros((0, 2))
        size = CAR * rng.uniform(0.85, 1.15, (g, 3))
        gb = np.c_[xy, rng.uniform(-0.2, 0.2, g), size, rng.uniform(-np.pi, np.pi, g)].reshape(-1, 7)
        gl = rng.integers(1, 3, g)
        ign = rng.random(g) < 0.15
        boxes, labels = [], []
        for j in range(g):
            for _ in range(int(rng.choice([0, 1, 1, 1, 2]))):  # missed, found, duplicated
                b = gb[j].copy()
                b[:3] += rng.normal(0, 0.35, 3)
                b[3:6] *= rng.uniform(0.85, 1.15, 3)
                b[6] += rng.normal(0, 0.15)
                boxes.append(b)
                labels.append(gl[j] if rng.random() < 0.9 else 3 - gl[j])
        for _ in range(int(rng.integers(0, 3))):  # false positives
            boxes.append(np.r_[rng.uniform(-5, 50), rng.uniform(-8, 8), 0.0, CAR, rng.uniform(-3, 3)])
            labels.append(int(rng.integers(1, 3)))
        n = len(boxes)
        scores = rng.random(n)
        tie = rng.random(n) < 0.3
        scores[tie] = np.round(scores[tie], 1)  # tied scores within and across frames
        preds.append((np.array(boxes).reshape(-1, 7), scores, np.array(labels, np.int64)))
        gts.append((gb, gl, ign))
    return preds, gts


@pytest.mark.parametrize("seed", range(12))
def test_matches_naive_reference_on_random_frames(seed):
    preds, gts = random_frames(seed)
    assert_same_ap(average_precision(preds, gts), average_precision_naive(preds, gts))


def test_random_cases_are_non_trivial():
    values = [v for s in range(12) for v in average_precision(*random_frames(s)).ap.values() if not math.isnan(v)]
    assert sum(0 < v < 100 for v in values) > len(values) // 2


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_ap_bounds_and_frame_permutation(seed):
    preds, gts = random_frames(seed)
    r = average_precision(preds, gts)
    assert all(0.0 <= v <= 100.0 for v in r.ap.values() if not math.isnan(v))
    perm = np.random.default_rng(seed).permutation(len(preds))
    assert r.ap == average_precision([preds[i] for i in perm], [gts[i] for i in perm]).ap


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), score=st.floats(0.0, 1.0))
def test_adding_a_perfect_detection_for_an_unmatched_gt_never_lowers_ap(seed, score):
    preds, gts = random_frames(seed)
    before = average_precision(preds, gts)
    # a GT no prediction of its class overlaps at IoU >= 0.5 (BEV or 3D): unmatched at every setting
    for f, ((pb, ps, pl), (gb, gl, gi)) in enumerate(zip(preds, gts)):
        for j in range(gb.shape[0]):
            same = pl == gl[j]
            if gi[j] or not same.any():
                cand = not gi[j]
            else:
                cand = (max(match_to_gt(gb[j:j + 1], pb[same], iou=k).iou[0] for k in ("bev", "3d")) < 0.5)
            if cand:
                preds = list(preds)
                preds[f] = (np.vstack([pb, gb[j]]), np.r_[ps, score], np.r_[pl, gl[j]])
                after = average_precision(preds, gts)
                for k, v in before.ap.items():
                    if not math.isnan(v):
                        assert after.ap[k] >= v - 1e-12, (k, v, after.ap[k])
                return


# --------------------------------------------------------------------------------------------
# Recall by GT point support


def test_recall_by_support_hand_case():
    gt = (np.array([car(10), car(20), car(30), car(40)]), np.ones(4, np.int64))
    pts = np.array([5, 20, 100, 31])
    pred = frame_pred([car(10), car(30), car(20), car(40.2)], [0.9, 0.8, 0.05, 0.7])
    r = recall_by_support([pred], [gt], [pts], score_threshold=0.1)
    assert r.labels == ("0-15", "16-30", ">=31", "all")
    assert r.n_gt.tolist() == [1, 1, 2, 4]
    assert r.n_recalled.tolist() == [1, 0, 2, 3]  # the 16-30 GT's detection is under the score threshold
    np.testing.assert_allclose(r.recall, [100.0, 0.0, 100.0, 75.0])
    np.testing.assert_allclose(r.median_distance, [10.0, 20.0, 35.0, 25.0])
    r0 = recall_by_support([pred], [gt], [pts])
    assert r0.n_recalled.tolist() == [1, 1, 2, 4]
    strict = recall_by_support([pred], [gt], [pts], iou_threshold=0.97)  # car(40.2) has IoU 0.905
    assert strict.n_recalled.tolist() == [1, 1, 1, 3]
    d = json.loads(json.dumps(r.as_dict()))
    assert d["all"]["recall"] == 75.0 and "GT pts." in r.table()


def test_recall_by_support_is_class_aware_and_counts_duplicates_once():
    gt = (np.array([car(10), car(20)]), np.array([1, 2]))
    pred = frame_pred([car(10), car(10.1), car(20)], [0.9, 0.8, 0.7], labels=[1, 1, 1])
    r = recall_by_support([pred], [gt], [np.array([40, 40])], bins=((0, np.inf),))
    assert r.n_gt.tolist() == [2, 2] and r.n_recalled.tolist() == [1, 1]
    empty = recall_by_support([frame_pred(np.zeros((0, 7)), [])], [frame_gt()], [np.zeros(0, int)])
    assert empty.n_gt.tolist() == [0, 0, 0, 0] and np.isnan(empty.recall).all()


def test_recall_by_support_on_synthetic_scenes_agrees_with_support():
    scenes = [generate_scene("drone", s) for s in (1, 2)]
    pseudo = [emulate_teacher(s, 7) for s in scenes]
    r = recall_by_support(pseudo, scenes, [s.num_points for s in scenes])
    assert r.n_gt[-1] == sum(s.boxes.shape[0] for s in scenes)
    assert r.n_gt[:-1].sum() == r.n_gt[-1]  # the default bins cover every count
    ok = r.n_gt[:-1] > 0
    assert np.all((r.recall[:-1][ok] >= 0) & (r.recall[:-1][ok] <= 100))


@pytest.mark.parametrize("kwargs, match", [
    (dict(bins=((5, 1),)), "bins"),
    (dict(bins=5), "bins"),
    (dict(kind="2d"), "kind"),
    (dict(iou_threshold=0.0), "iou_threshold"),
    (dict(score_threshold=2.0), "score_threshold"),
])
def test_recall_by_support_validation(kwargs, match):
    gt = frame_gt(0)
    with pytest.raises((ValueError, TypeError), match=match):
        recall_by_support([frame_pred([car(0)], [0.5])], [gt], [np.array([3])], **kwargs)
    with pytest.raises(ValueError, match=r"gt_points\[0\]"):
        recall_by_support([frame_pred([car(0)], [0.5])], [gt], [np.array([3, 4])])
