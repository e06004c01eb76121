"""Tests of the teacher emulator (simfuse.synthetic.teacher)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import spearmanr

from simfuse.synthetic import PseudoLabels, Scene, TeacherConfig, emulate_teacher


# --- independent helpers ------------------------------------------------------------------------

def _in_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Closed in-box test of method.md §1, written out for the tests."""
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)


def _bev_poly(b):
    from shapely.geometry import Polygon

    c, s = np.cos(b[6]), np.sin(b[6])
    pts = [(sx * b[3] / 2, sy * b[4] / 2) for sx, sy in ((1, -1), (1, 1), (-1, 1), (-1, -1))]
    return Polygon([(b[0] + c * x - s * y, b[1] + s * x + c * y) for x, y in pts])


def _iou3d_pair(a, b) -> float:
    """3D IoU of two boxes via shapely (an implementation independent of simfuse)."""
    inter_bev = _bev_poly(a).intersection(_bev_poly(b)).area
    h = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    inter = inter_bev * h
    return inter / (np.prod(a[3:6]) + np.prod(b[3:6]) - inter)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def make_scene(rng: np.random.Generator, ranges, counts, n_clutter: int = 6, frame: int = 0) -> Scene:
    """Cars at the given ranges (spread in azimuth so they never overlap) with the given numbers of
    points sampled strictly inside, plus walls/poles as clutter between them."""
    m = len(ranges)
    az = (np.arange(m) + 0.5) * 2 * np.pi / max(m, 1) + rng.uniform(-0.05, 0.05, m)
    ranges = np.asarray(ranges, dtype=np.float64)
    ground = -1.8
    dz = rng.uniform(1.45, 1.7, m)
    boxes = np.column_stack([
        ranges * np.cos(az), ranges * np.sin(az), ground + dz / 2,
        rng.uniform(4.0, 4.8, m), rng.uniform(1.75, 1.95, m), dz, rng.uniform(-np.pi, np.pi, m),
    ])
    pts = []
    for box, n in zip(boxes, counts):
        loc = rng.uniform(-0.49, 0.49, (int(n), 3)) * box[3:6]
        c, s = np.cos(box[6]), np.sin(box[6])
        xyz = np.column_stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1], loc[:, 2]]) + box[:3]
        pts.append(np.column_stack([xyz, rng.uniform(0, 1, int(n))]))
    points = np.concatenate(pts + [np.zeros((0, 4))]).astype(np.float32)
    num = np.array([_in_box(points, b).sum() for b in boxes], dtype=np.int64)
    caz = (np.arange(n_clutter) + 0.25) * 2 * np.pi / max(n_clutter, 1)
    cr = rng.uniform(8, 40, n_clutter)
    ch = rng.uniform(1.5, 3.0, n_clutter)
    clutter = np.column_stack([
        cr * np.cos(caz), cr * np.sin(caz), ground + ch / 2,
        rng.uniform(0.2, 8.0, n_clutter), rng.uniform(0.2, 0.4, n_clutter), ch, rng.uniform(-np.pi, np.pi, n_clutter),
    ])
    return Scene(points, boxes, np.ones(m, dtype=np.int64), num, np.zeros(3), "handmade", f"handmade_{frame:06d}",
                 1.8, 0.0, 0.0, clutter.reshape(-1, 7), seed=frame)


def _range_law(rng, ranges):
    """Points per car falling with range like a spinning LiDAR's (~r^-1.5), with spread."""
    return np.minimum(4000, 12000 / np.asarray(ranges) ** 1.5 * rng.lognormal(0, 0.9, len(ranges))).astype(int)


@pytest.fixture(scope="module")
def handmade_scenes():
    rng = np.random.default_rng(1234)
    out = []
    for k in range(80):
        r = rng.uniform(5, 75, 14)
        out.append(make_scene(rng, r, _range_law(rng, r), frame=k))
    return out


