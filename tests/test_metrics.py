"""Repair-quality metrics and the reliability table (simfuse.metrics)."""

from __future__ import annotations

import doctest
import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import simfuse.metrics._ap
import simfuse.metrics._consistency
import simfuse.metrics._recall
import simfuse.metrics._reliability
import simfuse.metrics
from simfuse.boxes import points_from_box_frame, points_in_boxes_mask
from simfuse.metrics import (RepairAccumulator, RepairReport, box_point_consistency, box_point_consistency_naive,
                             match_to_gt, plot_reliability, reliability_table, repair_report, yaw_error)
from simfuse.synthetic import emulate_teacher, generate_scene

CAR = [4.0, 2.0, 1.5]


def car(x, y=0.0, yaw=0.0, z=0.0):
    return np.r_[x, y, z, CAR, yaw]


@pytest.mark.parametrize("module", [simfuse.metrics._report, simfuse.metrics._ap, simfuse.metrics._consistency, simfuse.metrics._recall,
                                    simfuse.metrics._reliability])
def test_doctests(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


# --------------------------------------------------------------------------------------------
# match_to_gt, yaw_error


def test_match_to_gt_best_iou_and_none():
    gt = np.array([car(0), car(10)])
    boxes = np.array([car(10.5), car(0.2), car(30), car(5.0)])  # car(5) touches neither (gap 1 m)
    m = match_to_gt(boxes, gt)
    assert m.gt_index.tolist() == [1, 0, -1, -1]
    np.testing.assert_allclose(m.iou, [3.5 / 4.5, 3.8 / 4.2, 0.0, 0.0], atol=1e-12)
    assert m.gt_index.dtype == np.int64 and m.iou.dtype == np.float64
    # a z offset lowers 3D but not BEV IoU
    zb = np.array([car(0, z=0.75)])
    assert match_to_gt(zb, gt, iou="bev").iou[0] == pytest.approx(1.0)
    assert match_to_gt(zb, gt).iou[0] == pytest.approx(0.75 / 2.25)


def test_match_to_gt_labels_and_empty():
    gt = np.array([car(0), car(0.5)])
    m = match_to_gt(np.array([car(0)]), gt, labels=[2], gt_labels=[1, 2])
    assert m.gt_index.tolist() == [1]
    assert match_to_gt(np.array([car(0)]), gt, labels=[3], gt_labels=[1, 2]).gt_index.tolist() == [-1]
    e = match_to_gt(np.zeros((0, 7)), gt)
    assert e.gt_index.shape == (0,) and e.iou.shape == (0,)
    assert match_to_gt(np.array([car(0)]), np.zeros((0, 7))).gt_index.tolist() == [-1]


def test_match_to_gt_validation():
    gt = np.array([car(0)])
    with pytest.raises(ValueError, match="boxes"):
        match_to_gt(np.zeros((1, 6)), gt)
    with pytest.raises(ValueError, match="iou"):
        match_to_gt(gt, gt, iou="2d")
    with pytest.raises(ValueError, match="gt_labels"):
        match_to_gt(gt, gt, labels=[1])
    with pytest.raises(ValueError, match="gt_labels"):
        match_to_gt(gt, gt, labels=[1], gt_labels=[1, 2])


def test_yaw_error_hand_cases():
    base = np.array([car(0, yaw=0.0)] * 5)
    other = base.copy()
    other[:, 6] = [0.1, -0.1, np.pi, 2 * np.pi + 0.2, np.pi - 0.05]
    np.testing.assert_allclose(yaw_error(base, other), [0.1, 0.1, np.pi, 0.2, np.pi - 0.05], atol=1e-12)
    np.testing.assert_allclose(yaw_error(base, other, flip_invariant=True), [0.1, 0.1, 0.0, 0.2, 0.05], atol=1e-12)
    with pytest.raises(ValueError, match="gt_boxes"):
        yaw_error(base, other[:3])
    with pytest.raises(TypeError, match="flip_invariant"):
        yaw_error(base, other, flip_invariant=1)


@settings(max_examples=60, deadline=None)
@given(a=st.floats(-20, 20), b=st.floats(-20, 20), k=st.integers(-3, 3))
def test_yaw_error_properties(a, b, k):
    x, y = np.array([car(0, yaw=a)]), np.array([car(0, yaw=b)])
    e = float(yaw_error(x, y)[0])
    f = float(yaw_error(x, y, flip_invariant=True)[0])
    assert 0.0 <= e <= np.pi and 0.0 <= f <= np.pi / 2 + 1e-12 and f <= e + 1e-12
    assert e == pytest.approx(float(yaw_error(y, x)[0]), abs=1e-9)
    z = y.copy()
    z[0, 6] += 2 * np.pi * k
    assert float(yaw_error(x, z)[0]) == pytest.approx(e, abs=1e-9)
    z[0, 6] += np.pi
    assert float(yaw_error(x, z, flip_invariant=True)[0]) == pytest.approx(f, abs=1e-9)
    assert float(yaw_error(x, z)[0]) == pytest.approx(np.pi - e, abs=1e-9)


# --------------------------------------------------------------------------------------------
# Box-point consistency


def face_grid(box, axis, side, cell=0.2, frac=1.0, offset=0.0):
    """Points at the cell centres of one face of ``box`` (the first ``frac`` of cells along u)."""
    half = np.asarray(box[3:6]) / 2
    u, v = (axis + 1) % 3, (axis + 2) % 3
    nu, nv = int(math.ceil(2 * half[u] / cell - 1e-9)), int(math.ceil(2 * half[v] / cell - 1e-9))
    cu = -half[u] + (np.arange(nu) + 0.5) * 2 * half[u] / nu
    cv = -half[v] + (np.arange(nv) + 0.5) * 2 * half[v] / nv
    cu = cu[: max(1, int(round(frac * nu)))]
    local = np.zeros((cu.size * cv.size, 3))
    local[:, u] = np.repeat(cu, cv.size)
    local[:, v] = np.tile(cv, cu.size)
    local[:, axis] = side * (half[axis] + offset)
    return points_from_box_frame(local, box).astype(np.float32)


BOX = np.array([12.0, 5.0, -0.9, 4.4, 1.8, 1.5, 0.7])


def visible_faces(box, origin):
    from simfuse.boxes import points_to_box_frame
    o = points_to_box_frame(np.asarray(origin, float)[None], box)[0]
    return [(a, s) for a in range(3) for s in (1, -1) if s * o[a] > box[3 + a] / 2]


@pytest.mark.parametrize("fn", [box_point_consistency, box_point_consistency_naive])
def test_consistency_hand_cases(fn):
    origin = np.array([0.0, 0.0, 1.0])
    faces = visible_faces(BOX, origin)
    assert len(faces) == 3  # a side, the back and the top (sensor above the box)
    dense = np.vstack([face_grid(BOX, a, s) for a, s in faces])
    b = BOX[None]
    assert fn(dense, b, origin=origin)[0] == pytest.approx(1.0, abs=1e-12)
    # slightly off the face planes (inside the band) still counts; outside it does not
    near = np.vstack([face_grid(BOX, a, s, offset=-0.15) for a, s in faces])
    assert fn(near, b, origin=origin)[0] == pytest.approx(1.0, abs=1e-12)
    far = np.vstack([face_grid(BOX, a, s, offset=0.3) for a, s in faces])
    assert fn(far, b, origin=origin)[0] == 0.0
    # the occluded faces only (a narrow band: points near an edge of an occluded face lie within a
    # wider band of the adjacent visible face, and do count for it)
    hidden = np.vstack([face_grid(BOX, a, -s) for a, s in faces])
    assert fn(hidden, b, origin=origin, band=0.05)[0] == 0.0
    assert fn(hidden, b, origin=origin)[0] > 0.0
    # nothing
    assert fn(np.zeros((0, 3), np.float32), b, origin=origin)[0] == 0.0
    # one corner cell of each visible face: small
    corner = dense[[0]]
    assert 0.0 < fn(corner, b, origin=origin)[0] < 0.02
    # part of one face, by area: k of its nu columns of cells
    areas = {ax: BOX[3 + (ax + 1) % 3] * BOX[3 + (ax + 2) % 3] for ax, _ in faces}
    for a, s in faces:
        nu = int(math.ceil(BOX[3 + (a + 1) % 3] / 0.2 - 1e-9))
        part = face_grid(BOX, a, s, frac=0.5)
        k = max(1, int(round(0.5 * nu)))
        want = k / nu * areas[a] / sum(areas.values())
        assert fn(part, b, origin=origin, band=0.05)[0] == pytest.approx(want, abs=1e-12)
    # interior points (a filled box) do not cover its surface
    rng = np.random.default_rng(0)
    inner = points_from_box_frame(rng.uniform(-0.3, 0.3, (2000, 3)) * BOX[3:6], BOX).astype(np.float32)
    assert fn(inner, b, origin=origin)[0] == 0.0
    # sensor inside the box: nothing to see
    assert fn(dense, b, origin=BOX[:3])[0] == 0.0


def test_consistency_band_and_cell():
    origin = np.zeros(3)
    faces = visible_faces(BOX, origin)
    near = np.vstack([face_grid(BOX, a, s, offset=0.25) for a, s in faces])
    assert box_point_consistency(near, BOX[None], origin=origin)[0] == 0.0
    assert box_point_consistency(near, BOX[None], origin=origin, band=0.3)[0] == pytest.approx(1.0)
    coarse = np.vstack([face_grid(BOX, a, s, cell=1.0) for a, s in faces])
    assert box_point_consistency(coarse, BOX[None], origin=origin, cell=1.0)[0] == pytest.approx(1.0)
    assert box_point_consistency(coarse, BOX[None], origin=origin, cell=0.2)[0] < 0.2


def random_consistency_case(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 6))
    boxes = np.c_[rng.uniform(-20, 20, (m, 2)), rng.uniform(-2, 2, m), rng.uniform(0.5, 5, (m, 3)),
                  rng.uniform(-np.pi, np.pi, m)]
    pts = [rng.uniform(-25, 25, (200, 3))]
    for b in boxes:  # points on and near the faces, some beyond the band
        local = rng.uniform(-0.5, 0.5, (300, 3)) * b[3:6]
        ax = rng.integers(0, 3, 300)
        local[np.arange(300), ax] = np.sign(rng.uniform(-1, 1, 300)) * (b[3 + ax] / 2 + rng.normal(0, 0.15, 300))
        pts.append(points_from_box_frame(local, b))
    origin = rng.uniform(-3, 3, 3)
    cell = float(rng.choice([0.1, 0.2, 0.35, 1.0]))
    band = float(rng.choice([0.05, 0.1, 0.2, 0.3]))
    return np.vstack(pts).astype(np.float32), boxes, origin, cell, band


