"""simfuse.boxes: corners, points in boxes, enlargement, box frames, bottom-centre conversions.

IoU is tested in test_boxes_iou.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from simfuse import boxes as sb


def random_boxes(rng, m, spread=20.0):
    return np.column_stack([
        rng.uniform(-spread, spread, (m, 2)), rng.uniform(-2, 2, m),
        rng.uniform(0.3, 6.0, (m, 3)), rng.uniform(-math.pi, math.pi, m),
    ])


def scan_points(rng, boxes, n_near=2000, n_far=2000, spread=20.0):
    """float32 points: some near/inside ``boxes`` (box-local uniform over 1.4x the box), some
    spread out, with a feature column."""
    parts = []
    if boxes.shape[0]:
        j = rng.integers(0, boxes.shape[0], n_near)
        local = rng.uniform(-0.7, 0.7, (n_near, 3)) * boxes[j, 3:6]
        c, s = np.cos(boxes[j, 6]), np.sin(boxes[j, 6])
        parts.append(np.column_stack([
            local[:, 0] * c - local[:, 1] * s + boxes[j, 0],
            local[:, 0] * s + local[:, 1] * c + boxes[j, 1],
            local[:, 2] + boxes[j, 2],
        ]))
    parts.append(np.column_stack([rng.uniform(-spread, spread, (n_far, 2)), rng.uniform(-3, 3, n_far)]))
    xyz = np.concatenate(parts)
    return np.column_stack([xyz, rng.uniform(0, 1, xyz.shape[0])]).astype(np.float32)


# ------------------------------------------------------------------------------------------
# corners


def test_box_corners_order_and_geometry():
    box = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2]])
    c = sb.box_corners(box)
    assert c.shape == (1, 8, 3) and c.dtype == np.float64
    # heading along +y: corner 0 = front (+x local -> +y world), right (-y local -> +x world), bottom
    np.testing.assert_allclose(c[0, 0], [2.0, 4.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(c[0, 1], [0.0, 4.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(c[0, 2], [0.0, 0.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(c[0, 3], [2.0, 0.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(c[0, 4:], c[0, :4] + [0, 0, 1.0], atol=1e-12)


def test_box_corners_random_consistency():
    rng = np.random.default_rng(0)
    boxes = random_boxes(rng, 50)
    c = sb.box_corners(boxes)
    np.testing.assert_allclose(c.mean(axis=1), boxes[:, :3], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c[:, 0] - c[:, 1], axis=1), boxes[:, 4], rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c[:, 1] - c[:, 2], axis=1), boxes[:, 3], rtol=1e-12)
    np.testing.assert_allclose(c[:, 4, 2] - c[:, 0, 2], boxes[:, 5], rtol=1e-12)
    # bottom face counter-clockwise seen from above: positive shoelace area dx*dy
    x, y = c[:, :4, 0], c[:, :4, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    np.testing.assert_allclose(area, boxes[:, 3] * boxes[:, 4], rtol=1e-10)
    # heading: corners 0, 1 are the front face (+dx/2 along yaw)
    head = np.column_stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])])
    front = 0.5 * (c[:, 0, :2] + c[:, 1, :2]) - boxes[:, :2]
    np.testing.assert_allclose(np.sum(front * head, axis=1), boxes[:, 3] / 2, rtol=1e-10)
    # every corner is inside its box (up to rounding), and moved 1e-6 outwards it is not
    for j in range(5):
        assert np.all(sb.points_in_boxes_mask(c[j], sb.enlarge_boxes(boxes[j:j + 1], 1e-9)))
        out = boxes[j, :3] + (c[j] - boxes[j, :3]) * (1 + 1e-6)
        assert not np.any(sb.points_in_boxes_mask(out, boxes[j:j + 1]))


# ------------------------------------------------------------------------------------------
# points in boxes


@pytest.mark.parametrize("seed", range(5))
def test_points_in_boxes_fast_equals_naive(seed):
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, int(rng.integers(1, 40)), spread=8.0)  # overlapping boxes
    pts = scan_points(rng, boxes, spread=10.0)
    mask = sb.points_in_boxes_mask(pts, boxes)
    idx = sb.points_in_boxes(pts, boxes)
    assert mask.dtype == np.bool_ and mask.shape == (boxes.shape[0], pts.shape[0])
    assert idx.dtype == np.int64 and idx.shape == (pts.shape[0],)
    np.testing.assert_array_equal(mask, sb.points_in_boxes_mask_naive(pts, boxes))
    np.testing.assert_array_equal(idx, sb.points_in_boxes_naive(pts, boxes))
    # index = lowest containing box
    hit = mask.any(axis=0)
    assert 0 < hit.sum() < pts.shape[0]
    np.testing.assert_array_equal(idx[~hit], -1)
    np.testing.assert_array_equal(idx[hit], np.argmax(mask[:, hit], axis=0))


def test_points_in_boxes_matches_local_frame_definition():
    rng = np.random.default_rng(7)
    boxes = random_boxes(rng, 10)
    pts = scan_points(rng, boxes).astype(np.float64)
    mask = sb.points_in_boxes_mask(pts, boxes)
    for j, box in enumerate(boxes):
        local = sb.points_to_box_frame(pts, box)[:, :3]
        inside = np.all(np.abs(local) <= box[3:6] / 2 + 1e-9, axis=1)
        strict = np.all(np.abs(local) <= box[3:6] / 2 - 1e-9, axis=1)
        assert np.all(mask[j] <= inside) and np.all(strict <= mask[j])


def test_overlapping_boxes_lowest_index():
    boxes = np.array([
        [0, 0, 0, 4, 4, 4, 0.0],
        [1, 0, 0, 4, 4, 4, 0.3],
        [0, 0, 0, 1, 1, 1, 0.0],
    ])
    pts = np.array([[0, 0, 0], [2.5, 0, 0], [10, 0, 0]], dtype=np.float32)
    np.testing.assert_array_equal(sb.points_in_boxes(pts, boxes), [0, 1, -1])
    np.testing.assert_array_equal(sb.points_in_boxes(pts, boxes[::-1].copy()), [0, 1, -1])  # 0 in boxes 0,1,2


def test_closed_intervals_exact_faces_and_corners():
    # axis-aligned boxes with dyadic coordinates: faces are exactly representable
    boxes = np.array([[0.5, -1.25, 0.75, 2.0, 1.5, 0.5, 0.0], [-3.0, 4.0, 0.0, 1.0, 0.25, 2.0, 0.0]])
    c = sb.box_corners(boxes)
    faces = []
    for box in boxes:
        for axis in range(3):
            for sgn in (-1, 1):
                p = box[:3].copy()
                p[axis] += sgn * box[3 + axis] / 2
                faces.append(p)
    on = np.concatenate([c.reshape(-1, 3), np.array(faces)])
    np.testing.assert_array_equal(sb.points_in_boxes(on, boxes) >= 0, True)
    np.testing.assert_array_equal(sb.points_in_boxes(on.astype(np.float32), boxes) >= 0, True)
    # a hair outwards from each face point (two ulps of |centre| + half size, so that the step
    # survives the subtraction of the centre) is outside
    outward = []
    for box in boxes:
        for axis in range(3):
            for sgn in (-1, 1):
                p = box[:3].copy()
                half = box[3 + axis] / 2
                p[axis] += sgn * (half + 2 * np.spacing(abs(p[axis]) + half))
                outward.append(p)
    np.testing.assert_array_equal(sb.points_in_boxes(np.array(outward), boxes), -1)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_boundary_points_fast_equals_naive(dtype):
    """Points on corners, edge midpoints and face centres of rotated boxes (where rounding
    decides): the fast kernel and the numpy reference agree bit for bit."""
    rng = np.random.default_rng(3)
    boxes = random_boxes(rng, 30, spread=5.0)
    boxes[:5, 6] = [0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4]
    c = sb.box_corners(boxes)  # (M, 8, 3)
    pairs = [(i, j) for i in range(8) for j in range(i + 1, 8)]
    mids = np.stack([(c[:, i] + c[:, j]) / 2 for i, j in pairs], axis=1)  # edges, faces, centre
    pts = np.concatenate([c.reshape(-1, 3), mids.reshape(-1, 3)]).astype(dtype)
    pts = np.concatenate([pts, np.nextafter(pts, np.inf), np.nextafter(pts, -np.inf)])
    mask = sb.points_in_boxes_mask(pts, boxes)
    np.testing.assert_array_equal(mask, sb.points_in_boxes_mask_naive(pts, boxes))
    np.testing.assert_array_equal(sb.points_in_boxes(pts, boxes), sb.points_in_boxes_naive(pts, boxes))
    assert 0 < mask.sum() < mask.size


def test_points_in_boxes_empty_inputs():
    boxes = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
    none = np.zeros((0, 4), dtype=np.float32)
    pts = np.zeros((5, 3), dtype=np.float32)
    for fn in (sb.points_in_boxes, sb.points_in_boxes_naive):
        assert fn(none, boxes).shape == (0,) and fn(none, boxes).dtype == np.int64
        np.testing.assert_array_equal(fn(pts, np.zeros((0, 7))), np.full(5, -1))
    for fn in (sb.points_in_boxes_mask, sb.points_in_boxes_mask_naive):
        assert fn(none, boxes).shape == (1, 0)
        assert fn(pts, np.zeros((0, 7))).shape == (0, 5)
        assert fn(none, np.zeros((0, 7))).shape == (0, 0)


def test_points_in_boxes_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 5)
    pts = scan_points(rng, boxes, 200, 200)
    tp = torch.from_numpy(pts)
    for fn, ref in ((sb.points_in_boxes, sb.points_in_boxes_naive),
                    (sb.points_in_boxes_mask, sb.points_in_boxes_mask_naive)):
        out = fn(tp, boxes)
        assert isinstance(out, torch.Tensor) and out.device == tp.device
        np.testing.assert_array_equal(out.numpy(), ref(pts, boxes))
    assert sb.points_in_boxes(tp, torch.from_numpy(boxes)).dtype == torch.int64
    assert isinstance(sb.points_in_boxes(pts, torch.from_numpy(boxes)), np.ndarray)


def _rigid(theta, t):
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    def points(p):
        out = p.copy()
        out[:, :3] = p[:, :3] @ rot.T + t
        return out

    def boxes(b):
        out = b.copy()
        out[:, :3] = b[:, :3] @ rot.T + t
        out[:, 6] = b[:, 6] + theta
        return out

    return points, boxes


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(1, 6),
    theta=st.floats(-2 * math.pi, 2 * math.pi),
    t=st.tuples(*[st.floats(-30, 30)] * 3),
)
def test_points_in_boxes_rigid_invariance(seed, m, theta, t):
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, m, spread=3.0)
    pts = scan_points(rng, boxes, 150, 50, spread=5.0).astype(np.float64)
    # drop points within 1e-6 of a face of any box, where rounding legitimately decides
    keep = np.ones(pts.shape[0], dtype=bool)
    for box in boxes:
        local = sb.points_to_box_frame(pts, box)[:, :3]
        keep &= np.all(np.abs(np.abs(local) - box[3:6] / 2) > 1e-6, axis=1)
    pts = pts[keep]
    tp, tb = _rigid(theta, np.array(t))
    before = sb.points_in_boxes(pts, boxes)
    np.testing.assert_array_equal(sb.points_in_boxes(tp(pts), tb(boxes)), before)
    np.testing.assert_array_equal(sb.points_in_boxes_mask(tp(pts), tb(boxes)),
                                  sb.points_in_boxes_mask(pts, boxes))
    # yaw + pi describes the same solid
    flipped = boxes.copy()
    flipped[:, 6] += math.pi
    np.testing.assert_array_equal(sb.points_in_boxes(pts, flipped), before)


# ------------------------------------------------------------------------------------------
# enlargement, frames, bottom centre


def test_enlarge_boxes():
    rng = np.random.default_rng(2)
    boxes = random_boxes(rng, 20)
    big = sb.enlarge_boxes(boxes, 0.3)
    np.testing.assert_array_equal(big[:, [0, 1, 2, 6]], boxes[:, [0, 1, 2, 6]])
    np.testing.assert_allclose(big[:, 3:6], boxes[:, 3:6] + 0.6, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(sb.enlarge_boxes(boxes, 0), boxes)
    # a point 0.29 m outside a face is inside the enlarged box
    box = np.array([[0, 0, 0, 2.0, 2.0, 2.0, 0.7]])
    p = sb.points_from_box_frame(np.array([[1.29, 0, 0], [0, -1.29, 0], [0, 0, 1.29]]), box[0])
    assert np.all(sb.points_in_boxes(p, box) == -1)
    assert np.all(sb.points_in_boxes(p, sb.enlarge_boxes(box, 0.3)) == 0)
    assert sb.enlarge_boxes(np.zeros((0, 7)), 0.3).shape == (0, 7)


def test_box_frame_roundtrip_and_features():
    rng = np.random.default_rng(4)
    box = random_boxes(rng, 1)[0]
    pts = scan_points(rng, box[None], 300, 300)
    local = sb.points_to_box_frame(pts, box)
    assert local.dtype == np.float32 and local.shape == pts.shape
    np.testing.assert_array_equal(local[:, 3:], pts[:, 3:])
    back = sb.points_from_box_frame(local, box)
    np.testing.assert_allclose(back, pts, atol=1e-5)
    # float64 in -> float64 out, exact up to float64 rounding
    p64 = pts.astype(np.float64)
    back64 = sb.points_from_box_frame(sb.points_to_box_frame(p64, box), box)
    assert back64.dtype == np.float64
    np.testing.assert_allclose(back64, p64, atol=1e-12)
    # in-box in local frame == in-box of the world box
    inside_local = np.all(np.abs(sb.points_to_box_frame(p64, box)[:, :3]) <= box[3:6] / 2, axis=1)
    agree = inside_local == (sb.points_in_boxes(p64, box[None]) == 0)
    assert agree.mean() == 1.0


def test_box_frame_hand_case():
    box = np.array([1.0, 2.0, 3.0, 4.0, 2.0, 1.0, math.pi / 2])
    p = np.array([[1.0, 4.0, 3.5, 7.0]])  # 2 m ahead along the heading (+y), 0.5 m up
    np.testing.assert_allclose(sb.points_to_box_frame(p, box), [[2.0, 0.0, 0.5, 7.0]], atol=1e-12)


@pytest.mark.parametrize("cols", [7, 9])
def test_bottom_center_roundtrip(cols):
    rng = np.random.default_rng(5)
    boxes = random_boxes(rng, 30)
    if cols == 9:
        boxes = np.column_stack([boxes, rng.normal(size=(30, 2))])
    bottom = sb.boxes_to_bottom_center(boxes)
    assert bottom.shape == boxes.shape
    np.testing.assert_allclose(bottom[:, 2], boxes[:, 2] - boxes[:, 5] / 2, atol=1e-12)
    others = [i for i in range(cols) if i != 2]
    np.testing.assert_array_equal(bottom[:, others], boxes[:, others])
    np.testing.assert_allclose(sb.boxes_from_bottom_center(bottom), boxes, atol=1e-12)
    # the bottom face of the corners is at z_bottom
    np.testing.assert_allclose(sb.box_corners(boxes[:, :7])[:, :4, 2], bottom[:, 2:3].repeat(4, 1), atol=1e-12)


# ------------------------------------------------------------------------------------------
# validation and no mutation

BOX = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
PTS = np.zeros((4, 4), dtype=np.float32)

BAD = [
    (sb.box_corners, (np.zeros((2, 6)),), ValueError, r"boxes: expected shape \(\*, 7\), got \(2, 6\)"),
    (sb.box_corners, (np.zeros(7),), ValueError, r"boxes: expected shape"),
    (sb.box_corners, (np.array([[0, 0, 0, 1, 0, 1, 0.0]]),), ValueError, r"boxes: expected positive sizes"),
    (sb.box_corners, (np.array([["a"] * 7]),), TypeError, r"boxes: expected a numeric array"),
    (sb.points_in_boxes, (np.zeros((4, 2)), BOX), ValueError, r"points: expected shape \(\*, >=3\), got \(4, 2\)"),
    (sb.points_in_boxes, (np.full((4, 3), np.nan), BOX), ValueError, r"points: expected finite"),
    (sb.points_in_boxes, (PTS, np.array([[0, 0, np.inf, 1, 1, 1, 0]])), ValueError, r"boxes: expected finite"),
    (sb.points_in_boxes, (PTS, np.array([[0, 0, 0, 1, 1, -1, 0]])), ValueError, r"boxes: expected positive"),
    (sb.points_in_boxes, ({"xyz": 1}, BOX), TypeError, r"points: expected a numpy array"),
    (sb.points_in_boxes_mask, (PTS, np.zeros((1, 8))), ValueError, r"boxes: expected shape"),
    (sb.points_in_boxes_naive, (np.zeros(3), BOX), ValueError, r"points: expected shape"),
    (sb.points_in_boxes_mask_naive, (PTS, BOX[0]), ValueError, r"boxes: expected shape"),
    (sb.enlarge_boxes, (BOX, -0.1), ValueError, r"margin: expected a finite value >= 0, got -0.1"),
    (sb.enlarge_boxes, (BOX, float("nan")), ValueError, r"margin"),
    (sb.enlarge_boxes, (BOX, "0.3"), TypeError, r"margin: expected a number, got str"),
    (sb.enlarge_boxes, (BOX, np.array([0.3])), TypeError, r"margin"),
    (sb.points_to_box_frame, (PTS, BOX), ValueError, r"box: expected shape \(7,\), got \(1, 7\)"),
    (sb.points_to_box_frame, (np.zeros((3, 2)), BOX[0]), ValueError, r"points: expected shape"),
    (sb.points_from_box_frame, (np.zeros((3, 2)), BOX[0]), ValueError, r"local: expected shape"),
    (sb.points_from_box_frame, (PTS, np.array([0, 0, 0, 0, 1, 1, 0.0])), ValueError, r"box: expected positive"),
    (sb.boxes_to_bottom_center, (np.ones((2, 8)),), ValueError, r"boxes: expected shape \(M, 7\) or \(M, 9\), got \(2, 8\)"),
    (sb.boxes_from_bottom_center, (np.array([[0, 0, 0, 1, 1, 0, 0, 0, 0.0]]),), ValueError, r"boxes: expected positive"),
    (sb.boxes_from_bottom_center, (np.array([[0, 0, 0, 1, 1, 1, 0, np.nan, 0.0]]),), ValueError, r"boxes: expected finite"),
]


@pytest.mark.parametrize("fn, args, exc, match", BAD, ids=[f"{b[0].__name__}-{i}" for i, b in enumerate(BAD)])
def test_bad_input(fn, args, exc, match):
    with pytest.raises(exc, match=match):
        fn(*args)


def test_public_functions_do_not_modify_inputs():
    rng = np.random.default_rng(6)
    boxes = random_boxes(rng, 8)
    boxes9 = np.column_stack([boxes, rng.normal(size=(8, 2))])
    pts = scan_points(rng, boxes, 100, 100)
    arrays = [boxes, boxes9, pts]
    copies = [a.copy() for a in arrays]
    for a in arrays:
        a.setflags(write=False)  # an in-place write would raise
    sb.box_corners(boxes)
    sb.points_in_boxes(pts, boxes)
    sb.points_in_boxes_mask(pts, boxes)
    sb.points_in_boxes_naive(pts, boxes)
    sb.points_in_boxes_mask_naive(pts, boxes)
    sb.enlarge_boxes(boxes, 0.5)
    sb.points_from_box_frame(sb.points_to_box_frame(pts, boxes[0]), boxes[0])
    sb.boxes_from_bottom_center(sb.boxes_to_bottom_center(boxes9))
    sb.boxes_to_bottom_center(boxes)
    sb.iou_bev(boxes, boxes)
    sb.iou_3d(boxes, boxes)
    sb.iou_bev_naive(boxes, boxes)
    sb.iou_3d_naive(boxes, boxes)
    for a, c in zip(arrays, copies):
        np.testing.assert_array_equal(a, c)
    # results are fresh arrays, not views of the inputs
    out = sb.enlarge_boxes(boxes, 0.0)
    assert not np.shares_memory(out, boxes)
    assert not np.shares_memory(sb.boxes_to_bottom_center(boxes9), boxes9)
    assert not np.shares_memory(sb.points_to_box_frame(pts, boxes[0]), pts)


def test_torch_roundtrips_keep_kind():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(8)
    boxes = random_boxes(rng, 4)
    tb = torch.from_numpy(boxes)
    for fn in (sb.box_corners, sb.boxes_to_bottom_center, sb.boxes_from_bottom_center,
               lambda b: sb.enlarge_boxes(b, 0.2)):
        out = fn(tb)
        assert isinstance(out, torch.Tensor) and out.device == tb.device
        np.testing.assert_array_equal(out.numpy(), fn(boxes))
    tp = torch.from_numpy(scan_points(rng, boxes, 10, 10))
    local = sb.points_to_box_frame(tp, boxes[0])
    assert isinstance(local, torch.Tensor) and local.dtype == torch.float32