def _collect(scenes, seed0=0, config=TeacherConfig()):
    """Per detected object: IoU to its GT (shapely), score, range, points; per GT: detected?"""
    rows, det_rows, fps = [], [], []
    for k, sc in enumerate(scenes):
        pl = emulate_teacher(sc, seed0 + k, config)
        detected = np.zeros(sc.boxes.shape[0], dtype=bool)
        for b, s, g in zip(pl.boxes, pl.scores, pl.gt_index):
            if g < 0:
                fps.append((k, b, s))
                continue
            detected[g] = True
            rows.append((_iou3d_pair(b, sc.boxes[g]), s, np.linalg.norm(sc.boxes[g, :3]), sc.num_points[g]))
        det_rows += list(zip(sc.num_points, detected))
    return np.array(rows).reshape(-1, 4), np.array(det_rows).reshape(-1, 2), fps


# --- basic contract -----------------------------------------------------------------------------

def test_shapes_dtypes_and_ranges(handmade_scenes):
    for k, sc in enumerate(handmade_scenes[:10]):
        pl = emulate_teacher(sc, k)
        assert isinstance(pl, PseudoLabels)
        p = pl.boxes.shape[0]
        assert pl.boxes.shape == (p, 7) and pl.boxes.dtype == np.float64
        assert pl.labels.shape == (p,) and pl.labels.dtype == np.int64
        assert pl.scores.shape == (p,) and pl.scores.dtype == np.float64
        assert pl.gt_index.shape == (p,) and pl.gt_index.dtype == np.int64
        assert np.all((pl.scores >= 0) & (pl.scores <= 1))
        assert np.all(np.diff(pl.scores) <= 0), "sorted by descending score"
        assert np.all(pl.boxes[:, 3:6] > 0) and np.all(np.isfinite(pl.boxes))
        assert np.all((pl.boxes[:, 6] > -np.pi) & (pl.boxes[:, 6] <= np.pi))
        tp = pl.gt_index[pl.gt_index >= 0]
        assert np.unique(tp).size == tp.size and np.all(tp < sc.boxes.shape[0])
        np.testing.assert_array_equal(pl.labels[pl.gt_index >= 0], sc.labels[tp])
        rec = pl.as_st3d_gt_boxes()
        assert rec.shape == (p, 9) and rec.dtype == np.float32
        np.testing.assert_allclose(rec[:, 8], pl.scores, atol=1e-6)


