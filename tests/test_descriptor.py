"""simfuse.descriptor: the Point-NN encoder (method.md §2.2) and the crop step (method.md §2.1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from simfuse.boxes import enlarge_boxes, points_in_boxes_mask
from simfuse.descriptor import (DescriptorConfig, EncodedCrops, encode, encode_crops, encode_crops_packed,
                                encode_naive)
from simfuse.sampling import fixed_size_indices

torch = pytest.importorskip("torch")

COS = 0.99999  # method.md §2.2: cosine to a one-at-a-time reference
CFG = DescriptorConfig()


def cosines(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


# --------------------------------------------------------------------------------------------
# point sets


def car_surface(rng, n=256, size=(4.2, 1.8, 1.5)):
    """Points on the sensor-facing faces (one side, the rear, the roof) of a car-sized box, noisy."""
    half = np.array(size) / 2
    face = rng.integers(0, 3, n)
    u = rng.uniform(-1, 1, (n, 3)) * half
    u[face == 0, 1] = -half[1]
    u[face == 1, 0] = -half[0]
    u[face == 2, 2] = half[2]
    return (u + rng.normal(0, 0.01, (n, 3))).astype(np.float32)


def shapes(rng):
    """Named (n, 3) float32 point sets, 256 points each, including degenerate ones."""
    line = np.zeros((256, 3), np.float32)
    line[:, 0] = np.linspace(-2, 2, 256)  # collinear, equally spaced: kNN ties everywhere
    line[:, 1] = 0.5 * line[:, 0]
    two = np.array([[0.3, -0.2, 0.1], [-0.5, 0.4, -0.2]], np.float32)[np.arange(256) % 2]
    return {
        "car": car_surface(rng),
        "car_far": car_surface(rng) + np.float32([30.0, -12.0, 1.0]),  # not centred
        "cube": rng.uniform(-1, 1, (256, 3)).astype(np.float32),
        "blobs": (rng.normal(0, 0.05, (256, 3)) + rng.normal(0, 1, (4, 3))[np.arange(256) % 4]).astype(np.float32),
        "identical": np.tile(np.float32([[0.7, -1.1, 0.2]]), (256, 1)),
        "two_points": two,
        "collinear": line,
        "tiny": (rng.normal(0, 1e-3, (256, 3))).astype(np.float32),
    }


@pytest.fixture(scope="module")
def sets():
    s = shapes(np.random.default_rng(7))
    return list(s), np.stack(list(s.values()))


@pytest.fixture(scope="module")
def reference(sets):
    return encode_naive(sets[1])


# --------------------------------------------------------------------------------------------
# fast paths vs the literal reference


def test_numba_matches_reference(sets, reference):
    names, pts = sets
    out = encode(pts, backend="numba")
    c = cosines(out, reference)
    assert np.all(c >= COS), dict(zip(names, c))


def test_torch_matches_reference(sets, reference):
    names, pts = sets
    out = encode(torch.from_numpy(pts), backend="torch")
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    c = cosines(out.numpy(), reference)
    assert np.all(c >= COS), dict(zip(names, c))


def test_reference_float32_vs_float64(sets, reference):
    """method.md §2.2 says float32 throughout: float32 rounding does not move the descriptor."""
    names, pts = sets
    ref64 = encode_naive(pts, dtype=np.float64)
    c = cosines(ref64, reference)
    assert np.all(c >= COS), dict(zip(names, c))


def test_small_config_matches_reference():
    cfg = DescriptorConfig(n_points=64, embed_dim=36, n_stages=3, k=10, alpha=500.0, beta=50.0)
    rng = np.random.default_rng(3)
    pts = np.stack([car_surface(rng, 64), rng.uniform(-1, 1, (64, 3)).astype(np.float32)])
    ref = encode_naive(pts, cfg)
    assert ref.shape == (2, cfg.dim) == (2, 288)
    assert np.all(cosines(encode(pts, config=cfg), ref) >= COS)
    assert np.all(cosines(encode(pts, config=cfg, backend="torch"), ref) >= COS)


def test_k_larger_than_late_stages():
    """k = 40 > 32 points at stage 4: min(k, n) neighbours."""
    cfg = DescriptorConfig(k=40)
    pts = car_surface(np.random.default_rng(5))[None]
    ref = encode_naive(pts, cfg)
    assert cosines(encode(pts, config=cfg), ref)[0] >= COS


# --------------------------------------------------------------------------------------------
# independence of batch size, order and chunking; contracts


def test_batch_independence_numba(sets):
    _, pts = sets
    one = np.concatenate([encode(pts[i:i + 1]) for i in range(len(pts))])
    perm = np.random.default_rng(0).permutation(len(pts))
    batch = encode(pts)
    shuffled = encode(pts[perm])
    big = encode(np.concatenate([pts, pts[::-1], pts]))
    assert np.all(cosines(batch, one) >= COS)
    assert np.all(cosines(shuffled, one[perm]) >= COS)
    assert np.all(cosines(big[:len(pts)], one) >= COS)
    assert np.all(cosines(big[len(pts):2 * len(pts)], one[::-1]) >= COS)


@pytest.mark.parametrize("chunk", [1, 3, 16])
def test_batch_independence_torch(sets, chunk):
    _, pts = sets
    x = torch.from_numpy(pts)
    one = torch.cat([encode(x[i:i + 1], backend="torch", _chunk=1) for i in range(len(pts))]).numpy()
    perm = np.random.default_rng(1).permutation(len(pts))
    out = encode(x[torch.from_numpy(perm)], backend="torch", _chunk=chunk).numpy()
    assert np.all(cosines(out, one[perm]) >= COS)


def test_unit_rows_dtype_shape(sets):
    _, pts = sets
    out = encode(pts)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (len(pts), 2304)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    assert encode(np.zeros((0, 256, 3), np.float32)).shape == (0, 2304)
    assert encode(torch.zeros((0, 256, 3)), backend="torch").shape == (0, 2304)


def test_float64_and_torch_inputs(sets):
    _, pts = sets
    ref = encode(pts[:2])
    out64 = encode(pts[:2].astype(np.float64))
    assert out64.dtype == np.float32 and np.all(cosines(out64, ref) >= COS)
    t = encode(torch.from_numpy(pts[:2]))  # auto on a CPU tensor: numba, tensor back
    assert isinstance(t, torch.Tensor) and t.device.type == "cpu" and t.dtype == torch.float32
    np.testing.assert_array_equal(t.numpy(), ref)
    assert isinstance(encode(pts[:2], backend="torch"), np.ndarray)
    assert isinstance(encode(torch.from_numpy(pts[:2]), backend="numba"), torch.Tensor)


def test_input_not_modified(sets):
    _, pts = sets
    copy = pts.copy()
    encode(pts)
    encode(pts, backend="torch")
    np.testing.assert_array_equal(pts, copy)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_stays_on_device(sets, reference):
    _, pts = sets
    out = encode(torch.from_numpy(pts).cuda())
    assert out.is_cuda and out.dtype == torch.float32
    assert np.all(cosines(out.cpu().numpy(), reference) >= COS)


# --------------------------------------------------------------------------------------------
# bad inputs and the config


def test_bad_points():
    good = np.zeros((2, 256, 3), np.float32)
    with pytest.raises(ValueError, match=r"points: expected shape \(B, n_points=256, 3\).*points\[None\]"):
        encode(good[0])
    with pytest.raises(ValueError, match="n_points=256"):
        encode(np.zeros((2, 128, 3), np.float32))
    with pytest.raises(ValueError, match="n_points=256"):
        encode(np.zeros((2, 256, 4), np.float32))
    bad = good.copy()
    bad[1, 3, 2] = np.nan
    for backend in ("numba", "torch"):
        with pytest.raises(ValueError, match="points: expected finite values"):
            encode(bad, backend=backend)
        with pytest.raises(ValueError, match="points: expected finite values"):
            encode(torch.from_numpy(bad), backend=backend)
    with pytest.raises(ValueError, match="backend"):
        encode(good, backend="cuda")
    with pytest.raises(TypeError, match="config"):
        encode(good, config={"k": 3})
    with pytest.raises(TypeError, match="points"):
        encode("points")


def test_config():
    assert CFG.dim == 2304
    assert DescriptorConfig(embed_dim=72).dim == 1152
    assert DescriptorConfig.from_dict(CFG.to_dict()) == CFG
    cfg = DescriptorConfig(frame="ray", alpha=500)
    assert DescriptorConfig.from_dict(cfg.to_dict()) == cfg and cfg != CFG
    assert isinstance(cfg.alpha, float)
    assert DescriptorConfig.from_dict({"k": 16}).k == 16
    with pytest.raises(ValueError, match="unknown DescriptorConfig fields"):
        DescriptorConfig.from_dict({"kk": 16})
    with pytest.raises(dataclass_frozen_error()):
        CFG.k = 3
    for kwargs, err, msg in [
        ({"embed_dim": 100}, ValueError, "multiple of 6"),
        ({"n_points": 200}, ValueError, "multiple of 2"),
        ({"k": 0}, ValueError, "config.k"),
        ({"k": 2.5}, TypeError, "config.k"),
        ({"alpha": -1.0}, ValueError, "config.alpha"),
        ({"beta": float("nan")}, ValueError, "config.beta"),
        ({"sparse_margin": -0.1}, ValueError, "config.sparse_margin"),
        ({"sparse_threshold": -1}, ValueError, "config.sparse_threshold"),
        ({"frame": "box"}, ValueError, "config.frame"),
    ]:
        with pytest.raises(err, match=msg):
            DescriptorConfig(**kwargs)


def dataclass_frozen_error():
    import dataclasses

    return dataclasses.FrozenInstanceError


# --------------------------------------------------------------------------------------------
# crops (method.md §2.1)


def make_scan(rng, boxes, n_per_box, n_clutter=2000):
    """Points inside each box (uniform in its local frame), plus clutter far away."""
    parts = []
    for b, n in zip(boxes, n_per_box):
        local = rng.uniform(-0.5, 0.5, (n, 3)) * b[3:6] * 0.98
        c, s = np.cos(b[6]), np.sin(b[6])
        world = np.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]], 1)
        parts.append(world + b[:3])
    parts.append(rng.uniform([-60, -60, -2], [60, 60, 3], (n_clutter, 3)) + [0, 0, 10])  # z >= 8: clear of boxes
    pts = np.concatenate(parts).astype(np.float32)
    feats = rng.uniform(0, 1, (len(pts), 1)).astype(np.float32)
    return np.concatenate([pts, feats], 1)


BOXES = np.array([
    [10.0, 2.0, -1.0, 4.2, 1.8, 1.5, 0.3],
    [-5.0, 8.0, -0.8, 4.5, 1.9, 1.6, -1.2],
    [20.0, -15.0, -1.0, 0.8, 0.8, 1.7, 2.0],  # sparse pedestrian
    [40.0, 40.0, -1.0, 4.0, 1.8, 1.5, 0.0],  # empty
], dtype=np.float64)


def expected_crop_descriptor(crop_xyz, box, cfg=CFG):
    """The §2.1 steps written out for one crop: centre, resample (FPS / cyclic), encode."""
    local = (crop_xyz.astype(np.float64) - box[:3]).astype(np.float32)
    idx = fixed_size_indices(local, np.array([0, len(local)]), cfg.n_points)[0]
    return encode(local[idx][None], config=cfg)[0]


def test_encode_crops_basic():
    rng = np.random.default_rng(11)
    pts = make_scan(rng, BOXES, [900, 300, 12, 0])
    res = encode_crops(pts, BOXES)
    assert isinstance(res, EncodedCrops)
    assert res.descriptors.shape == (4, 2304) and res.descriptors.dtype == np.float32
    np.testing.assert_array_equal(res.valid, [True, True, True, False])
    assert res.n_points.dtype == np.int64 and res.n_points[0] == 900 and res.n_points[1] == 300
    assert np.all(res.descriptors[3] == 0) and res.n_points[3] == 0
    np.testing.assert_allclose(np.linalg.norm(res.descriptors[:3], axis=1), 1.0, atol=1e-5)
    for j, rows in ((0, slice(0, 900)), (1, slice(900, 1200))):
        want = expected_crop_descriptor(pts[rows, :3], BOXES[j])
        assert cosines(res.descriptors[j:j + 1], want[None])[0] >= COS
    # no boxes, no points
    empty = encode_crops(pts, np.zeros((0, 7)))
    assert empty.descriptors.shape == (0, 2304) and empty.valid.shape == (0,)
    none = encode_crops(np.zeros((0, 4), np.float32), BOXES)
    assert not none.valid.any() and np.all(none.descriptors == 0)


def test_sparse_crop_uses_enlarged_box():
    rng = np.random.default_rng(12)
    box = np.array([[5.0, -3.0, 0.0, 2.0, 1.0, 1.0, 0.7]])
    inside = make_scan(rng, box, [20], n_clutter=0)
    # 30 points in the 0.3 m shell around the box (inside the enlarged box, outside the box)
    shell_box = box.copy()
    shell_box[0, 3:6] += 0.5
    shell = make_scan(rng, shell_box, [400], n_clutter=0)
    in_box = points_in_boxes_mask(shell, box)[0]
    in_big = points_in_boxes_mask(shell, enlarge_boxes(box, 0.3))[0]
    shell = shell[~in_box & in_big][:30]
    assert len(shell) == 30
    pts = np.concatenate([shell[:15], inside, shell[15:]])
    res = encode_crops(pts, box)
    assert res.valid[0] and res.n_points[0] == 50
    want = expected_crop_descriptor(pts[:, :3], box[0])  # all 50 points, scan order
    assert cosines(res.descriptors, want[None])[0] >= COS
    not_sparse = encode_crops(pts, box, config=DescriptorConfig(sparse_threshold=20))
    assert not_sparse.n_points[0] == 20
    want20 = expected_crop_descriptor(inside[:, :3], box[0])
    assert cosines(not_sparse.descriptors, want20[None])[0] >= COS
    assert cosines(not_sparse.descriptors, res.descriptors)[0] < 0.999  # the enlargement matters


def test_packed_matches_scan():
    rng = np.random.default_rng(13)
    pts = make_scan(rng, BOXES, [700, 250, 15, 0])
    cand = points_in_boxes_mask(pts, enlarge_boxes(BOXES, 0.3))  # a superset of every crop
    packed = np.concatenate([pts[m] for m in cand])
    offsets = np.concatenate([[0], np.cumsum(cand.sum(1))])
    a = encode_crops(pts, BOXES)
    b = encode_crops_packed(packed, offsets, BOXES)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.n_points, b.n_points)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    # packed candidates limited to the box itself: the sparse crop cannot grow
    inbox = points_in_boxes_mask(pts, BOXES)
    c = encode_crops_packed(np.concatenate([pts[m] for m in inbox]),
                            np.concatenate([[0], np.cumsum(inbox.sum(1))]), BOXES)
    np.testing.assert_array_equal(c.n_points, inbox.sum(1))
    with pytest.raises(ValueError, match="offsets"):
        encode_crops_packed(packed, offsets[:-1], BOXES)
    with pytest.raises(ValueError, match="offsets"):
        encode_crops_packed(packed, offsets[::-1], BOXES)


def test_crops_torch_roundtrip():
    rng = np.random.default_rng(14)
    pts = make_scan(rng, BOXES[:2], [300, 40], n_clutter=100)
    a = encode_crops(pts, BOXES[:2])
    t = encode_crops(torch.from_numpy(pts), torch.from_numpy(BOXES[:2]))
    assert isinstance(t.descriptors, torch.Tensor) and t.valid.dtype == torch.bool
    np.testing.assert_array_equal(t.descriptors.numpy(), a.descriptors)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(-4000, 4000), st.integers(-4000, 4000), st.integers(-200, 200),
       st.floats(-np.pi, np.pi), st.integers(0, 2**16))
def test_translation_invariance(tx, ty, tz, yaw, seed):
    """Moving points and box together leaves the box_center descriptor unchanged. Coordinates on a
    1/64 m grid and translations by multiples of 1/16 m keep every sum exact in float32."""
    rng = np.random.default_rng(seed)
    box = np.array([[3.0, -2.0, 0.5, 4.0, 2.0, 1.5, yaw]])
    pts = np.round(make_scan(rng, box, [300], n_clutter=200)[:, :3] * 64) / 64
    t = np.array([tx, ty, tz]) / 16.0
    moved = box.copy()
    moved[0, :3] += t
    a = encode_crops(pts.astype(np.float32), box)
    b = encode_crops((pts + t).astype(np.float32), moved)
    assert a.n_points[0] == b.n_points[0]
    assert cosines(a.descriptors, b.descriptors)[0] >= COS


def test_ray_frame_rotation_invariance():
    """frame="ray": rotating the whole scene by 90 degrees about the sensor's z axis leaves the
    descriptor unchanged (the crop is seen along its ray); box_center does not have this property."""
    rng = np.random.default_rng(15)
    box = np.array([[12.0, 5.0, -1.0, 4.2, 1.8, 1.5, 0.4]])
    pts = make_scan(rng, box, [500], n_clutter=300)
    rot_pts = pts.copy()
    rot_pts[:, 0], rot_pts[:, 1] = -pts[:, 1], pts[:, 0]
    rot_box = box.copy()
    rot_box[0, 0], rot_box[0, 1], rot_box[0, 6] = -box[0, 1], box[0, 0], box[0, 6] + np.pi / 2
    ray = DescriptorConfig(frame="ray")
    a = encode_crops(pts, box, config=ray)
    b = encode_crops(rot_pts, rot_box, config=ray)
    assert cosines(a.descriptors, b.descriptors)[0] >= COS
    c = encode_crops(pts, box)
    d = encode_crops(rot_pts, rot_box)
    assert cosines(c.descriptors, d.descriptors)[0] < 0.999
    # an origin straight behind the box along -x: azimuth 0, so "ray" is "box_center"
    o = encode_crops(pts, box, origin=[box[0, 0] - 30.0, box[0, 1], 2.0], config=ray)
    np.testing.assert_array_equal(o.descriptors, c.descriptors)
    # per-box origins in the packed form
    inbox = pts[points_in_boxes_mask(pts, box)[0]]
    p = encode_crops_packed(inbox, [0, len(inbox)], box, origin=np.array([[box[0, 0] - 30.0, box[0, 1], 2.0]]),
                            config=ray)
    np.testing.assert_array_equal(p.descriptors, c.descriptors)


def test_crops_bad_inputs():
    pts = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match="boxes"):
        encode_crops(pts, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="boxes"):
        encode_crops(pts, np.array([[0, 0, 0, 0, 1, 1, 0.0]]))
    with pytest.raises(ValueError, match="points"):
        encode_crops(np.zeros((10, 2), np.float32), BOXES)
    with pytest.raises(ValueError, match="origin"):
        encode_crops(pts, BOXES, origin=[0, 0])
    with pytest.raises(ValueError, match="origin"):
        encode_crops_packed(pts, [0, 10], BOXES[:1], origin=np.zeros((2, 3)))
    bad = pts.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="points: expected finite"):
        encode_crops(bad, BOXES)


@pytest.mark.parametrize("kind", ["random", "grid", "duplicates"])
def test_knn_kernel_matches_stable_sort(kind):
    """The kernel's kNN equals the first k of a stable sort by float32 squared distance."""
    from simfuse.descriptor._kernels import _knn

    rng = np.random.default_rng({"random": 0, "grid": 1, "duplicates": 2}[kind])
    if kind == "random":
        xyz = rng.normal(size=(256, 3)).astype(np.float32)
    elif kind == "grid":  # many exactly equal distances
        xyz = rng.integers(-3, 4, (256, 3)).astype(np.float32)
    else:
        xyz = rng.normal(size=(20, 3)).astype(np.float32)[np.arange(256) % 20]
    ctr = rng.choice(256, 128, replace=False)
    for kk in (24, 1, 7, 256):
        nb = np.empty((128, kk), np.int64)
        _knn(xyz[:, 0].copy(), xyz[:, 1].copy(), xyz[:, 2].copy(), ctr, kk, nb, np.empty(256, np.float32))
        diff = xyz[ctr][:, None, :] - xyz[None, :, :]
        d = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
        want = np.sort(np.argsort(d, axis=1, kind="stable")[:, :kk], axis=1)
        np.testing.assert_array_equal(np.sort(nb, axis=1), want)