@pytest.mark.parametrize("seed", range(15))
def test_consistency_matches_naive(seed):
    pts, boxes, origin, cell, band = random_consistency_case(seed)
    fast = box_point_consistency(pts, boxes, origin=origin, cell=cell, band=band)
    naive = box_point_consistency_naive(pts, boxes, origin=origin, cell=cell, band=band)
    np.testing.assert_allclose(fast, naive, rtol=0, atol=1e-12)
    assert fast.shape == (boxes.shape[0],) and fast.dtype == np.float64


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_consistency_in_unit_interval_and_inputs_untouched(seed):
    pts, boxes, origin, cell, band = random_consistency_case(seed)
    p0, b0 = pts.copy(), boxes.copy()
    c = box_point_consistency(pts, boxes, origin=origin, cell=cell, band=band)
    assert np.all((c >= 0) & (c <= 1))
    np.testing.assert_array_equal(pts, p0)
    np.testing.assert_array_equal(boxes, b0)
    # more points never lower the score
    more = np.vstack([pts, np.random.default_rng(seed).uniform(-25, 25, (300, 3)).astype(np.float32)])
    assert np.all(box_point_consistency(more, boxes, origin=origin, cell=cell, band=band) >= c)


def test_consistency_gt_beats_displaced_boxes_on_synthetic_scans():
    scene = generate_scene("vehicle", 3)
    dense = scene.num_points >= 100
    gt = scene.boxes[dense]
    c_gt = box_point_consistency(scene.points, gt, origin=scene.origin)
    moved = gt.copy()
    moved[:, :2] += 0.8  # same points, box displaced by 1.1 m
    c_moved = box_point_consistency(scene.points, moved, origin=scene.origin)
    assert dense.sum() >= 5 and np.all(c_gt > 0.05) and np.all(c_moved < c_gt)


