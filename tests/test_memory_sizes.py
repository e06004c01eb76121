"""SN of the memory's source objects (simfuse.memory.sizes, D-25.12): the fast path against its
per-point reference on seeded scans, hand cases, invariants (hypothesis) and bad input."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes_mask
from simfuse.memory import SourceInstance, normalize_instances, normalize_sizes, size_residual
from simfuse.memory.sizes import normalize_sizes_naive


def _scan(rng, m=4, n_bg=300):
    boxes, pts = [], []
    for k in range(m):  # cars 8 m apart: no two boxes overlap before or after SN
        b = np.array([8.0 * k + rng.uniform(-1, 1), rng.uniform(-3, 3), rng.uniform(-1, 1), rng.uniform(3.5, 4.8),
                      rng.uniform(1.5, 2.0), rng.uniform(1.3, 1.7), rng.uniform(-np.pi, np.pi)])
        local = rng.uniform(-0.5, 0.5, (60, 3)) * b[3:6]
        c, s = np.cos(b[6]), np.sin(b[6])
        world = np.c_[b[0] + c * local[:, 0] - s * local[:, 1], b[1] + s * local[:, 0] + c * local[:, 1], b[2] + local[:, 2]]
        boxes.append(b)
        pts.append(world)
    bg = np.c_[rng.uniform(-5, 8 * m + 5, n_bg), rng.uniform(-8, 8, n_bg), rng.uniform(-2, 2, n_bg)]
    xyz = np.concatenate(pts + [bg])
    feats = rng.uniform(0, 1, (xyz.shape[0], 1))
    return np.c_[xyz, feats].astype(np.float32), np.array(boxes)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("res", [(0.76, 0.31, 0.12), (-0.75, -0.34, -0.20), (0.4, -0.1, 0.0)])
def test_fast_matches_naive(seed, res):
    rng = np.random.default_rng(seed)
    pts, boxes = _scan(rng)
    p1, b1 = normalize_sizes(pts, boxes, res)
    p2, b2 = normalize_sizes_naive(pts, boxes, res)
    np.testing.assert_allclose(b1, b2, atol=1e-9)
    assert p1.shape == p2.shape and p1.dtype == np.float32
    np.testing.assert_allclose(p1, p2, atol=2e-5)


def test_hand_case_scales_about_centre_and_lifts():
    # a 4 x 2 x 1 box with its bottom at z = 0; +1 m of height: the bottom stays, the top rises 1 m
    pts = np.float32([[1.0, 0.5, 0.5, 0.3], [2.0, 0.0, 0.0, 0.9], [0.0, 0.0, 3.0, 0.1]])  # in, on the face, out
    p, b = normalize_sizes(pts, [[0, 0, 0.5, 4, 2, 1, 0]], (0.0, 0.0, 1.0))
    np.testing.assert_allclose(b, [[0, 0, 1.0, 4, 2, 2, 0]])
    np.testing.assert_allclose(p, [[1.0, 0.5, 1.0, 0.3], [2.0, 0.0, 0.0, 0.9], [0.0, 0.0, 3.0, 0.1]], atol=1e-6)
    # a yawed box: the point's box-frame coordinates scale, the features stay
    yaw = np.pi / 2
    p, b = normalize_sizes(np.float32([[0.0, 1.0, 0.0, 0.5]]), [[0, 0, 0, 4, 2, 1, yaw]], (4.0, 0.0, 0.0))
    np.testing.assert_allclose(p, [[0.0, 2.0, 0.0, 0.5]], atol=1e-6)  # local x = 1 -> 2 (length 4 -> 8)


def test_grown_box_drops_the_background_it_covers():
    pts = np.float32([[2.5, 0, 0.5], [3.0, 0, 0.5], [1.0, 0, 0.5]])  # two just past the front face, one inside
    p, b = normalize_sizes(pts, [[0, 0, 0.5, 4, 2, 1, 0]], (2.0, 0.0, 0.0))
    # the inside point moves to x = 1.5; the background at 2.5 and 3.0 now lie inside the 6 m box: dropped
    np.testing.assert_allclose(p, [[1.5, 0, 0.5]], atol=1e-6)
    # shrinking drops nothing
    p, _ = normalize_sizes(pts, [[0, 0, 0.5, 4, 2, 1, 0]], (-1.0, 0.0, 0.0))
    assert p.shape[0] == 3


def test_non_positive_size_is_left_and_warned():
    pts = np.float32([[0.2, 0, 0]])
    with pytest.warns(UserWarning, match="1 box"):
        p, b = normalize_sizes(pts, [[0, 0, 0, 1, 2, 1, 0]], (-1.0, 0.0, 0.0))
    np.testing.assert_allclose(b, [[0, 0, 0, 1, 2, 1, 0]])
    np.testing.assert_allclose(p, pts)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), dl=st.floats(-0.8, 0.8), dw=st.floats(-0.4, 0.4), dh=st.floats(-0.3, 0.3))
def test_invariants(seed, dl, dw, dh):
    """Each object's points stay inside its new box, the boxes grow by exactly the residual, the
    bottom faces stay put, and SN with the opposite residual brings the boxes back."""
    rng = np.random.default_rng(seed)
    pts, boxes = _scan(rng, m=3, n_bg=0)  # object points only: nothing is dropped, rows stay aligned
    res = np.array([dl, dw, dh])
    before = points_in_boxes_mask(pts, boxes)
    p, b = normalize_sizes(pts, boxes, res)
    assert p.shape == pts.shape
    np.testing.assert_allclose(b[:, 3:6], boxes[:, 3:6] + res, atol=1e-12)
    np.testing.assert_allclose(b[:, 2] - b[:, 5] / 2, boxes[:, 2] - boxes[:, 5] / 2, atol=1e-12)
    grown = b.copy()
    grown[:, 3:6] += 1e-4  # float32 rounding of points on a face
    after = points_in_boxes_mask(p, grown)
    assert (after[before]).all()
    np.testing.assert_allclose(p[:, 3], pts[:, 3])  # features travel with their points
    _, back = normalize_sizes(p, b, -res)
    np.testing.assert_allclose(back, boxes, atol=1e-9)


def test_size_residual_and_instances():
    src = np.array([[0, 0, 0, 4.0, 2.0, 1.5, 0], [5, 0, 0, 3.0, 1.6, 1.5, 0]])
    tgt = np.array([[0, 0, 0, 4.5, 2.0, 1.6, 0]])
    np.testing.assert_allclose(size_residual(src, tgt), [1.0, 0.2, 0.1])
    pts = np.float32([[0.5, 0.2, 0.1, 0.4]])
    inst = SourceInstance(pts, src[0], 1, np.zeros(3), "f", 0, context=np.float32([[0.5, 0.2, 0.1, 0.4], [2.1, 0, 0, 0.2]]))
    out = list(normalize_instances([inst], (2.0, 0.0, 0.0)))[0]
    np.testing.assert_allclose(out.box, [0, 0, 0, 6.0, 2.0, 1.5, 0])
    np.testing.assert_allclose(out.points, [[0.75, 0.2, 0.1, 0.4]], atol=1e-6)
    np.testing.assert_allclose(out.context, [[0.75, 0.2, 0.1, 0.4]], atol=1e-6)  # 2.1 now inside the 6 m box
    assert (out.label, out.frame_id, out.box_index) == (1, "f", 0)
    p, b = normalize_sizes(inst.points, inst.box[None], (2.0, 0.0, 0.0))
    np.testing.assert_allclose(out.points, p)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="size_res"):
        normalize_sizes(np.zeros((1, 3), np.float32), np.zeros((0, 7)), (1.0, 2.0))
    with pytest.raises(ValueError, match="size_res"):
        normalize_sizes(np.zeros((1, 3), np.float32), np.zeros((0, 7)), (1.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="target_boxes"):
        size_residual([[0, 0, 0, 4.0, 2.0, 1.5, 0]], np.zeros((0, 7)))
    with pytest.raises(ValueError, match="boxes"):
        normalize_sizes(np.zeros((1, 3), np.float32), np.zeros((2, 6)), (0, 0, 0))
    with pytest.raises(TypeError, match="SourceInstance"):
        list(normalize_instances([(1, 2)], (0, 0, 0)))