def test_deterministic_for_a_seed_and_scene_untouched(handmade_scenes):
    sc = handmade_scenes[3]
    before = {f: np.array(getattr(sc, f)) for f in ("points", "boxes", "labels", "num_points", "clutter_boxes")}
    a, b = emulate_teacher(sc, 7), emulate_teacher(sc, 7)
    c = emulate_teacher(sc, 8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert a.boxes.shape != c.boxes.shape or not np.array_equal(a.boxes, c.boxes)
    g = emulate_teacher(sc, np.random.default_rng(7))
    for x, y in zip(a, g):
        np.testing.assert_array_equal(x, y)
    for f, v in before.items():
        np.testing.assert_array_equal(getattr(sc, f), v)


def test_empty_scene():
    sc = Scene(np.zeros((0, 4)), np.zeros((0, 7)), np.zeros(0), np.zeros(0), np.zeros(3), "x", "x_0", 1.8, 0, 0)
    pl = emulate_teacher(sc, 0)
    assert pl.boxes.shape == (0, 7) and pl.scores.shape == (0,) and pl.gt_index.dtype == np.int64


# --- statistics the later stages rely on -------------------------------------------------------

def test_score_correlates_with_iou(handmade_scenes):
    rows, _, _ = _collect(handmade_scenes)
    assert rows.shape[0] > 300
    rho = spearmanr(rows[:, 1], rows[:, 0])[0]
    assert rho > 0.3


def test_iou_degrades_with_range_and_sparsity(handmade_scenes):
    rows, _, _ = _collect(handmade_scenes)
    iou, r, n = rows[:, 0], rows[:, 2], rows[:, 3]
    near, far = iou[r < 20], iou[r > 50]
    assert near.size > 30 and far.size > 30
    assert np.median(near) > np.median(far) + 0.1
    well = iou[(n >= 100) & (r < 25)]
    assert well.size > 30
    assert 0.5 <= np.median(well) <= 0.75, "documented band for well-observed cars"
    # sparsity alone, at one range
    rng = np.random.default_rng(5)
    dense = [make_scene(rng, np.full(12, 20.0), np.full(12, 400), frame=k) for k in range(20)]
    sparse = [make_scene(rng, np.full(12, 20.0), np.full(12, 4), frame=k) for k in range(20)]
    d_rows, _, _ = _collect(dense)
    s_rows, _, _ = _collect(sparse)
    assert np.median(d_rows[:, 0]) > np.median(s_rows[:, 0]) + 0.1


def test_misses_follow_sparsity(handmade_scenes):
    _, det, _ = _collect(handmade_scenes)
    n, hit = det[:, 0], det[:, 1].astype(bool)
    sparse, dense = hit[n < 10], hit[n >= 100]
    assert sparse.size > 30 and dense.size > 30
    assert 1 - sparse.mean() > (1 - dense.mean()) + 0.2
    rng = np.random.default_rng(9)
    empty = [make_scene(rng, rng.uniform(10, 40, 15), np.zeros(15), frame=k) for k in range(20)]
    _, det0, _ = _collect(empty)
    assert det0[:, 1].mean() <= 0.06, "cars with no points are almost always missed"


def test_false_positives_sit_on_clutter(handmade_scenes):
    rows, _, fps = _collect(handmade_scenes)
    assert len(fps) > 10
    cfg = TeacherConfig()
    for k, box, score in fps:
        clutter = handmade_scenes[k].clutter_boxes
        on = []
        for cb in clutter:
            d = box[:2] - cb[:2]
            c, s = np.cos(cb[6]), np.sin(cb[6])
            lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
            on.append(abs(lx) <= cb[3] / 2 + 1e-9 and abs(ly) <= cb[4] / 2 + 1e-9
                      and abs(box[2] - box[5] / 2 - (cb[2] - cb[5] / 2)) < 1e-9)
        assert any(on), "a false positive's BEV centre lies on a clutter box, bottom on its bottom"
        assert 2.5 < box[3] < 6.5 and 1.2 < box[4] < 2.5 and 1.0 < box[5] < 2.2, "car-like size"
    fp_scores = np.array([s for _, _, s in fps])
    assert np.median(fp_scores) < np.median(rows[:, 1])
    assert np.median(fp_scores) < 0.4
    # labels of false positives
    pl = emulate_teacher(handmade_scenes[0], 0, dataclasses.replace(cfg, fp_prob=1.0, fp_label=2))
    assert np.all(pl.labels[pl.gt_index == -1] == 2) and np.any(pl.gt_index == -1)


def test_no_clutter_no_false_positives():
    rng = np.random.default_rng(3)
    sc = make_scene(rng, rng.uniform(5, 60, 10), np.full(10, 200), n_clutter=0)
    pl = emulate_teacher(sc, 0, TeacherConfig(fp_prob=1.0))
    assert np.all(pl.gt_index >= 0)


def test_config_switches_are_honoured(handmade_scenes):
    sc = handmade_scenes[0]
    none = emulate_teacher(sc, 0, TeacherConfig(recall_max=0.0, empty_detect_prob=0.0, fp_prob=0.0))
    assert none.boxes.shape == (0, 7)
    perfect = TeacherConfig(
        recall_max=1.0, miss_half_points=1e-9, empty_detect_prob=1.0, recall_range_decay=0.0, center_sigma=0.0,
        depth_sigma=0.0, z_sigma=0.0, size_sigma=0.0, size_bias_prob=0.0, yaw_sigma=0.0, yaw_flip_prob=0.0,
        fp_prob=0.0,
    )
    pl = emulate_teacher(sc, 0, perfect)
    assert pl.boxes.shape[0] == sc.boxes.shape[0]
    np.testing.assert_allclose(pl.boxes, sc.boxes[pl.gt_index], atol=1e-12)
    flips = emulate_teacher(sc, 0, dataclasses.replace(perfect, yaw_flip_prob=0.5))
    dyaw = np.abs(_wrap(flips.boxes[:, 6] - sc.boxes[flips.gt_index, 6]))
    assert np.all((dyaw < 1e-9) | (np.abs(dyaw - np.pi) < 1e-9)) and np.any(dyaw > 3)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(0, 12), k=st.integers(0, 6))