def test_consistency_validation_and_torch():
    with pytest.raises(ValueError, match="origin"):
        box_point_consistency(np.zeros((1, 3)), BOX[None], origin=(0, 0))
    with pytest.raises(ValueError, match="cell"):
        box_point_consistency(np.zeros((1, 3)), BOX[None], cell=0.0)
    with pytest.raises(ValueError, match="band"):
        box_point_consistency(np.zeros((1, 3)), BOX[None], band=-1.0)
    with pytest.raises(ValueError, match="points"):
        box_point_consistency(np.zeros((1, 2)), BOX[None])
    torch = pytest.importorskip("torch")
    out = box_point_consistency(torch.zeros((1, 3)), torch.tensor(BOX[None]))
    assert isinstance(out, torch.Tensor) and out.shape == (1,)


# --------------------------------------------------------------------------------------------
# Repair report


def simple_frame():
    gt = np.array([car(10), car(20), car(30, yaw=0.3)])
    pseudo = np.array([car(10.5), car(20.3, yaw=np.pi), car(30.2, yaw=0.2), car(50)])  # the last is an FP
    simulated = np.array([True, True, False, False])
    repaired = pseudo.copy()
    repaired[0] = gt[0]
    repaired[1] = car(20.1, yaw=0.1)
    rng = np.random.default_rng(0)
    raw = np.vstack([points_from_box_frame(rng.uniform(-0.3, 0.3, (30, 3)) * CAR, b) for b in gt]).astype(np.float32)
    inserted = np.vstack([points_from_box_frame(rng.uniform(-0.49, 0.49, (80, 3)) * CAR, b) for b in repaired[:2]])
    after = np.vstack([raw[60:], inserted.astype(np.float32)])  # points of the first two GT boxes replaced
    return gt, pseudo, repaired, simulated, raw, after


