"""The numba kernels of the verified gate and of target-faithful resampling (issue 11 "Cost";
docs/decisions.md D-11.10) against the numpy/scipy code they replaced (``*_naive``): the same
answers, bit for bit, on seeded random and hand-made cases, and a verified refresh of synthetic
frames that equals the naive pipeline's."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from simfuse import _rays as R
from simfuse._rays_kernels import _kth_distance_kernel
from simfuse.gate import BUILTIN_THRESHOLDS, VerifiedGate
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.gate import _verified as G
from simfuse.gate._register import _register_bev_numpy
from simfuse._angles import wrap_angle1 as _wrap
from simfuse.gate._verify import (coverage, coverage_naive, pose_in_box_frame, register_bev,
                                    register_bev_naive, to_box_frame, view_flip)
from simfuse.gate._verify_kernels import _pairwise_sum, _pose_cover_kernel, _wrap as _wrap_kernel
from simfuse.repair import ClearReplacement, Frame, RepairConfig, repair_frames
from simfuse.simulation import Resample, SimulationConfig
from simfuse.simulation import _resample as RS


def _object(rng, n, centre=(15.0, 3.0, -0.8), size=(4.5, 1.8, 1.5), rounded=False):
    """Points on a car-sized box surface (random faces), optionally on a 0.1 m lattice (ties)."""
    size = np.asarray(size)
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 4, n)
    for f, (ax, sign) in enumerate(((0, 1), (0, -1), (1, 1), (2, 1))):
        u[face == f, ax] = sign * size[ax] / 2
    x = u + centre
    return np.round(x, 1) if rounded else x


# ------------------------------------------------------------------------------ _rays kernels
@pytest.mark.parametrize("seed", range(8))
def test_surface_tolerance_equals_the_kdtree_reference(seed):
    rng = np.random.default_rng(seed)
    for _ in range(12):
        n = int(rng.choice([2, 3, 40, 191, 193, 800, 2500]))
        x = _object(rng, n, rounded=bool(rng.integers(2))) * rng.choice([0.2, 1.0, 5.0])
        if rng.integers(3) == 0:
            x = np.vstack([x, x[: n // 2]])  # exact duplicates
        k = int(rng.integers(1, 6))
        hi = float(rng.choice([0.05, 0.3, 2.0]))
        assert R.surface_tolerance(x, k, hi / 6, hi) == R.surface_tolerance_naive(x, k, hi / 6, hi)


@pytest.mark.parametrize("seed", range(4))
def test_kth_distance_kernel_is_exact_below_its_cap(seed):
    rng = np.random.default_rng(seed)
    for n in (5, 150, 400, 3000):
        x = rng.uniform(-1, 1, (n, 3)) * [3, 1, 0.5]
        k = min(int(rng.integers(1, 7)), n)
        cap = float(rng.choice([0.05, 0.2, 1.0]))
        got = _kth_distance_kernel(np.ascontiguousarray(x), k, cap)
        ref = cKDTree(x).query(x, k=k)[0].reshape(n, -1)[:, -1]
        fin = np.isfinite(got)
        assert np.array_equal(got[fin], ref[fin])
        assert np.all(ref[~fin] >= cap * (1 - 1e-9))  # only distances at or beyond the cap are skipped


def test_surface_tolerance_hand_cases():
    lattice = np.array([[x, y, 0.0] for x in range(5) for y in range(5)]) * 0.1
    assert R.surface_tolerance(lattice, 1, 0.05, 0.3) == pytest.approx(0.1)
    assert R.surface_tolerance(lattice[:1], 3, 0.05, 0.3) == 0.05  # fewer than two points: lo
    far = np.array([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0]])
    assert R.surface_tolerance(far, 1, 0.05, 0.3) == 0.3  # every neighbour beyond the cap: hi
    assert R.surface_tolerance_naive(far, 1, 0.05, 0.3) == 0.3


@pytest.mark.parametrize("seed", range(8))
def test_surface_depth_equals_the_kdtree_reference(seed):
    rng = np.random.default_rng(seed)
    for _ in range(10):
        rounded = bool(rng.integers(2))
        pts = _object(rng, int(rng.integers(1, 2500)), rounded=rounded)
        origin = rng.normal(0, 1, 3) * [1, 1, 0.2]
        tgt = _object(rng, int(rng.integers(1, 600)), size=(5.5, 2.4, 2.0))
        dirs = tgt - origin
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        tol = float(rng.choice([0.02, 0.05, 0.1, 0.3, 1.0]))
        k = int(rng.choice([1, 4, 16, 40]))
        pp = pts.astype(np.float32) if rng.integers(2) else pts
        t, j = R.surface_depth(pp, dirs, origin, tol, k)
        t_ref, j_ref = R.surface_depth_naive(pp, dirs, origin, tol, k)
        assert np.array_equal(t, t_ref)
        # exact duplicates are tied at every distance: either copy is the answer
        assert np.array_equal(np.asarray(pp)[j], np.asarray(pp)[j_ref]) and np.array_equal(j < 0, j_ref < 0)
        if not rounded:
            assert np.array_equal(j, j_ref)


def test_surface_depth_hand_case():
    wall = np.array([[10.0, y, z] for y in np.linspace(-1, 1, 21) for z in np.linspace(-0.5, 0.5, 11)])
    back = wall + [1.0, 0, 0]
    pts = np.vstack([back, wall])  # the nearer surface wins whatever its index
    dirs = np.array([[1.0, 0, 0], [0.0, 1.0, 0]])
    t, j = R.surface_depth(pts, dirs, np.zeros(3), 0.06)
    assert t[0] == pytest.approx(10.0) and j[0] >= back.shape[0] and np.isinf(t[1]) and j[1] == -1
    assert np.array_equal(t, R.surface_depth_naive(pts, dirs, np.zeros(3), 0.06)[0])


@pytest.mark.parametrize("seed", range(4))
def test_rays_and_rays_in_box_equal_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-40, 40, (6000, 4)).astype(np.float32)
    pts[:, 2] = rng.uniform(-3, 3, 6000)
    origin = np.array([0.3, -0.2, 0.1])
    pts[:20, :3] = origin  # zero-range returns are dropped
    pts[20:60, 1] = 0.0  # azimuth ties (stable order)
    occ = rng.random(6000) < 0.5
    for o in (None, occ):
        fast, ref = R.scan_rays(pts, origin, o), R.scan_rays_naive(pts, origin, o)
        assert all(np.array_equal(a, b) for a, b in zip(fast, ref))
    rays, src = R.scan_rays_indexed(pts, origin)
    assert all(np.array_equal(a, b) for a, b in zip(rays._replace(occluder=occ[src]), R.scan_rays(pts, origin, occ)))
    for _ in range(40):
        box = np.r_[rng.uniform(-20, 20, 2), rng.uniform(-1, 1), rng.uniform(0.5, 8, 3), rng.uniform(-4, 4)]
        if rng.integers(4) == 0:
            box[6] = 0.0  # axis-parallel rays: the slab's zero-direction branch
        assert np.array_equal(R.rays_in_box(rays, box), R.rays_in_box_naive(rays, box))
    inside = np.array([0.0, 0, 0, 4, 4, 4, 0.3])  # the origin inside the box: every ray
    assert np.array_equal(R.rays_in_box(rays, inside), R.rays_in_box_naive(rays, inside))


# ---------------------------------------------------------------------------- gate kernels
def test_wrap_kernel_equals_pythons_float_modulo():
    vals = np.r_[np.linspace(-20, 20, 4001), -np.pi, np.pi, 3 * np.pi, -3 * np.pi, 0.0, -0.0, 1e-300]
    assert all(_wrap_kernel(float(v)) == _wrap(float(v)) for v in vals)


def test_pairwise_sum_equals_numpy():
    rng = np.random.default_rng(0)
    for n in list(range(0, 140)) + [255, 256, 257, 1000, 4099]:
        a = rng.uniform(0, 0.5, n) * (rng.random(n) < 0.6)
        assert _pairwise_sum(a, 0, n) == a.sum()


@pytest.mark.parametrize("seed", range(6))
def test_coverage_kernel_equals_naive(seed):
    rng = np.random.default_rng(seed)
    for _ in range(10):
        obs = rng.normal(0, 1, (int(rng.integers(0, 300)), 3))
        posed = rng.normal(0, 1, (int(rng.integers(0, 900)), 3))
        r = float(rng.uniform(0.05, 0.6))
        assert coverage(obs, posed, r) == coverage_naive(obs, posed, r)
    obs = np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0]])  # the radius is inclusive
    assert coverage(obs, obs[:1], 0.25) == coverage_naive(obs, obs[:1], 0.25) == 2 / 3


def _loop(src_list, sboxes, sorigins, tmed, box, origin, obs, radius):
    """The per-candidate loop the kernel replaced: view_flip, pose_in_box_frame, coverage_naive."""
    out = []
    for pts, sb, so in zip(src_list, sboxes, sorigins):
        flip = view_flip(pts, sb, so, tmed, box, origin)
        posed = pose_in_box_frame(pts, sb, flip, box)
        out.append((flip, posed, coverage_naive(obs, posed, radius)))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_pose_cover_kernel_equals_the_python_loop(seed):
    rng = np.random.default_rng(seed)
    box = np.r_[rng.uniform(5, 30, 2), -0.9, 4.4, 1.8, 1.5, rng.uniform(-4, 4)]
    origin = np.array([0.0, 0.0, float(rng.uniform(0, 3))])
    obs = to_box_frame(_object(rng, int(rng.integers(0, 200)), centre=box[:3], size=box[3:6]), box)
    tmed = box[:3] + rng.normal(0, 0.3, 3)
    src, sboxes, sorigins = [], [], []
    for c in range(5):
        sb = np.r_[rng.uniform(-30, 30, 2), -1.0, 4.4 * rng.uniform(0.8, 1.2), 1.8, 1.5, rng.uniform(-4, 4)]
        pts = _object(rng, int(rng.integers(1, 1500)), centre=sb[:3], size=sb[3:6]).astype(np.float32)
        src.append(np.asarray(pts, np.float64))
        sboxes.append(sb)
        sorigins.append(rng.normal(0, 1, 3))
    off = np.r_[0, np.cumsum([p.shape[0] for p in src])].astype(np.int64)
    at = math.atan2(float(tmed[1] - origin[1]), float(tmed[0] - origin[0]))
    cnt, flips, posed, done = _pose_cover_kernel(np.concatenate(src), off, np.array(sboxes), np.array(sorigins),
                                                 at, box, np.ascontiguousarray(obs), 0.2)
    ref = _loop(src, sboxes, sorigins, tmed, box, origin, obs, 0.2)
    assert done == 5 or cnt[done - 1] == obs.shape[0]
    for c in range(done):
        flip, p_ref, cov_ref = ref[c]
        assert flips[c] == flip and np.array_equal(posed[off[c]:off[c + 1]], p_ref)
        assert (cnt[c] / obs.shape[0] if obs.shape[0] else 0.0) == cov_ref


def test_pose_cover_kernel_stops_after_a_candidate_that_explains_everything():
    rng = np.random.default_rng(1)
    box = np.array([12.0, 2.0, -0.9, 4.4, 1.8, 1.5, 0.4])
    car = _object(rng, 800, centre=box[:3], size=box[3:6])
    obs = to_box_frame(car[:60], box)
    src = np.vstack([car, car + 50.0])  # candidate 0 is the object itself; 1 is far away
    sb = np.array([box, box + [50, 50, 50, 0, 0, 0, 0]])
    cnt, _, _, done = _pose_cover_kernel(src, np.array([0, 800, 1600]), sb, np.zeros((2, 3)),
                                         math.atan2(2.0, 12.0), box, obs, 0.2)
    assert done == 1 and cnt[0] == 60


@pytest.mark.parametrize("seed", range(8))
def test_register_bev_equals_the_numpy_code_and_the_naive_reference(seed):
    rng = np.random.default_rng(seed)
    dims = np.array([4.4, 1.8, 1.5]) * rng.uniform(0.8, 1.2)
    unit = np.r_[0.0, 0, 0, dims, 0]
    posed = to_box_frame(_object(rng, int(rng.integers(1, 1200)), centre=(0, 0, 0), size=dims), unit)
    shift = rng.uniform(-0.5, 0.5, 2)
    region = posed[rng.random(posed.shape[0]) < 0.5] + np.r_[shift, 0]
    region = np.vstack([region, rng.uniform(-4, 4, (int(rng.integers(0, 80)), 3))])  # clutter
    got = register_bev(region, posed, dims, 0.6)
    assert got == _register_bev_numpy(region, posed, dims, 0.6)
    assert got == pytest.approx(register_bev_naive(region, posed, dims, 0.6))
    assert register_bev(region[:0], posed, dims, 0.6) == (0.0, 0.0)


# ------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def drone_refresh():
    from simfuse.io import instances_from_scenes
    from simfuse.synthetic import emulate_teacher, generate_scenes

    inst = list(instances_from_scenes(generate_scenes("vehicle", list(range(4)), progress=False)))
    memory = ObjectMemory.build(inst, config=MemoryConfig(index="exact"), progress=False)
    frames = []
    for i, s in enumerate(generate_scenes("drone", list(range(700_000, 700_004)), progress=False)):
        pl = emulate_teacher(s, seed=i)
        frames.append(Frame(s.frame_id, s.points, pl.boxes[:6], pl.labels[:6], pl.scores[:6], s.origin))
    return memory, frames


@pytest.mark.parametrize("variant", ["thresholds", "logistic+clear"])
def test_verified_refresh_equals_the_naive_pipeline(drone_refresh, monkeypatch, variant):
    memory, frames = drone_refresh
    if variant == "thresholds":
        # the shipped footprint (D-11.16); the logistic variant below keeps the source's
        cfg = RepairConfig.verified(gate=VerifiedGate(thresholds=BUILTIN_THRESHOLDS, footprint="mean"))
    else:  # the other options that ride on the kernels: the logistic rule and the replacement-box clearing
        cfg = RepairConfig.verified(gate=VerifiedGate(rule="logistic"), clear_replacement=ClearReplacement())

    def refresh():  # the uncalibrated memory's logistic rule is the built-in model, with its warning
        if variant == "thresholds":
            return repair_frames(frames, memory, config=cfg, progress=False)
        with pytest.warns(UserWarning, match="BUILTIN_LOGISTIC"):
            return repair_frames(frames, memory, config=cfg, progress=False)

    assert cfg.simulation == SimulationConfig(heading="pseudo", cone="box", box_dims="mean")
    assert cfg.resample == Resample()
    fast = refresh()
    # the pipeline as it was: per-candidate numpy loop, cKDTree searches, scipy's distance transform
    monkeypatch.setattr(G, "verified_query", G.verified_query_naive)
    monkeypatch.setattr("simfuse.repair._scan.resample_to_scan",
                        lambda p, b, rays, c: RS._resample(p, b, rays, c, naive=True))
    monkeypatch.setattr("simfuse.repair._scan.scan_rays_indexed", lambda p, o: (R.scan_rays_naive(p, o), None))
    monkeypatch.setattr("simfuse.repair._scan._with_occluder",
                        lambda scan, p, o, occ: R.scan_rays_naive(p, o, occ), raising=True)
    ref = refresh()
    n_sim = 0
    for f in frames:
        a, b = fast.labels[f.frame_id], ref.labels[f.frame_id]
        for name in a._fields:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        ea, eb = fast.store[f.frame_id], ref.store[f.frame_id]
        for name in ea._fields:
            assert np.array_equal(getattr(ea, name), getattr(eb, name)), name
        n_sim += int(a.simulated.sum())
    # a comparison that could fail: objects were accepted, moved by the registration and resampled
    assert n_sim >= 5
    moved = [not np.allclose(fast.labels[f.frame_id].boxes[:, :2][fast.labels[f.frame_id].simulated],
                             f.boxes[:, :2][fast.labels[f.frame_id].simulated]) for f in frames]
    assert any(moved)
    if variant != "thresholds":  # the clearing ran: its regions are in the edits, compared above
        assert sum(fast.store[f.frame_id].clear_regions.shape[0] for f in frames) == n_sim


def test_verified_query_equals_naive_on_every_signal(drone_refresh):
    memory, frames = drone_refresh
    cfg = VerifiedGate(thresholds=((0.0, 1.0, -1.0),) * 4)  # every signal computed for every box
    for f in frames:
        pts, bx, o = f.points, np.asarray(f.boxes, np.float64), np.asarray(f.origin, np.float64)
        a = G.verified_query(memory, pts, bx, o, cfg)
        b = G.verified_query_naive(memory, pts, bx, o, cfg)
        for name in a._fields:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_verified_query_equals_naive_with_the_logistic_rule(drone_refresh):
    from simfuse.gate import BUILTIN_LOGISTIC

    memory, frames = drone_refresh
    cfg = VerifiedGate(rule="logistic")
    n_acc = 0
    for f in frames:
        pts, bx, o = f.points, np.asarray(f.boxes, np.float64), np.asarray(f.origin, np.float64)
        with pytest.warns(UserWarning, match="BUILTIN_LOGISTIC"):
            a = G.verified_query(memory, pts, bx, o, cfg)
        with pytest.warns(UserWarning, match="BUILTIN_LOGISTIC"):
            b = G.verified_query_naive(memory, pts, bx, o, cfg)
        for name in a._fields:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        n_acc += int(a.accepted.sum())
    assert n_acc >= 3 and len(BUILTIN_LOGISTIC) == cfg.n_bins


def test_the_naive_gates_kdtree_coverage_equals_the_pairwise_reference():
    from simfuse.gate._verify import _coverage_kdtree

    rng = np.random.default_rng(3)
    for _ in range(20):
        obs = rng.normal(0, 1, (int(rng.integers(0, 200)), 3))
        posed = rng.normal(0, 1, (int(rng.integers(0, 400)), 3))
        r = float(rng.uniform(0.05, 0.6))
        assert _coverage_kdtree(obs, posed, r) == coverage_naive(obs, posed, r) == coverage(obs, posed, r)


@pytest.mark.parametrize("variant", ["thresholds", "logistic+clear"])
def test_verified_refresh_is_the_same_for_any_thread_count(drone_refresh, variant):
    """repair_frames' workers (docs/decisions.md D-11.14, D-11.20): chunks of 1 and 3 frames, so that
    a chunk is repaired while the next is encoded, and 0 (all in the calling thread), 1, 2 and 4
    worker threads or 1 and 2 worker processes give the same edits and labels, bit for bit; the uncalibrated logistic rule warns once per refresh,
    from the calling thread."""
    import warnings

    memory, frames = drone_refresh
    if variant == "thresholds":
        cfg = RepairConfig.verified(gate=VerifiedGate(thresholds=BUILTIN_THRESHOLDS))
    else:
        cfg = RepairConfig.verified(gate=VerifiedGate(rule="logistic"), clear_replacement=ClearReplacement())
    runs = []
    # (threads, processes, chunk): the worker processes are forked after this process ran numba's
    # parallel kernels, so a parallel region on their path would abort them (D-11.20)
    for threads, processes, chunk in ((0, 0, 64), (1, 0, 1), (2, 0, 1), (2, 0, 3), (4, 0, 3), (0, 1, 1), (0, 2, 3)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            runs.append(repair_frames(frames, memory, config=cfg, progress=False, threads=threads,
                                      processes=processes, chunk_frames=chunk))
        fallback = [w for w in caught if "BUILTIN_LOGISTIC" in str(w.message)]
        assert len(fallback) == (0 if variant == "thresholds" else 1)
        assert all(w.filename == __file__ for w in fallback)  # names the caller of repair_frames
    want = runs[0]
    assert want.store.meta["simulated"] >= 5
    for got in runs[1:]:
        assert got.store.meta == want.store.meta
        for f in frames:
            for name in want.labels[f.frame_id]._fields:
                assert np.array_equal(getattr(got.labels[f.frame_id], name), getattr(want.labels[f.frame_id], name)), name
            ea, eb = got.store[f.frame_id], want.store[f.frame_id]
            for name in ea._fields:
                assert np.array_equal(getattr(ea, name), getattr(eb, name)), name
