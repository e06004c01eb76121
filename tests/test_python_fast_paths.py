"""The cheaper Python paths of the verified repair (issue 11 "Cost", docs/decisions.md D-11.19)
against the code they replaced, bit for bit: each helper on seeded random and hand-made cases, and
a seeded verified refresh run once on the new paths and once with every one of them swapped back
for the old code (np.median, the validating public functions, the rebuilt grids, np.stack)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import simfuse.boxes as B
import simfuse.simulation as S
import simfuse.simulation._pose as SS
import simfuse.simulation._viewpoint as SV
from simfuse import _rays as R
from simfuse import _validation as V
from simfuse.boxes import _box_corners, _points_in_boxes_mask_checked, box_corners, points_in_boxes_mask
from simfuse.gate import BUILTIN_THRESHOLDS, VerifiedGate
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.gate import _verified as G
from simfuse.gate import _register as REG
from simfuse.gate import _verify as VER
from simfuse.repair import ClearReplacement, Frame, RepairConfig, repair_frames


# ----------------------------------------------------------------- the code before D-11.19
def _old_window(rays, box):
    c, s = np.cos(box[6]), np.sin(box[6])
    hx, hy = box[3] / 2.0, box[4] / 2.0
    corners = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
    xy = box[:2] + corners @ np.array([[c, s], [-s, c]]) - rays.origin[:2]
    if np.all(np.abs(box[:2] - rays.origin[:2]) <= np.hypot(hx, hy)):
        return np.arange(rays.azimuth.size)
    centre = np.arctan2(box[1] - rays.origin[1], box[0] - rays.origin[0])
    rel = np.mod(np.arctan2(xy[:, 1], xy[:, 0]) - centre + np.pi, 2 * np.pi) - np.pi
    lo, hi = centre + rel.min() - 1e-6, centre + rel.max() + 1e-6
    out = []
    for a, b in ((lo, hi), (lo - 2 * np.pi, hi - 2 * np.pi), (lo + 2 * np.pi, hi + 2 * np.pi)):
        i0, i1 = np.searchsorted(rays.azimuth, [a, b])
        if i1 > i0:
            out.append(np.arange(i0, i1))
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def _old_surface_tolerance(xyz, neighbours, lo, hi):
    if xyz.shape[0] < 2:
        return float(lo)
    from simfuse._rays_kernels import _kth_distance_kernel

    k = min(int(neighbours) + 1, xyz.shape[0])
    d = _kth_distance_kernel(np.ascontiguousarray(np.asarray(xyz, np.float64)[:, :3]), k, 3.0 * float(hi))
    return float(np.clip(np.median(d), lo, hi))


def _old_shifts(search):
    g = np.arange(-search, search + 1e-9, REG._COARSE)
    coarse = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    f = np.arange(-2, 3) * REG._FINE
    fine = np.stack(np.meshgrid(f, f, indexing="ij"), -1).reshape(-1, 2)
    return coarse, fine


def _old_to_box_frame(xyz, box):
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    d = np.asarray(xyz, np.float64)[:, :3] - np.asarray(box[:3], np.float64)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def _old_from_box_frame(local, box):
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    loc = np.asarray(local, np.float64)
    return np.stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1], loc[:, 2]], axis=1) + \
        np.asarray(box[:3], np.float64)


def _old_direction_search(points, origin, tol, k):
    pv = np.asarray(points, np.float64)[:, :3] - origin
    pr = np.linalg.norm(pv, axis=1)
    pd = pv / np.maximum(pr, 1e-9)[:, None]
    kq = min(int(k), points.shape[0])
    ang = np.arcsin(min(1.0, tol / max(float(pr.min()), tol)))
    bound = 2.0 * np.sin(min(np.pi / 2, ang) / 2.0) * 1.0001 + 1e-12
    return pv, pd, kq, float(bound)


def _old_scan_rays_indexed(points, origin):
    from simfuse._rays_kernels import _ray_gather_kernel, _ray_vectors_kernel

    o = np.ascontiguousarray(origin, np.float64)
    xyz = np.asarray(points)[:, :3]
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    v, rng = _ray_vectors_kernel(xyz, o)
    ok = np.nonzero(rng > 1e-9)[0]
    vk = v[ok]
    az = np.arctan2(vk[:, 1], vk[:, 0])
    order = np.argsort(az, kind="stable")
    src = ok[order].astype(np.int64)
    dirs, ranges = _ray_gather_kernel(v, rng, src)
    return R.ScanRays(dirs, ranges, az[order], np.ones(order.size, bool), o), src


def _old_dtype_kinds(dt):
    return (not (dt == object or not (np.issubdtype(dt, np.number) or dt == np.bool_)),
            np.issubdtype(dt, np.floating), np.issubdtype(dt, np.integer) or dt == np.bool_)


def _np_median(a, axis=None):
    return np.median(a, axis=axis)


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _boxes(rng, m, spread=30.0):
    return np.c_[rng.uniform(-spread, spread, (m, 2)), rng.uniform(-2, 1, m), rng.uniform(0.5, 6, (m, 3)),
                 rng.uniform(-4, 4, m)]


# ------------------------------------------------------------------------------ helpers
def test_wrap1_equals_wrap_angle():
    rng = np.random.default_rng(0)
    vals = np.r_[rng.uniform(-30, 30, 5000), np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, -2 * np.pi, 0.0, -0.0,
                 np.nextafter(np.pi, 0), np.nextafter(np.pi, 4), np.nextafter(-np.pi, 0), np.nextafter(-np.pi, -4),
                 1e-300, -1e-300, 1e6 + 0.1]
    for v in vals:
        got, want = SV._wrap1(v), float(S.wrap_angle(v))
        assert isinstance(got, float)
        assert math.copysign(1, got) == math.copysign(1, want) and got == want, v
    assert SV._wrap1(-np.pi) == np.pi


def test_dtype_kinds_equal_issubdtype():
    for t in (np.bool_, np.int8, np.int64, np.uint16, np.float16, np.float32, np.float64, np.longdouble,
              np.complex128, np.timedelta64, np.datetime64, object, "S3", "U2", [("a", "f4")], ">f8"):
        dt = np.dtype(t)
        assert V._dtype_kinds(dt) == tuple(bool(v) for v in _old_dtype_kinds(dt)), dt
        assert V._dtype_kinds(dt) == tuple(bool(v) for v in _old_dtype_kinds(dt))  # the cached answer too
    with pytest.raises(TypeError, match="numeric"):
        V.check_array(np.array(["a"]), "x")
    with pytest.raises(TypeError, match="integer"):
        V.check_array(np.array([1.5]), "x", kind="int")
    with pytest.raises(ValueError, match="finite"):
        V.check_array(np.array([1.0, np.nan]), "x")


@pytest.mark.parametrize("seed", range(4))
def test_unchecked_in_box_mask_and_corners_equal_the_public_ones(seed):
    rng = np.random.default_rng(seed)
    boxes = _boxes(rng, int(rng.integers(0, 9)), spread=5.0)
    pts = np.c_[rng.uniform(-8, 8, (3000, 2)), rng.uniform(-3, 2, 3000), rng.uniform(0, 1, 3000)]
    if boxes.shape[0]:  # points exactly on a face: the closed in-box test
        pts[:8, :3] = boxes[0, :3] + np.r_[boxes[0, 3] / 2, 0, 0]
    for p in (pts.astype(np.float32), pts):
        _same(_points_in_boxes_mask_checked(p, boxes), points_in_boxes_mask(p, boxes))
        _same(B._points_in_boxes_checked(p, boxes), B.points_in_boxes(p, boxes))
    assert _points_in_boxes_mask_checked(pts[:0].astype(np.float32), boxes).shape == (boxes.shape[0], 0)
    _same(_box_corners(boxes), box_corners(boxes))
    for b in boxes:
        _same(SV._box_angular_extent(_box_corners(b[None])[0], b, b[:3], np.zeros(3)),
              S.box_angular_extent(b, b[:3], np.zeros(3)))


@pytest.mark.parametrize("seed", range(6))
def test_window_equals_the_old_code(seed):
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(-40, 40, (5000, 3)), rng.uniform(0, 1, 5000)].astype(np.float32)
    rays = R.scan_rays(pts, rng.uniform(-1, 1, 3))
    boxes = _boxes(rng, 60)
    boxes[:10, 1] = rng.uniform(-0.5, 0.5, 10)  # behind the origin, across the -pi / pi seam
    boxes[:10, 0] = -np.abs(boxes[:10, 0]) - 3
    boxes[10:13, :2] = rays.origin[:2] + rng.uniform(-0.3, 0.3, (3, 2))  # the origin inside
    for b in boxes:
        got, want = R.window(rays, b), _old_window(rays, b)
        _same(got, want)


@pytest.mark.parametrize("seed", range(4))
def test_surface_tolerance_and_box_frames_equal_the_old_code(seed):
    rng = np.random.default_rng(seed)
    for n in (0, 1, 2, 3, 10, 101, 400):
        xyz = rng.normal(0, 0.3 + seed, (n, 3))
        if n > 4:
            xyz[: n // 3] = np.round(xyz[: n // 3], 1)  # ties
        for k, lo, hi in ((1, 0.05, 0.3), (3, 0.05, 0.3), (4, 0.01, 5.0), (2, 0.2, 0.2)):
            assert R.surface_tolerance(xyz, k, lo, hi) == _old_surface_tolerance(xyz, k, lo, hi)
        box = _boxes(rng, 1)[0]
        _same(VER.to_box_frame(xyz, box), _old_to_box_frame(xyz, box))
        _same(VER.from_box_frame(xyz, box), _old_from_box_frame(xyz, box))
        _same(VER.to_box_frame(xyz.astype(np.float32), box), _old_to_box_frame(xyz.astype(np.float32), box))


@pytest.mark.parametrize("seed", range(4))
def test_scan_rays_and_direction_search_equal_the_old_code(seed):
    rng = np.random.default_rng(seed)
    origin = rng.uniform(-1, 1, 3).astype(np.float32).astype(np.float64)
    pts = np.c_[rng.uniform(-40, 40, (4000, 3)), rng.uniform(0, 1, 4000)].astype(np.float32)
    for p in (pts, np.r_[pts, np.float32(np.r_[origin, 0.5])[None]]):  # with a zero-range point: dropped
        (got, src), (want, wsrc) = R.scan_rays_indexed(p, origin), _old_scan_rays_indexed(p, origin)
        assert src.size == pts.shape[0]
        _same(src, wsrc)
        for a, b in zip(got, want):
            _same(a, b)
    for n in (1, 2, 50, 700):
        p = rng.normal(0, 2, (n, 3)) + [20.0, 3.0, -1.0]
        for tol in (0.05, 0.3, 40.0):
            for a, b in zip(R._direction_search(p, origin, tol, 16), _old_direction_search(p, origin, tol, 16)):
                _same(a, b)


@pytest.mark.parametrize("seed", range(3))
def test_simulate_on_validated_input_equals_simulate_target(seed):
    from simfuse.memory import SourceInstance

    rng = np.random.default_rng(seed)
    for cfg in (S.SimulationConfig(), S.SimulationConfig(heading="pseudo", cone="box", box_dims="mean"),
                S.SimulationConfig(box_dims="pseudo", fit="crop", phi_max=0.2, n_min=3)):
        for _ in range(10):
            b_s = _boxes(rng, 1, spread=20.0)[0]
            b_t = _boxes(rng, 1, spread=20.0)[0]
            n = int(rng.integers(1, 400))
            pts = np.c_[rng.uniform(-0.5, 0.5, (n, 3)) * b_s[3:6] + b_s[:3], rng.uniform(0, 1, n)].astype(np.float32)
            m = int(rng.integers(0, 50))
            tgt = None if rng.random() < 0.3 else np.c_[rng.uniform(-20, 20, (m, 3)), np.ones(m)].astype(np.float32)
            o_s, o_t = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
            src = SourceInstance(pts, b_s, 1, o_s, "s", 0)
            want = S.simulate_target(b_t, src, (o_s, o_t), target_points=tgt, config=cfg)
            got = S._simulate(b_t, pts, b_s, o_s, o_t, tgt, cfg)
            for a, b in zip(got, want):
                _same(a, b)


def test_shift_grids_are_the_rebuilt_ones_and_callers_get_copies():
    for search in (0.6, 0.3, 1.0, 0.45, np.float64(0.6)):
        for got, want in zip(REG._shifts(search), _old_shifts(search)):
            _same(got, want)
    coarse, fine = REG._shifts(0.6)
    coarse[:] = 99.0
    fine[:] = 99.0
    for got, want in zip(REG._shifts(0.6), _old_shifts(0.6)):
        _same(got, want)


# ----------------------------------------------------------------- a whole seeded refresh
@pytest.fixture(scope="module")
def refresh_inputs():
    from simfuse.io import instances_from_scenes
    from simfuse.synthetic import emulate_teacher, generate_scenes

    inst = list(instances_from_scenes(generate_scenes("vehicle", list(range(4)), progress=False)))
    memory = ObjectMemory.build(inst, config=MemoryConfig(index="exact"), progress=False)
    frames = []
    for kind, base in (("drone", 700_010), ("quadruped", 800_010)):
        for i, s in enumerate(generate_scenes(kind, list(range(base, base + 3)), progress=False)):
            pl = emulate_teacher(s, seed=i)
            frames.append(Frame(s.frame_id + kind, s.points, pl.boxes[:7], pl.labels[:7], pl.scores[:7], s.origin))
    return memory, frames


def _old_paths(monkeypatch):
    for mod in (R, G, SV):
        monkeypatch.setattr(mod, "median", _np_median)
    monkeypatch.setattr(B, "_points_in_boxes_mask_checked", points_in_boxes_mask)  # the descriptor's crops
    monkeypatch.setattr(G, "_points_in_boxes_mask_checked", points_in_boxes_mask)
    monkeypatch.setattr(SS, "_points_in_boxes_mask_checked", points_in_boxes_mask)
    monkeypatch.setattr(SS, "_box_corners", box_corners)
    for mod in (SS, SV):
        monkeypatch.setattr(mod, "_wrap1", lambda a: float(S.wrap_angle(a)))
    monkeypatch.setattr(R, "window", _old_window)
    monkeypatch.setattr(R, "surface_tolerance", _old_surface_tolerance)
    monkeypatch.setattr(R, "_direction_search", _old_direction_search)
    monkeypatch.setattr(R, "scan_rays_indexed", _old_scan_rays_indexed)
    monkeypatch.setattr("simfuse.repair._scan.scan_rays_indexed", _old_scan_rays_indexed)
    monkeypatch.setattr(REG, "_shifts", _old_shifts)
    for mod in (G, VER):  # the gate's names for boxes._xyz_to_box_frame
        monkeypatch.setattr(mod, "to_box_frame", _old_to_box_frame)
        monkeypatch.setattr(mod, "from_box_frame", _old_from_box_frame)
    monkeypatch.setattr(V, "_dtype_kinds", _old_dtype_kinds)


@pytest.mark.parametrize("variant", ["verified", "logistic+clear"])
def test_verified_refresh_equals_the_refresh_on_the_old_python_paths(refresh_inputs, monkeypatch, variant):
    memory, frames = refresh_inputs
    if variant == "verified":
        cfg = RepairConfig.verified(gate=VerifiedGate(thresholds=BUILTIN_THRESHOLDS))
    else:
        cfg = RepairConfig.verified(gate=VerifiedGate(rule="logistic"), clear_replacement=ClearReplacement())

    def refresh():
        if variant == "verified":
            return repair_frames(frames, memory, config=cfg, progress=False)
        with pytest.warns(UserWarning, match="BUILTIN_LOGISTIC"):
            return repair_frames(frames, memory, config=cfg, progress=False)

    fast = refresh()
    _old_paths(monkeypatch)
    ref = refresh()
    n_sim = 0
    for f in frames:
        a, b = fast.labels[f.frame_id], ref.labels[f.frame_id]
        for name in a._fields:
            _same(getattr(a, name), getattr(b, name))
        ea, eb = fast.store[f.frame_id], ref.store[f.frame_id]
        for name in ea._fields:
            if getattr(ea, name) is None:
                assert getattr(eb, name) is None
            else:
                _same(getattr(ea, name), getattr(eb, name))
        n_sim += int(a.simulated.sum())
    assert n_sim >= 5  # a comparison that could fail: objects were verified, simulated and resampled