def test_polynomial_sincos_and_gelu():
    """The kernel's sin/cos and exact-erf GELU polynomials against numpy/math in float64."""
    import math

    import numba

    from simfuse.descriptor._math import _gelu, _sincos_table

    rng = np.random.default_rng(4)
    u = np.concatenate([rng.uniform(-1, 1, 3000), rng.uniform(-1e4, 1e4, 3000), [0.0, np.pi / 4, -np.pi / 2]])
    kappa = np.array([1.0, 0.37, 3.1])
    xs = u.astype(np.float32)
    s_tab = np.empty((len(u), 9), np.float32)
    c_tab = np.empty((len(u), 9), np.float32)
    _sincos_table(xs, xs, xs, kappa, s_tab, c_tab)
    a = xs.astype(np.float64)[:, None] * kappa[None, :]
    assert np.abs(s_tab[:, :3] - np.sin(a)).max() < 3e-7
    assert np.abs(c_tab[:, 6:] - np.cos(a)).max() < 3e-7

    gelu = numba.njit(lambda v: np.array([_gelu(t) for t in v]))
    x = np.concatenate([np.linspace(-12, 12, 4001), rng.normal(0, 3, 2000)]).astype(np.float32)
    want = np.array([0.5 * t * (1 + math.erf(t / math.sqrt(2))) for t in x.astype(np.float64)])
    assert np.all(np.abs(gelu(x) - want) <= 1e-6 * np.maximum(1, np.abs(want)))


