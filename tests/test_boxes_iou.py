"""simfuse.boxes.iou_bev / iou_3d: shapely as the independent oracle, hand cases, properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from simfuse import boxes as sb

shapely = pytest.importorskip("shapely")
from shapely.geometry import Polygon  # noqa: E402

ATOL = 1e-5


def _poly(box):
    c, s = math.cos(box[6]), math.sin(box[6])
    hx, hy = box[3] / 2, box[4] / 2
    return Polygon([(box[0] + u * c - v * s, box[1] + u * s + v * c)
                    for u, v in ((hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy))])


def shapely_iou(a, b, three_d=False):
    """Pairwise (len(a), len(b)) IoU computed with shapely polygons."""
    out = np.zeros((len(a), len(b)))
    pa = [_poly(x) for x in a]
    pb = [_poly(x) for x in b]
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            inter = pa[i].intersection(pb[j]).area
            if three_d:
                dz = min(x[2] + x[5] / 2, y[2] + y[5] / 2) - max(x[2] - x[5] / 2, y[2] - y[5] / 2)
                inter *= max(dz, 0.0)
                union = x[3] * x[4] * x[5] + y[3] * y[4] * y[5] - inter
            else:
                union = x[3] * x[4] + y[3] * y[4] - inter
            out[i, j] = inter / union
    return out


def clustered_boxes(rng, m, spread=3.0, size=(0.3, 5.0), offset=0.0):
    return np.column_stack([
        rng.uniform(-spread, spread, (m, 2)) + offset, rng.uniform(-1, 1, m),
        rng.uniform(*size, (m, 3)), rng.uniform(-math.pi, math.pi, m),
    ])


def degenerate_pairs(rng, n):
    """(a, b) pairs of near-degenerate configurations, ``n`` of each kind."""
    base = clustered_boxes(rng, 6 * n, spread=30.0)
    a = base.copy()
    b = base.copy()
    k = np.arange(6 * n) // n
    c, s = np.cos(a[:, 6]), np.sin(a[:, 6])
    # 0: nearly parallel edges: tiny yaw difference, small shift
    sel = k == 0
    b[sel, 6] += rng.choice([-1, 1], sel.sum()) * 10.0 ** rng.uniform(-12, -4, sel.sum())
    b[sel, :2] += rng.normal(0, 0.3, (sel.sum(), 2))
    # 1: shared edge: b placed against a's front face, same yaw, sliding sideways
    sel = k == 1
    along = (a[sel, 3] + b[sel, 3]) / 2
    side = rng.uniform(-1, 1, sel.sum()) * a[sel, 4]
    b[sel, 0] = a[sel, 0] + along * c[sel] - side * s[sel]
    b[sel, 1] = a[sel, 1] + along * s[sel] + side * c[sel]
    # 2: b inside a (smaller, arbitrary yaw, near the centre)
    sel = k == 2
    b[sel, 3:5] = a[sel, 3:5].min(axis=1, keepdims=True) * rng.uniform(0.05, 0.6, (sel.sum(), 1))
    b[sel, 6] = rng.uniform(-math.pi, math.pi, sel.sum())
    b[sel, :2] += rng.uniform(-0.1, 0.1, (sel.sum(), 2)) * a[sel, 3:5].min(axis=1, keepdims=True)
    # 3: tiny boxes (mm to cm) close to each other
    sel = k == 3
    a[sel, 3:6] = rng.uniform(1e-3, 2e-2, (sel.sum(), 3))
    b[sel, 3:6] = rng.uniform(1e-3, 2e-2, (sel.sum(), 3))
    b[sel, :2] = a[sel, :2] + rng.uniform(-1e-2, 1e-2, (sel.sum(), 2))
    b[sel, 6] = rng.uniform(-math.pi, math.pi, sel.sum())
    # 4: same box, yaw rotated by a multiple of pi/2 (and rounded), shifted a little
    sel = k == 4
    b[sel, 6] += rng.integers(-4, 5, sel.sum()) * (math.pi / 2)
    b[sel, :2] += rng.choice([0.0, 1e-9, 0.1], (sel.sum(), 2))
    # 5: far apart boxes with coincident corners (corner touching) or exact copies
    sel = k == 5
    half = sel.sum() // 2
    idx = np.nonzero(sel)[0]
    b[idx[:half], 0] = a[idx[:half], 0] + (a[idx[:half], 3] + b[idx[:half], 3]) / 2 * c[idx[:half]] \
        - (a[idx[:half], 4] + b[idx[:half], 4]) / 2 * s[idx[:half]]
    b[idx[:half], 1] = a[idx[:half], 1] + (a[idx[:half], 3] + b[idx[:half], 3]) / 2 * s[idx[:half]] \
        + (a[idx[:half], 4] + b[idx[:half], 4]) / 2 * c[idx[:half]]
    return a, b


def pairwise(fn, a, b):
    """Element-wise IoU of row pairs (from the diagonal of the full matrix)."""
    return np.diagonal(fn(a, b)).copy()


# ------------------------------------------------------------------------------------------
# oracle


@pytest.mark.parametrize("seed", range(3))
def test_iou_matrix_against_shapely(seed):
    rng = np.random.default_rng(seed)
    off = rng.uniform(-60, 60, 2)  # away from the origin, same neighbourhood for a and b
    a = clustered_boxes(rng, 40, offset=off)
    b = clustered_boxes(rng, 50, offset=off)
    np.testing.assert_allclose(sb.iou_bev(a, b), shapely_iou(a, b), atol=ATOL, rtol=0)
    np.testing.assert_allclose(sb.iou_3d(a, b), shapely_iou(a, b, True), atol=ATOL, rtol=0)
    assert (shapely_iou(a, b) > 0).mean() > 0.3  # the test sees many overlaps


def test_iou_random_pairs_against_shapely():
    rng = np.random.default_rng(10)
    a = clustered_boxes(rng, 3000, spread=50.0)
    b = a.copy()
    b[:, :2] += rng.normal(0, 1.5, (3000, 2))
    b[:, 3:6] *= rng.uniform(0.5, 2.0, (3000, 3))
    b[:, 6] = rng.uniform(-math.pi, math.pi, 3000)
    ref = np.array([shapely_iou(x[None], y[None])[0, 0] for x, y in zip(a, b)])
    ref3 = np.array([shapely_iou(x[None], y[None], True)[0, 0] for x, y in zip(a, b)])
    got = np.array([sb.iou_bev(x[None], y[None])[0, 0] for x, y in zip(a, b)])
    got3 = np.array([sb.iou_3d(x[None], y[None])[0, 0] for x, y in zip(a, b)])
    assert (ref > 0).mean() > 0.5
    np.testing.assert_allclose(got, ref, atol=ATOL, rtol=0)
    np.testing.assert_allclose(got3, ref3, atol=ATOL, rtol=0)


def test_iou_degenerate_pairs_against_shapely():
    rng = np.random.default_rng(11)
    a, b = degenerate_pairs(rng, 300)
    ref = np.array([shapely_iou(x[None], y[None])[0, 0] for x, y in zip(a, b)])
    ref3 = np.array([shapely_iou(x[None], y[None], True)[0, 0] for x, y in zip(a, b)])
    got = np.array([sb.iou_bev(x[None], y[None])[0, 0] for x, y in zip(a, b)])
    got3 = np.array([sb.iou_3d(x[None], y[None])[0, 0] for x, y in zip(a, b)])
    np.testing.assert_allclose(got, ref, atol=ATOL, rtol=0)
    np.testing.assert_allclose(got3, ref3, atol=ATOL, rtol=0)
    # the naive reference agrees too (subset: it is slow)
    np.testing.assert_allclose(
        [sb.iou_bev_naive(x[None], y[None])[0, 0] for x, y in zip(a[::7], b[::7])], ref[::7], atol=ATOL, rtol=0)


@pytest.mark.parametrize("seed", range(2))
def test_fast_equals_naive(seed):
    rng = np.random.default_rng(20 + seed)
    a = clustered_boxes(rng, 30)
    b = clustered_boxes(rng, 25)
    np.testing.assert_allclose(sb.iou_bev(a, b), sb.iou_bev_naive(a, b), atol=1e-9, rtol=0)
    np.testing.assert_allclose(sb.iou_3d(a, b), sb.iou_3d_naive(a, b), atol=1e-9, rtol=0)


# ------------------------------------------------------------------------------------------
# hand cases


@pytest.mark.parametrize("fn", [sb.iou_bev, sb.iou_bev_naive, sb.iou_3d, sb.iou_3d_naive])
def test_hand_cases(fn):
    box = np.array([[1.5, -2.0, 0.5, 4.0, 2.0, 1.5, 0.3]])

    def moved(**kw):
        b = box.copy()
        for k, v in kw.items():
            b[0, "x y z dx dy dz yaw".split().index(k)] = v
        return b

    assert fn(box, box)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert fn(box, moved(x=20.0))[0, 0] == 0.0  # disjoint
    # touching: shared edge (front face of box against the back face of a copy)
    c, s = math.cos(0.3), math.sin(0.3)
    assert fn(box, moved(x=1.5 + 4.0 * c, y=-2.0 + 4.0 * s))[0, 0] == pytest.approx(0.0, abs=1e-9)
    # yaw and yaw + pi (and -pi, + 2 pi) describe the same box
    for yaw in (0.3 + math.pi, 0.3 - math.pi, 0.3 + 2 * math.pi):
        assert fn(box, moved(yaw=yaw))[0, 0] == pytest.approx(1.0, abs=1e-12)
    # a square rotated by 90 degrees is itself
    sq = moved(dx=2.0, dy=2.0)
    assert fn(sq, moved(dx=2.0, dy=2.0, yaw=0.3 + math.pi / 2))[0, 0] == pytest.approx(1.0, abs=1e-12)
    # a 4 x 2 rectangle rotated 90 degrees about its centre: overlap 2 x 2 = 4, union 8 + 8 - 4
    assert fn(box, moved(yaw=0.3 + math.pi / 2))[0, 0] == pytest.approx(4.0 / 12.0, abs=1e-12)
    # a unit square and itself rotated 45 degrees: a regular octagon, IoU = 1/sqrt(2)
    unit = moved(dx=1.0, dy=1.0)
    assert fn(unit, moved(dx=1.0, dy=1.0, yaw=0.3 + math.pi / 4))[0, 0] == pytest.approx(2 ** -0.5, abs=1e-12)
    # one box inside another (same yaw): IoU = area (volume) ratio
    inner = moved(dx=2.0, dy=1.0, dz=0.75 if fn in (sb.iou_3d, sb.iou_3d_naive) else 1.5)
    expect = (2.0 * 1.0 * 0.75) / (4.0 * 2.0 * 1.5) if fn in (sb.iou_3d, sb.iou_3d_naive) else 0.25
    assert fn(box, inner)[0, 0] == pytest.approx(expect, abs=1e-12)


def test_3d_z_hand_cases():
    a = np.array([[0, 0, 0.0, 2, 2, 2, 0.0]])
    b = a.copy()
    b[0, 2] = 1.0  # half the height overlaps: 4 / (8 + 8 - 4)
    assert sb.iou_3d(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    assert sb.iou_bev(a, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    b[0, 2] = 2.0  # touching faces in z
    assert sb.iou_3d(a, b)[0, 0] == 0.0
    b[0, 2] = 5.0
    assert sb.iou_3d(a, b)[0, 0] == 0.0 and sb.iou_3d_naive(a, b)[0, 0] == 0.0


def test_empty_and_shapes():
    a = clustered_boxes(np.random.default_rng(0), 3)
    for fn in (sb.iou_bev, sb.iou_3d, sb.iou_bev_naive, sb.iou_3d_naive):
        assert fn(a, np.zeros((0, 7))).shape == (3, 0)
        assert fn(np.zeros((0, 7)), a).shape == (0, 3)
        out = fn(a, a[:2])
        assert out.shape == (3, 2) and out.dtype == np.float64


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    a = clustered_boxes(np.random.default_rng(1), 4)
    out = sb.iou_bev(torch.from_numpy(a), a)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    np.testing.assert_array_equal(out.numpy(), sb.iou_bev(a, a))
    assert isinstance(sb.iou_3d(torch.from_numpy(a).float(), torch.from_numpy(a)), torch.Tensor)


@pytest.mark.parametrize("fn", [sb.iou_bev, sb.iou_3d, sb.iou_bev_naive, sb.iou_3d_naive])
def test_bad_input(fn):
    ok = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
    with pytest.raises(ValueError, match=r"a: expected shape \(\*, 7\), got \(1, 6\)"):
        fn(ok[:, :6], ok)
    with pytest.raises(ValueError, match=r"b: expected shape \(\*, 7\), got \(7,\)"):
        fn(ok, ok[0])
    with pytest.raises(ValueError, match=r"b: expected finite"):
        fn(ok, np.array([[0, np.nan, 0, 1, 1, 1, 0.0]]))
    with pytest.raises(ValueError, match=r"a: expected positive sizes"):
        fn(np.array([[0, 0, 0, 1, 0, 1, 0.0]]), ok)
    with pytest.raises(TypeError, match=r"b: expected"):
        fn(ok, object())


# ------------------------------------------------------------------------------------------
# properties

box_st = st.tuples(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-2, 2),
    st.floats(0.05, 6), st.floats(0.05, 6), st.floats(0.05, 3), st.floats(-4, 4),
)
boxes_st = st.lists(box_st, min_size=1, max_size=6).map(lambda r: np.array(r, dtype=np.float64))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(a=boxes_st, b=boxes_st)
def test_iou_properties(a, b):
    bev, iou3 = sb.iou_bev(a, b), sb.iou_3d(a, b)
    for m in (bev, iou3):
        assert np.all((m >= 0) & (m <= 1))
    # symmetric
    np.testing.assert_allclose(sb.iou_bev(b, a), bev.T, atol=1e-12)
    np.testing.assert_allclose(sb.iou_3d(b, a), iou3.T, atol=1e-12)
    # a box with itself
    np.testing.assert_allclose(np.diagonal(sb.iou_bev(a, a)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.diagonal(sb.iou_3d(a, a)), 1.0, atol=1e-12)
    # inter <= min(V_a, V_b) and z-overlap <= min(dz_a, dz_b) give iou_3d <= iou_bev for any z
    assert np.all(iou3 <= bev + 1e-12)
    # equality when both boxes span the same z-range
    same_z = b.copy()
    same_z[:, 2], same_z[:, 5] = a[0, 2], a[0, 5]
    np.testing.assert_allclose(sb.iou_3d(a[:1], same_z), sb.iou_bev(a[:1], same_z), atol=1e-12)
    # inter <= min area: IoU <= min(A, B) / max(A, B)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    ratio = np.minimum.outer(area_a, area_b) / np.maximum.outer(area_a, area_b)
    assert np.all(bev <= ratio + 1e-12)
    # yaw + pi and the (dx, dy, yaw + pi/2) description are the same rectangles
    flip = b.copy()
    flip[:, 6] += math.pi
    np.testing.assert_allclose(sb.iou_bev(a, flip), bev, atol=1e-9)
    swap = b.copy()
    swap[:, 3], swap[:, 4], swap[:, 6] = b[:, 4], b[:, 3], b[:, 6] + math.pi / 2
    np.testing.assert_allclose(sb.iou_3d(a, swap), iou3, atol=1e-9)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    a=boxes_st, b=boxes_st,
    theta=st.floats(-2 * math.pi, 2 * math.pi),
    t=st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-10, 10)),
    scale=st.floats(0.01, 100),
)
def test_iou_rigid_and_scale_invariance(a, b, theta, t, scale):
    def move(x):
        c, s = math.cos(theta), math.sin(theta)
        y = x.copy()
        y[:, 0] = c * x[:, 0] - s * x[:, 1] + t[0]
        y[:, 1] = s * x[:, 0] + c * x[:, 1] + t[1]
        y[:, 2] = x[:, 2] + t[2]
        y[:, 6] = x[:, 6] + theta
        return y

    for fn in (sb.iou_bev, sb.iou_3d):
        ref = fn(a, b)
        np.testing.assert_allclose(fn(move(a), move(b)), ref, atol=1e-9)
        sa, sb_ = a.copy(), b.copy()
        sa[:, :6] *= scale
        sb_[:, :6] *= scale
        np.testing.assert_allclose(fn(sa, sb_), ref, atol=1e-9)