def test_invariants_property(seed, m, k):
    rng = np.random.default_rng(seed)
    r = rng.uniform(3, 90, m)
    sc = make_scene(rng, r, rng.integers(0, 300, m), n_clutter=k)
    pl = emulate_teacher(sc, seed)
    assert np.all((pl.scores >= 0) & (pl.scores <= 1))
    assert np.all(pl.boxes[:, 3:6] > 0)
    assert np.sum(pl.gt_index >= 0) <= m and np.sum(pl.gt_index < 0) <= k


# --- bad input ----------------------------------------------------------------------------------

def test_bad_input(handmade_scenes):
    sc = handmade_scenes[0]
    with pytest.raises(TypeError, match="scene"):
        emulate_teacher(sc.boxes, 0)
    with pytest.raises(TypeError, match="seed"):
        emulate_teacher(sc, None)
    with pytest.raises(ValueError, match="seed"):
        emulate_teacher(sc, -1)
    with pytest.raises(TypeError, match="config"):
        emulate_teacher(sc, 0, {"fp_prob": 0.1})
    with pytest.raises(ValueError, match="recall_max"):
        TeacherConfig(recall_max=1.5)
    with pytest.raises(ValueError, match="center_sigma"):
        TeacherConfig(center_sigma=-0.1)
    with pytest.raises(ValueError, match="fp_size_mean"):
        TeacherConfig(fp_size_mean=(4.0, 1.8))
    with pytest.raises(ValueError, match="size_bias_scale"):
        TeacherConfig(size_bias_scale=1.0)
    with pytest.raises(TypeError, match="fp_label"):
        TeacherConfig(fp_label=1.0)
    nan_scene = dataclasses.replace(sc, clutter_boxes=np.full((1, 7), np.nan), clutter_kinds=None)
    with pytest.raises(ValueError, match="clutter_boxes"):
        emulate_teacher(nan_scene, 0)


# --- on the synthetic world ---------------------------------------------------------------------

def test_on_generated_scenes():
    world = pytest.importorskip("simfuse.synthetic.world", reason="simfuse.synthetic.world not written yet")
    scenes = [world.generate_scene(p, s) for p in ("vehicle", "drone") for s in range(4)]
    rows, det, fps = _collect(scenes)
    assert rows.shape[0] > 60
    assert spearmanr(rows[:, 1], rows[:, 0])[0] > 0.3
    iou, r, n = rows[:, 0], rows[:, 2], rows[:, 3]
    well, poor = (n >= 100) & (r < 25), (n < 30) | (r > 40)
    assert well.sum() >= 20 and poor.sum() >= 10
    assert 0.5 <= np.median(iou[well]) <= 0.75
    assert np.median(iou[well]) > np.median(iou[poor]) + 0.1
    hit = det[:, 1].astype(bool)
    assert (det[:, 0] == 0).sum() >= 3 and hit[det[:, 0] == 0].mean() <= 0.1
    assert (1 - hit[det[:, 0] < 10].mean()) > (1 - hit[det[:, 0] >= 100].mean())
    assert len(fps) > 0
    for k, box, _ in fps:
        cl = scenes[k].clutter_boxes
        assert np.min(np.hypot(*(cl[:, :2] - box[:2]).T) - 0.5 * np.hypot(cl[:, 3], cl[:, 4])) <= 1e-9
    for sc in scenes[:2]:
        pl = emulate_teacher(sc, 0)
        np.testing.assert_array_equal(pl.boxes, emulate_teacher(sc, 0).boxes)
