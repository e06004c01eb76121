"""repair_scan / apply_edit (method.md §3 step 9, Eq. 6) on hand-made scans and a small memory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes, points_in_boxes_mask
from simfuse.repair import RepairConfig, apply_edit, repair_scan
from simfuse.simulation import SimulationConfig, simulate_target

from .helpers import WIDE, eq6_literal, in_box_literal
from .helpers import car_scan as _scan
from .helpers import open_memory as _memory


@pytest.fixture(scope="module")
def memory(open_memory):
    return open_memory  # conftest.py: helpers.open_memory(), built once per session


def _rows_as_set(a):
    return {tuple(r) for r in np.asarray(a, np.float32).tolist()}


def _expected_insert(scan, box, memory, entry, config, origin=np.zeros(3)):
    """The points method.md §3 inserts for one matched box, built from the public simulate_target and
    the documented column policy (first min(C_s, C_t) source columns, missing target columns 0,
    then feature_scale), never from repair_scan."""
    inst = memory.instance(int(entry))
    obj = simulate_target(box, inst, (inst.origin, origin), target_points=scan[in_box_literal(scan, box)],
                          config=config.simulation)
    out = np.zeros((obj.points.shape[0], scan.shape[1]), np.float32)
    c = min(obj.points.shape[1], scan.shape[1])
    out[:, :c] = obj.points[:, :c]
    if config.feature_scale is not None:
        out[:, 3:] *= np.float32(config.feature_scale)
    return out, obj.box


def _check_eq6(scan, boxes, out, memory, config, origin=np.zeros(3)):
    """The repaired scan, its edit and the edit's replay against an independent Eq. 6 construction:
    raw rows outside every matched pseudo box (literal in-box test) + each matched object's
    simulate_target points, objects in row order."""
    rows = np.flatnonzero(out.simulated)
    np.testing.assert_array_equal(out.edit.rows, rows)
    np.testing.assert_array_equal(out.edit.clear_boxes, boxes[rows])
    segs = []
    for e, r in enumerate(rows):
        pts, box = _expected_insert(scan, boxes[r], memory, out.memory_index[r], config, origin)
        assert pts.shape[0] > 0  # a match whose simulated crop is empty is not an edit
        np.testing.assert_array_equal(out.edit.points[out.edit.offsets[e]:out.edit.offsets[e + 1]], pts)
        np.testing.assert_allclose(out.boxes[r], box)
        segs.append(pts)
    want = eq6_literal(scan, boxes[rows], np.concatenate(segs) if segs else np.zeros((0, scan.shape[1])))
    np.testing.assert_array_equal(out.points, want)
    np.testing.assert_array_equal(apply_edit(scan, out.edit), want)  # the replay, judged by the same construction


def test_eq6_replacement_and_edit_replay(memory):
    scan, boxes, labels, scores = _scan(0)
    before = scan.copy()
    out = repair_scan(scan, boxes, labels, scores, memory, config=WIDE)
    np.testing.assert_array_equal(scan, before)  # caller's array untouched
    assert out.simulated.all()
    assert np.all(out.scores[out.simulated] == 1.0)
    # the repaired points and the edit's replay are Eq. 6 built independently
    _check_eq6(scan, boxes, out, memory, WIDE)
    # the points outside the matched boxes are all still there, unchanged
    outside = scan[points_in_boxes(scan, boxes) < 0]
    assert _rows_as_set(outside) <= _rows_as_set(out.points)
    n_inserted = out.edit.points.shape[0]
    assert out.points.shape[0] == outside.shape[0] + n_inserted
    # every inserted object lies in its replacement box, which sits on the pseudo box's bottom face
    for e in range(out.edit.n_objects):
        seg = out.edit.points[out.edit.offsets[e]:out.edit.offsets[e + 1]]
        assert points_in_boxes_mask(seg, out.edit.boxes[e][None])[0].all()
        r = out.edit.rows[e]
        np.testing.assert_allclose(out.boxes[r, :2], boxes[r, :2])
        np.testing.assert_allclose(out.boxes[r, 2] - out.boxes[r, 5] / 2, boxes[r, 2] - boxes[r, 5] / 2)
        assert out.memory_index[r] == out.edit.memory_index[e] >= 0


def test_accepted_rows_take_the_voted_class_not_the_teachers(memory):
    # method.md §2.4: "an accepted candidate gets the voted class". The gate's vote is forced here to
    # classes the teacher never said; rejected rows keep the teacher's class.
    scan, boxes, _, scores = _scan(7)
    teacher = np.array([1, 1, 3, 1])
    q = memory.query(scan, boxes)
    forced = q._replace(accepted=np.array([True, True, True, False]), label=np.array([2, 3, 2, 0]))
    out = repair_scan(scan, boxes, teacher, scores, memory, config=WIDE, query=forced)
    assert out.simulated.tolist() == [True, True, True, False]
    assert out.labels.tolist() == [2, 3, 2, 1]
    assert out.edit.labels.tolist() == [2, 3, 2]
    np.testing.assert_array_equal(teacher, [1, 1, 3, 1])  # the caller's labels are not modified


def test_multiclass_memory_relabels_the_pseudo_objects():
    # Every entry is class 2, so every vote is 2 (method.md §2.4); the teacher said 1 or 3.
    mem = _memory(label=2)
    scan, boxes, _, scores = _scan(8)
    teacher = np.array([1, 3, 1, 3])
    out = repair_scan(scan, boxes, teacher, scores, mem, config=WIDE)
    assert out.simulated.all()
    assert out.labels.tolist() == [2, 2, 2, 2]
    assert out.edit.labels.tolist() == [2, 2, 2, 2]
    part = repair_scan(scan, boxes, teacher, scores, mem, config=WIDE,
                       query=mem.query(scan, boxes)._replace(accepted=np.array([False, True, False, True])))
    assert part.labels.tolist() == [1, 2, 1, 2]


def test_unmatched_objects_untouched():
    scan, boxes, labels, scores = _scan(1)
    mem = _memory()
    # delta_1 above any cosine: nothing is accepted, nothing changes
    strict = mem.with_config(delta_1=1.0, delta_n=1.0)
    out = repair_scan(scan, boxes, labels, scores, strict, config=WIDE)
    assert not out.simulated.any() and out.edit.n_objects == 0
    np.testing.assert_array_equal(out.points, scan)
    np.testing.assert_array_equal(out.boxes, boxes)
    np.testing.assert_array_equal(out.scores, scores)
    assert np.all(out.memory_index == -1)


def test_partial_acceptance_keeps_other_objects(memory):
    scan, boxes, labels, scores = _scan(2)
    q = memory.query(scan, boxes)
    forced = q._replace(accepted=np.array([True, False, True, False]))
    out = repair_scan(scan, boxes, labels, scores, memory, config=WIDE, query=forced)
    assert out.simulated.tolist() == [True, False, True, False]
    # the unmatched objects' points are all still in the scan, and their rows are unchanged
    for r in (1, 3):
        own = scan[points_in_boxes_mask(scan, boxes[[r]])[0] & (points_in_boxes(scan, boxes[[0, 2]]) < 0)]
        assert _rows_as_set(own) <= _rows_as_set(out.points)
        np.testing.assert_array_equal(out.boxes[r], boxes[r])
        assert out.scores[r] == scores[r]


def test_overlapping_boxes(memory):
    scan, boxes, labels, scores = _scan(3, overlap=True)
    out = repair_scan(scan, boxes, labels, scores, memory, config=WIDE)
    assert out.simulated[:2].all()
    # inserted points are never removed by a neighbouring cleared box
    np.testing.assert_array_equal(out.points[-out.edit.points.shape[0]:], out.edit.points)
    _check_eq6(scan, boxes, out, memory, WIDE)


def test_empty_crop_and_box_outside_scan(memory):
    scan, boxes, labels, scores = _scan(4)
    far = np.array([[200.0, 200.0, -0.9, 4.0, 1.8, 1.5, 0.0]])
    boxes2 = np.vstack([boxes, far])
    out = repair_scan(scan, boxes2, np.ones(5, np.int64), np.r_[scores, 0.5], memory, config=WIDE)
    assert not out.simulated[-1] and out.memory_index[-1] == -1
    assert not np.isfinite(out.similarity[-1]) or out.similarity[-1] <= 0
    np.testing.assert_array_equal(out.boxes[-1], far[0])


@pytest.mark.parametrize("src_f, tgt_f", [(2, 1), (1, 2)])
def test_feature_column_policy(src_f, tgt_f):
    mem = _memory(n_features=src_f)
    scan, boxes, labels, scores = _scan(5, n_features=tgt_f)
    out = repair_scan(scan, boxes, labels, scores, mem, config=WIDE)
    assert out.points.shape[1] == 3 + tgt_f
    ins = out.edit.points
    if tgt_f > src_f:
        assert np.all(ins[:, 3 + src_f:] == 0.0)  # missing target columns are zero
    scaled = repair_scan(scan, boxes, labels, scores, mem,
                         config=RepairConfig.paper(simulation=WIDE.simulation, feature_scale=(2.0,) * tgt_f))
    np.testing.assert_allclose(scaled.edit.points[:, 3:], ins[:, 3:] * 2.0)
    with pytest.raises(ValueError, match="feature_scale"):
        repair_scan(scan, boxes, labels, scores, mem, config=RepairConfig.paper(feature_scale=(1.0,) * (tgt_f + 1)))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 1000), mask=st.lists(st.booleans(), min_size=4, max_size=4))
def test_property_edit_reproduces_and_outside_untouched(memory, seed, mask):
    scan, boxes, labels, scores = _scan(seed)
    q = memory.query(scan, boxes)
    q = q._replace(accepted=np.asarray(q.accepted) & np.asarray(mask))
    out = repair_scan(scan, boxes, labels, scores, memory, config=WIDE, query=q)
    _check_eq6(scan, boxes, out, memory, WIDE)
    cleared = boxes[out.simulated]
    keep = points_in_boxes(scan, cleared) < 0 if cleared.shape[0] else np.ones(scan.shape[0], bool)
    np.testing.assert_array_equal(out.points[: int(keep.sum())], scan[keep])
    np.testing.assert_array_equal(out.boxes[~out.simulated], boxes[~out.simulated])


def test_bad_input(memory):
    scan, boxes, labels, scores = _scan(6)
    with pytest.raises(ValueError, match="scores"):
        repair_scan(scan, boxes, labels, scores + 2, memory, config=WIDE)
    with pytest.raises(ValueError, match=r"labels: expected shape \(4,\)"):
        repair_scan(scan, boxes, labels[:3], scores, memory, config=WIDE)
    with pytest.raises(ValueError, match="labels: expected class labels >= 1"):
        repair_scan(scan, boxes, -labels, scores, memory, config=WIDE)
    with pytest.raises(TypeError, match="config"):
        repair_scan(scan, boxes, labels, scores, memory, config=SimulationConfig())
    out = repair_scan(scan, boxes, labels, scores, memory, config=WIDE)
    with pytest.raises(ValueError, match="columns"):
        apply_edit(np.c_[scan, scan[:, 3]], out.edit)


def test_apply_edit_rejects_clear_boxes_it_cannot_replay():
    """The replay tests points against the edit's clear boxes without validating them again inside
    (D-11.19), so apply_edit checks them first: NaN or a non-positive size is an error naming the
    field, not a silently unchanged scan."""
    from simfuse.repair import ScanEdit

    scan = np.float32([[10, 0, 0], [0, 10, 0]])
    box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    for bad, msg in ((np.array([[np.nan, 0, 0, 4, 2, 1.5, 0]]), "finite"), (box * [1, 1, 1, 0, 1, 1, 1], "positive sizes")):
        edit = ScanEdit(np.array([0]), bad, box, np.array([1]), np.array([0]), np.float32([[11, 0, 0]]), np.array([0, 1]))
        with pytest.raises(ValueError, match=rf"edit.clear_boxes: expected {msg}"):
            apply_edit(scan, edit)