def test_repair_report_hand_frame():
    gt, pseudo, repaired, simulated, raw, after = simple_frame()
    r = repair_report(gt, pseudo, repaired, simulated, raw, after)
    assert isinstance(r, RepairReport)
    assert (r.n_frames, r.n_gt, r.n_pseudo, r.n_simulated, r.match_rate) == (1, 3, 4, 2, 0.5)
    assert (r.all.n, r.all.n_with_gt, r.simulated.n, r.simulated.n_with_gt, r.kept.n, r.kept.n_with_gt) == \
        (4, 3, 2, 2, 2, 1)
    ious_before = [3.5 / 4.5, 3.7 / 4.3]
    assert r.simulated.iou_3d_before.mean == pytest.approx(np.mean(ious_before))
    assert r.simulated.iou_bev_after.median > r.simulated.iou_bev_before.median
    assert r.simulated.iou_3d_after.n == 2 and r.simulated.iou_3d_after.mean > 0.9
    assert r.simulated.yaw_error_before.mean == pytest.approx(np.pi / 2)  # errors 0 and pi
    assert r.simulated.yaw_axis_error_before.mean == pytest.approx(0.0, abs=1e-12)
    assert r.simulated.yaw_error_after.mean == pytest.approx(0.05)
    assert r.kept.yaw_error_before.mean == pytest.approx(0.1) == r.kept.yaw_error_after.mean
    n_before = points_in_boxes_mask(raw, pseudo).sum(1)
    n_after = points_in_boxes_mask(after, repaired).sum(1)
    assert n_before.tolist() == [30, 30, 30, 0] and n_after.tolist() == [80, 80, 30, 0]
    assert r.simulated.points_before.mean == 30 and r.simulated.points_after.mean == 80
    assert r.kept.points_before.median == 15 and r.kept.points_after.median == 15  # 30 and 0 points
    assert r.simulated.consistency_after.mean > r.simulated.consistency_before.mean
    assert 0 <= r.all.consistency_before.mean <= 1 and r.simulated.consistency_after.n == 2
    d = json.loads(json.dumps(r.as_dict()))
    assert d["match_rate"] == 0.5 and d["simulated"]["iou_3d_after"]["n"] == 2