@pytest.mark.parametrize("frame", ["ray", "box_center"])
def test_encode_scans_equals_encode_crops_per_scan(frame):
    """repair_frames encodes a chunk's scans in one call (docs/decisions.md D-11.14): every row is,
    bit for bit, the row encode_crops gives for its own scan — dense, sparse (enlarged crop) and
    empty boxes, a scan without boxes, different origins."""
    from simfuse.descriptor import _encode_scans

    cfg = DescriptorConfig(n_points=32, embed_dim=12, n_stages=2, k=4, sparse_threshold=6, frame=frame)
    rng = np.random.default_rng(11)
    scans = []
    for s in range(5):
        n_boxes = 0 if s == 2 else int(rng.integers(1, 5))
        boxes = np.c_[rng.uniform(-8, 8, (n_boxes, 2)), rng.uniform(-1, 0, n_boxes), rng.uniform(1, 4, (n_boxes, 3)),
                      rng.uniform(-3, 3, n_boxes)]
        parts = [rng.uniform(-0.5, 0.5, (int(rng.choice([0, 4, 60, 300])), 3)) * b[3:6] + b[:3] for b in boxes]
        parts.append(rng.uniform(-10, 10, (200, 3)))
        xyz = np.concatenate(parts)
        pts = np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)
        scans.append((pts, boxes, rng.uniform(-2, 2, 3)))
    got = _encode_scans(scans, cfg)
    want = [encode_crops(p, b, origin=o, config=cfg) for p, b, o in scans]
    for name in EncodedCrops._fields:
        assert np.array_equal(getattr(got, name), np.concatenate([getattr(w, name) for w in want])), name
    assert got.valid.sum() >= 5 and (~got.valid).sum() >= 1  # encoded and empty crops were both compared
    assert _encode_scans([], cfg).descriptors.shape == (0, cfg.dim)