def test_repair_report_lists_equal_accumulator_and_identity_repair():
    scenes = [generate_scene("quadruped", s) for s in (4, 5)]
    pseudo = [emulate_teacher(s, 1) for s in scenes]
    sims = [np.arange(p.boxes.shape[0]) % 2 == 0 for p in pseudo]
    acc = RepairAccumulator()
    for s, p, m in zip(scenes, pseudo, sims):
        acc.add(s.boxes, p.boxes, p.boxes, m, s.points, s.points, origin=s.origin)
    r = acc.report()
    lists = repair_report([s.boxes for s in scenes], [p.boxes for p in pseudo], [p.boxes for p in pseudo], sims,
                          [s.points for s in scenes], [s.points for s in scenes])
    assert r == lists
    assert r.n_frames == 2 and r.n_pseudo == sum(p.boxes.shape[0] for p in pseudo)
    for g in (r.all, r.simulated, r.kept):  # nothing changed: before == after
        assert g.iou_3d_before == g.iou_3d_after and g.points_before == g.points_after
        assert g.consistency_before == g.consistency_after and g.yaw_error_before == g.yaw_error_after
    assert r.all.n_with_gt == int(sum((p.gt_index >= 0).sum() for p in pseudo))
    per = acc.per_object()
    assert per["simulated"].shape == (r.n_pseudo,) and per["iou_3d_before"].shape == (r.all.n_with_gt,)


def test_repair_report_empty_and_inputs_untouched():
    r = RepairAccumulator().report()
    assert r.n_pseudo == 0 and math.isnan(r.match_rate) and r.all.iou_3d_before.n == 0
    json.dumps(r.as_dict())
    gt, pseudo, repaired, simulated, raw, after = simple_frame()
    copies = [a.copy() for a in (gt, pseudo, repaired, simulated, raw, after)]
    repair_report(gt, pseudo, repaired, simulated, raw, after)
    for a, b in zip((gt, pseudo, repaired, simulated, raw, after), copies):
        np.testing.assert_array_equal(a, b)


def test_repair_report_validation():
    gt, pseudo, repaired, simulated, raw, after = simple_frame()
    with pytest.raises(ValueError, match="repaired_boxes"):
        repair_report(gt, pseudo, repaired[:2], simulated, raw, after)
    with pytest.raises(ValueError, match="simulated"):
        repair_report(gt, pseudo, repaired, simulated[:2], raw, after)
    with pytest.raises(ValueError, match="simulated"):
        repair_report(gt, pseudo, repaired, np.array([0, 1, 2, 0]), raw, after)
    with pytest.raises(ValueError, match="points_after"):
        repair_report(gt, pseudo, repaired, simulated, raw, after[:, :2])
    with pytest.raises(ValueError, match="pseudo_boxes"):
        repair_report([gt], pseudo, [repaired], [simulated], [raw], [after])


# --------------------------------------------------------------------------------------------
# Reliability table


def test_reliability_table_hand_counts():
    ious = [0.9, 0.4, 0.55, 0.5, 0.1, 0.7]
    scores = [1.0, 0.95, 0.3, 0.29, 0.0, 0.5]
    npts = [200, 15, 16, 30, 0, 31]
    t = reliability_table(ious, scores, npts)
    assert t.counts.shape == (5, 5) and t.counts.sum() == 6 and t.n_excluded == 0
    assert t.point_labels == ("0-15", "16-30", "31-63", "64-127", ">=128")
    assert t.score_labels[0] == "0-0.3" and t.score_labels[-1] == "0.9-1"
    assert t.counts[4, 4] == 1 and t.hits[4, 4] == 1  # score 1.0 in the closed last bin
    assert t.counts[4, 0] == 1 and t.hits[4, 0] == 0
    assert t.counts[1, 1] == 1 and t.hits[1, 1] == 1  # 0.3 -> [0.3, 0.5); 16 -> 16-30
    assert t.counts[0, 1] == 1 and t.hits[0, 1] == 1  # IoU exactly 0.5 counts
    assert t.counts[0, 0] == 1 and t.hits[0, 0] == 0
    assert t.counts[2, 2] == 1 and t.hits[2, 2] == 1
    assert np.isnan(t.q[3, 3]) and t.q_all == pytest.approx(4 / 6)
    np.testing.assert_array_equal(t.counts_by_points, [2, 2, 1, 0, 1])
    np.testing.assert_allclose(t.q_by_score, [0.5, 1.0, 1.0, np.nan, 0.5])
    d = json.loads(json.dumps(t.as_dict()))
    assert d["q"][3][3] is None and d["point_bins"][-1] is None and d["counts"][4][4] == 1


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), thr=st.floats(0.05, 0.95))
def test_reliability_table_marginals(seed, thr):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 80))
    ious, scores, pts = rng.random(n), rng.random(n), rng.integers(0, 300, n)
    t = reliability_table(ious, scores, pts, iou_threshold=thr)
    assert t.counts.sum() == n and t.hits.sum() == int((ious >= thr).sum())
    np.testing.assert_array_equal(t.counts_by_score, t.counts.sum(1))
    ok = ~np.isnan(t.q)
    assert np.all((t.q[ok] >= 0) & (t.q[ok] <= 1)) and np.all(t.counts[~ok] == 0)


def test_reliability_table_custom_bins_exclusion_and_validation():
    t = reliability_table([0.9, 0.9, 0.9], [0.1, 0.6, 0.8], [5, 50, 5], score_bins=(0.5, 1.0), point_bins=(0, 10, 20))
    assert t.counts.tolist() == [[1, 0]] and t.n_excluded == 2
    with pytest.raises(ValueError, match="score_bins"):
        reliability_table([0.5], [0.5], [3], score_bins=(0.5, 0.2))
    with pytest.raises(ValueError, match="point_bins"):
        reliability_table([0.5], [0.5], [3], point_bins=(np.inf,))
    with pytest.raises(ValueError, match="n_points"):
        reliability_table([0.5], [0.5], [3, 4])
    with pytest.raises(TypeError, match="n_points"):
        reliability_table([0.5], [0.5], [3.5])
    with pytest.raises(ValueError, match="ious"):
        reliability_table([1.5], [0.5], [3])
    with pytest.raises(ValueError, match="scores"):
        reliability_table([0.5], [-0.5], [3])


def test_plot_reliability_writes_atomically(tmp_path):
    pytest.importorskip("matplotlib")
    t = reliability_table([0.9, 0.4, 0.6], [0.95, 0.4, 0.1], [40, 3, 200])
    out = plot_reliability(t, tmp_path / "rel.png")
    assert out == tmp_path / "rel.png" and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    svg = plot_reliability(t, str(tmp_path / "sub" / "rel.svg"))
    assert b"<svg" in svg.read_bytes()[:2000]
    assert sorted(os.listdir(tmp_path)) == ["rel.png", "sub"] and os.listdir(tmp_path / "sub") == ["rel.svg"]
    with pytest.raises(ValueError, match="path"):
        plot_reliability(t, tmp_path / "rel.txt")
    with pytest.raises(TypeError, match="table"):
        plot_reliability({}, tmp_path / "x.png")
