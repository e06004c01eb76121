"""Hand cases of the default (verified) repair path at the inequalities its documentation names
(issue 27): each test builds its expected answer from the docstring or decision it cites, with
entries off on one axis only, sensors away from the origin and boxes at non-zero yaw, so that the
mutants listed in ``tools/mutation_probe.py`` fail here.

Private modules are imported in one place (below) so that a move only changes these lines.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from simfuse.descriptor import DescriptorConfig
from simfuse.gate import VerifiedGate, VerifyTuning
from simfuse.memory import GateCalibration, MemoryConfig, ObjectMemory, SourceInstance
from simfuse.metrics import APGroundTruth, APPredictions, average_precision
from simfuse.repair import ClearReplacement, RepairConfig, clear_regions, repair_scan
from simfuse.repair._stamp import ScanStamp
from simfuse.simulation import Resample, SimulationConfig, resample_to_scan

# private modules: one import each (re-point here when they move)
from simfuse._rays import scan_rays, slab
from simfuse.memory import _codes as codes
from simfuse.gate import _logistic as logistic
from simfuse.simulation import _resample as resample

TINY = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
OPEN = ((-1.0, 1.0, -1.0),) * 4  # accepts every verified candidate (coverage > 0, a class voted)


def _rot(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _world(local, box):
    """Box-frame points (P, 3) -> scan frame (written out here, not simfuse's from_box_frame)."""
    xy = local[:, :2] @ _rot(box[6]).T + np.asarray(box[:2])
    return np.c_[xy, local[:, 2] + box[2]]


def _surface(rng, box, n=300, faces=(0, 1, 2, 3, 4)):
    """Points on the named faces of ``box`` (0: +x, 1: -x, 2: +y, 3: -y, 4: roof)."""
    size = np.asarray(box[3:6], float)
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = np.asarray(faces)[rng.integers(0, len(faces), n)]
    u[face == 0, 0], u[face == 1, 0] = size[0] / 2, -size[0] / 2
    u[face == 2, 1], u[face == 3, 1] = size[1] / 2, -size[1] / 2
    u[face == 4, 2] = size[2] / 2
    return _world(u, box).astype(np.float32)


def _memory(entries, k=5, delta_n=0.5):
    """entries: (box, label, points) per source object, each from its own frame, origin (0, 0, 0)."""
    inst = [SourceInstance(p, np.asarray(b, float), lab, np.zeros(3), f"f{j}", 0) for j, (b, lab, p) in enumerate(entries)]
    return ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", k=k, delta_n=delta_n), progress=False)


def _cars(rng, sizes, label=1, n_each=4):
    out = []
    for size in sizes:
        for _ in range(n_each):
            b = np.r_[rng.uniform(8, 20), rng.uniform(-6, 6), -0.9, size, rng.uniform(-np.pi, np.pi)]
            out.append((b, label, _surface(rng, b)))
    return out


def _scan(rng, boxes, origin):
    """Car surfaces and a ground grid (z = -1.65) without the ground each car hides from ``origin``."""
    o = np.asarray(origin, float)
    gx, gy = np.meshgrid(np.linspace(o[0] - 25, o[0] + 25, 120), np.linspace(o[1] - 25, o[1] + 25, 120))
    ground = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.65)]
    v = ground - o
    rr = np.linalg.norm(v, axis=1)
    dirs = v / rr[:, None]
    keep = np.ones(len(ground), bool)
    for b in boxes:
        hit, t_in = slab(dirs, o, np.asarray(b, float))
        keep &= ~(hit & (t_in < rr))
    return np.concatenate([_surface(rng, b) for b in boxes] + [ground[keep].astype(np.float32)])


# ------------------------------------------------------------------- gate: size consistency
def test_size_consistency_is_per_axis_and_closed_at_the_tolerance():
    """_verify docstring step 2: an entry more than ``size_tol`` off in |log(d_s / d_p)| on ANY
    axis is dropped; exactly ``size_tol`` is kept. size_tol = log 2 and dyadic sizes make the
    ratios exact: entries 2x (or 1/2) on one axis sit on the boundary, 2.125x / 0.46x are off."""
    rng = np.random.default_rng(0)
    pseudo = np.array([14.0, 3.0, -0.9, 4.0, 2.0, 1.5, 0.5])
    sizes = [(4.0, 2.0, 1.5), (8.0, 2.0, 1.5), (4.0, 2.0, 3.0), (4.0, 1.0, 1.5),   # kept (0 / boundary)
             (8.5, 2.0, 1.5), (4.0, 4.5, 1.5), (4.0, 2.0, 0.7)]                     # off on one axis each
    entries = []
    for j, s in enumerate(sizes):
        b = np.r_[10.0 + 3 * j, -8.0, -0.9, s, 0.2 * j]
        entries.append((b, 1, _surface(rng, b)))
    memory = _memory(entries, k=len(sizes), delta_n=-1.0)  # every candidate votes: neighbours = consistent set
    origin = np.array([-3.0, 1.0, 0.5])
    pts = _scan(rng, [pseudo], origin)
    tol = float(np.log(2.0))
    assert abs(np.log(8.0 / 4.0)) == tol and abs(np.log(1.0 / 2.0)) == tol  # the boundary really is exact
    res = VerifiedGate(thresholds=OPEN, tuning=VerifyTuning(size_tol=tol)).query(memory, pts, pseudo[None], origin=origin)
    assert sorted(res.neighbours[0][res.neighbours[0] >= 0].tolist()) == [0, 1, 2, 3]
    # the library default (0.25): a 6.0 m entry is no candidate for a 4.2 m box, however close its
    # other axes; the 4.2 m one is
    entries = [(np.r_[10.0, -8.0, -0.9, 4.2, 1.8, 1.5, 0.3], 1, None), (np.r_[16.0, -8.0, -0.9, 6.0, 1.8, 1.5, 0.3], 1, None)]
    entries = [(b, lab, _surface(rng, b)) for b, lab, _ in entries]
    memory = _memory(entries, k=2, delta_n=-1.0)
    car = np.array([14.0, 3.0, -0.9, 4.2, 1.8, 1.5, 0.5])
    res = VerifiedGate(thresholds=OPEN).query(memory, _scan(rng, [car], origin), car[None], origin=origin)
    assert res.neighbours[0].tolist() == [0, -1] and res.index.tolist() == [0] and res.accepted.tolist() == [True]


# ---------------------------------------------------------------- gate: step 5 inequalities
@pytest.fixture(scope="module")
def one_car():
    rng = np.random.default_rng(1)
    memory = _memory(_cars(rng, [(4.2, 1.8, 1.5)]))
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.3])
    origin = np.array([1.5, -0.5, 0.3])
    pts = _scan(rng, [car], origin)
    res = VerifiedGate(thresholds=OPEN).query(memory, pts, car[None], origin=origin)
    assert res.accepted.tolist() == [True] and 0 < res.coverage[0] and 0 < res.free_space[0] <= 1
    return memory, pts, car, origin, res


@pytest.mark.parametrize("column, signal", [(0, "coverage"), (1, "free_space"), (2, "similarity")])
def test_each_threshold_is_closed_and_a_rejection_clears_index_and_label(one_car, column, signal):
    """Step 5: accept iff coverage >= t_cov, free_space <= t_fs, cosine >= t_cos (each on its own);
    a rejected row has index -1 and label 0 (VerifiedMatch)."""
    memory, pts, car, origin, res = one_car
    b = int(VerifiedGate().bin_of(res.support)[0])
    value = float(getattr(res, signal)[0])  # float32 -> float64 exactly: the gate compares this value
    beyond = np.nextafter(value, -np.inf if column == 1 else np.inf)
    for t, accepted in ((value, True), (beyond, False)):
        thr = [list(r) for r in OPEN]
        thr[b][column] = t
        got = VerifiedGate(thresholds=thr).query(memory, pts, car[None], origin=origin)
        assert got.accepted.tolist() == [accepted], (signal, t)
        assert got.index.tolist() == ([int(res.index[0])] if accepted else [-1])
        assert got.label.tolist() == ([1] if accepted else [0])


def test_a_verified_candidate_without_a_voted_class_is_rejected(one_car):
    """_accept: a candidate is verified only when the vote (over size-consistent entries with
    cosine >= delta_n) found a class; coverage > 0 alone does not do."""
    memory, pts, car, origin, res = one_car
    strict = memory.with_config(delta_n=1.0)  # no entry is that similar: nobody votes
    got = VerifiedGate(thresholds=OPEN).query(strict, pts, car[None], origin=origin)
    assert got.coverage[0] > 0 and (got.neighbours[0] == -1).all()
    assert got.accepted.tolist() == [False] and got.label.tolist() == [0] and got.index.tolist() == [-1]


# --------------------------------------------------------- gate: coverage from the target origin
def test_coverage_counts_non_ground_points_posed_by_the_flip_seen_from_the_target_origin():
    """Step 3 written out: the source (seen from its origin on its -x end) is turned by pi onto a
    pseudo box whose sensor, at (48, 32, 0.3), sees the box's +x end (d_yaw ~ pi away from the
    box heading: method.md §3 step 2's flip), lifted so the bottom faces meet; coverage is the
    fraction of the in-box points above the ground margin within 0.2 m of a posed point. Seen
    from (0, 0, 0) the flip would not happen; ground points at the bottom are no evidence."""
    rng = np.random.default_rng(2)
    src_box = np.array([10.0, 0.0, -0.9, 4.0, 2.0, 1.5, 0.0])
    src = _surface(rng, src_box, 400, faces=(1, 2))  # the -x end and the +y side: seen from (0, 0, 0)
    memory = _memory([(src_box, 1, src)], k=1, delta_n=-1.0)
    box = np.array([30.0, 20.0, -0.9, 4.0, 2.0, 1.5, 0.6])
    origin = np.array([48.0, 32.0, 0.3])
    face = np.c_[np.full(150, 1.98), rng.uniform(-0.95, 0.95, 150), rng.uniform(-0.5, 0.7, 150)]
    seen = _world(face, box).astype(np.float32)  # the +x end, facing the sensor, above the ground margin
    g = rng.uniform(-0.45, 0.45, (60, 3)) * box[3:6]
    g[:, 2] = -box[5] / 2 + 0.05  # inside the box, within the ground margin of its bottom face
    pts = np.concatenate([seen, _world(g, box).astype(np.float32)])
    res = VerifiedGate(thresholds=OPEN).query(memory, pts, box[None], origin=origin)
    # the literal construction: box frame by hand, the pi turn, the bottom faces aligned (same heights)
    d = pts.astype(np.float64) - box[:3]
    c, s = math.cos(box[6]), math.sin(box[6])
    loc = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]]
    inb = np.all(np.abs(loc) <= box[3:6] / 2, axis=1)
    obs = loc[inb & (loc[:, 2] > -box[5] / 2 + 0.2)]
    posed = src.astype(np.float64) - src_box[:3]  # src_box has yaw 0
    posed[:, :2] *= -1.0
    dist = np.sqrt(((obs[:, None, :] - posed[None]) ** 2).sum(-1)).min(axis=1)
    want = float(np.mean(dist <= 0.2))
    assert obs.shape[0] == 150 and want > 0.8
    assert res.support.tolist() == [210]
    assert float(res.coverage[0]) == pytest.approx(want, abs=1e-6)


# ------------------------------------------------------------------------- logistic rule
def test_best_threshold_normalises_over_all_queries_not_only_verified_ones():
    """best_threshold docstring: TPR and FPR of ``valid & (scores >= t)`` over ALL queries, the
    unverified ones counting as rejected. Two verified positives (0.3, 0.8), one verified negative
    (0.5), three unverified negatives, w = 0.75: t = 0.3 gives 1 - 0.75 / 4 = 0.8125, t = 0.8
    gives 0.5; over verified queries only, t = 0.3 would give 1 - 0.75 = 0.25 and 0.8 would win."""
    s = np.array([0.3, 0.8, 0.5, 0.9, 0.9, 0.9])
    pos = np.array([True, True, False, False, False, False])
    valid = np.array([True, True, True, False, False, False])
    assert logistic.best_threshold(s, pos, valid, 0.75) == 0.3
    # an unverified positive still counts in TPR's denominator: 0.8 alone keeps 1/3, 0.3 keeps 2/3
    assert logistic.best_threshold(np.r_[s, 0.95], np.r_[pos, True], np.r_[valid, False], 0.75) == 0.3


@pytest.fixture(scope="module")
def street():
    """Cars of four sizes seen from (2, -1, 0.4); a memory holding all four sizes: some queries'
    top-1 entry is of another size than the best-covering size-consistent one."""
    rng = np.random.default_rng(3)
    sizes = [(4.2, 1.8, 1.5), (3.6, 1.6, 1.45), (4.8, 1.95, 1.6), (5.6, 2.1, 1.9)]
    memory = _memory(_cars(rng, sizes, n_each=3), delta_n=0.0)
    origin = np.array([2.0, -1.0, 0.4])
    boxes = np.array([np.r_[8.0 + 4.5 * j, (-1) ** j * rng.uniform(2, 6), -0.9, sizes[j % 4], rng.uniform(-3, 3)]
                      for j in range(8)])
    return memory, _scan(rng, boxes, origin), boxes, origin


def _hand_model(memory, feature, t):
    """A calibration whose logistic model, in every bin, scores feature ``feature`` alone (b = 0)."""
    w = [0.0] * logistic.N_FEATURES
    w[feature] = 1.0
    row = tuple([0.0] + w + [t])
    cal = GateCalibration(thresholds=OPEN, verify=VerifiedGate().signature(),
                          descriptor=memory.config.descriptor.to_dict(), logistic=(row,) * 4)
    return memory.with_calibration(cal)


@pytest.mark.parametrize("feature", range(5))
def test_logistic_rule_accepts_at_its_threshold_on_each_feature(street, feature):
    """_logistic docstring: accept a verified candidate iff w . f + b >= t, f = (coverage, free
    space, 20 (cosine - 0.97), 20 (top-1 cosine - 0.97), log(1 + support) / 5). A model on one
    feature with t at one query's value: that query and every larger one accepted, the rest not."""
    memory, pts, boxes, origin = street
    cfg = VerifiedGate(rule="logistic")
    probe = cfg.query(_hand_model(memory, feature, 0.0), pts, boxes, origin=origin)
    f = np.c_[probe.coverage.astype(np.float64), probe.free_space.astype(np.float64),
              20.0 * (probe.similarity.astype(np.float64) - 0.97), 20.0 * (probe.top1_similarity.astype(np.float64) - 0.97),
              np.log1p(probe.support.astype(np.float64)) / 5.0][:, feature]
    verified = (probe.coverage > 0) & (probe.neighbours >= 0).any(axis=1)
    assert verified.sum() >= 5
    t = float(np.sort(f[verified])[verified.sum() // 2])  # a value some verified query has exactly
    res = cfg.query(_hand_model(memory, feature, t), pts, boxes, origin=origin)
    want = verified & (f >= t)
    assert res.accepted.tolist() == want.tolist()
    assert 0 < want.sum() < verified.sum()
    if feature in (2, 3):  # the two cosines must differ somewhere, or their order is untested
        assert np.any(probe.similarity[verified] != probe.top1_similarity[verified])


# ------------------------------------------------------------------------------- resampling
def _wall_case(origin):
    """A dense wall 10 m from ``origin`` along atan2(1, 1), facing it (box yaw pi/4, the wall the
    plane x = 0 of the box frame), and the unit rays from ``origin`` to three of its points."""
    yaw = math.atan2(1.0, 1.0)
    o = np.asarray(origin, float)
    box = np.r_[o[:2] + 10.0 * np.array([math.cos(yaw), math.sin(yaw)]), o[2] - 1.0, 0.2, 2.2, 1.2, yaw]
    local = np.array([[0.0, y, z] for y in np.linspace(-1, 1, 41) for z in np.linspace(-0.5, 0.5, 21)])
    wall = np.c_[_world(local, box), np.full(len(local), 0.7)].astype(np.float32)
    aims = _world(np.array([[0.0, -0.5, 0.0], [0.0, 0.0, 0.25], [0.0, 0.5, -0.25]]), box)
    dirs = (aims - o) / np.linalg.norm(aims - o, axis=1, keepdims=True)
    return box, wall, aims, dirs


@pytest.mark.parametrize("origin", [(0.0, 0.0, 0.0), (-40.0, 100.0, 3.0)])
def test_resampled_points_lie_on_the_scan_rays_from_the_sensor_origin(origin):
    """_resample docstring step 3: the inserted point lies ON the ray, from the sensor origin, at
    the depth where it meets the posed surface; here the wall point it was aimed at."""
    o = np.asarray(origin, float)
    box, wall, aims, dirs = _wall_case(o)
    scan = (o + 30.0 * dirs).astype(np.float32)  # returns 20 m behind the wall
    rays = scan_rays(scan, o)
    out = resample_to_scan(wall, box, rays)
    assert out.shape == (3, 4) and np.all(out[:, 3] == np.float32(0.7))
    got = out[:, :3].astype(np.float64)
    order = [int(np.argmin(np.linalg.norm(aims - p, axis=1))) for p in got]
    assert sorted(order) == [0, 1, 2]
    np.testing.assert_allclose(got, aims[order], atol=0.06)  # at the wall (one wall spacing, 0.05 m)
    along = ((got - o) * dirs[order]).sum(1)
    np.testing.assert_allclose(got, o + along[:, None] * dirs[order], atol=1e-4)  # on the ray
    ref = resample.resample_to_scan_naive(wall, box, rays)
    np.testing.assert_allclose(np.sort(ref[:, :3], axis=0), np.sort(out[:, :3], axis=0), atol=1e-5)


def test_a_real_return_occludes_only_beyond_the_depth_margin():
    """Resample.depth_margin: a raw return MORE than 0.1 m in front of the surface occludes it
    (nothing inserted on that ray); one 0.03 m in front, or behind, does not."""
    o = np.array([-40.0, 100.0, 3.0])
    box, wall, aims, dirs = _wall_case(o)
    depth = np.linalg.norm(aims - o, axis=1)
    scan = (o + (depth + np.array([-0.03, -0.3, 5.0]))[:, None] * dirs).astype(np.float32)
    out = resample_to_scan(wall, box, scan_rays(scan, o), Resample(depth_margin=0.1))
    near = [int(np.argmin(np.linalg.norm(aims - p, axis=1))) for p in out[:, :3].astype(np.float64)]
    assert sorted(near) == [0, 2]


# --------------------------------------------------------------------------------- clearing
def test_clear_ground_comes_from_the_grown_footprint_and_column_only():
    """ClearReplacement docstring: the ground is the 5 % quantile of the raw point heights in the
    replacement box's footprint grown by ``grow`` on every side, from ``grow`` below its bottom
    face up to its top. Ground only 0.55-0.95 m beyond the box ends counts; ground 1.05-1.4 m
    beyond, or below the column, does not. Box at (20, 5) with yaw pi/6."""
    rng = np.random.default_rng(4)
    box = np.array([20.0, 5.0, -1.0, 4.0, 2.0, 1.5, math.pi / 6])   # bottom -1.75, column [-2.75, -0.25]

    def local(n, x, y, z):
        return np.c_[rng.uniform(*x, n) * rng.choice([-1, 1], n), rng.uniform(*y, n), np.broadcast_to(z, n)]

    obj = np.c_[rng.uniform(-1.9, 1.9, 60), rng.uniform(-0.9, 0.9, 60), rng.uniform(-1.2, -0.4, 60)]
    ring = local(40, (2.55, 2.95), (-0.9, 0.9), -1.625)   # within grow = 1 of the ends, not within grow / 2
    far = local(30, (3.05, 3.4), (-0.9, 0.9), -2.5)       # beyond grow
    deep = local(30, (0.0, 1.5), (-0.9, 0.9), -2.9)        # below the column's bottom (-2.75)
    pts = _world(np.vstack([obj, ring, far, deep]) - [0, 0, box[2]], box).astype(np.float32)  # z given absolute
    cfg = ClearReplacement()
    assert (cfg.grow, cfg.ground_quantile, cfg.min_points) == (1.0, 0.05, 5)
    got = clear_regions(pts, box[None], cfg)
    # 100 counted heights, 40 of them -1.625: the 5 % quantile (index 4.95) is -1.625 exactly
    assert got[0, 7] == pytest.approx(-1.625 + cfg.ground_margin, abs=1e-12)
    np.testing.assert_array_equal(got[0, :7], box)


def test_clear_ground_needs_min_points_and_falls_back_to_the_bottom_face():
    """ClearReplacement.min_points: with 5 points in the footprint they give the ground; with 4
    the box's bottom face is the ground."""
    box = np.array([-7.0, 12.0, 0.5, 4.0, 2.0, 1.5, -1.0])   # bottom face at -0.25
    local = np.c_[np.linspace(-1.5, 1.5, 5), np.zeros(5), np.full(5, -0.5)]
    pts = _world(local - [0, 0, box[2]], box).astype(np.float32)  # z given absolute
    m = ClearReplacement().ground_margin
    assert clear_regions(pts, box[None])[0, 7] == pytest.approx(-0.5 + m, abs=1e-12)
    assert clear_regions(pts[:4], box[None])[0, 7] == pytest.approx(-0.25 + m, abs=1e-12)


# ------------------------------------------------------------- repair: registration and labels
def test_verified_repair_moves_the_box_by_the_shift_turned_by_the_box_heading():
    """VerifiedMatch.shift is in the pseudo box frame (x along the heading); repair_scan poses the
    source at the pseudo box moved by R(yaw) shift. A car at yaw pi/3, the teacher's box 0.35 m
    behind it along the heading and 0.2 m beside it, the sensor at (-2, 1.5, 0.4): the repaired box
    lands on the car. The memory is class 2, the teacher said 3: the simulated row is class 2."""
    rng = np.random.default_rng(5)
    memory = _memory(_cars(rng, [(4.2, 1.8, 1.5)], label=2))
    yaw = math.pi / 3
    car = np.array([12.0, 4.0, -0.9, 4.2, 1.8, 1.5, yaw])
    pseudo = car.copy()
    pseudo[:2] -= _rot(yaw) @ np.array([0.35, 0.2])
    origin = np.array([-2.0, 1.5, 0.4])
    pts = _scan(rng, [car], origin)
    gate = VerifiedGate(thresholds=OPEN)
    cfg = RepairConfig(gate=gate, simulation=SimulationConfig(heading="pseudo", cone="box"), resample=None)
    res = gate.query(memory, pts, pseudo[None], origin=origin)
    out = repair_scan(pts, pseudo[None], [3], [0.4], memory, origin=origin, config=cfg)
    assert out.simulated.tolist() == [True] and out.labels.tolist() == [2] and out.scores.tolist() == [1.0]
    np.testing.assert_array_equal(out.edit.clear_boxes, pseudo[None])  # Eq. 6 clears the teacher's box
    np.testing.assert_array_equal(out.edit.boxes, out.boxes)
    assert out.edit.labels.tolist() == [2]
    assert ScanStamp.of(out.edit.scan).origin.tolist() == origin.tolist()  # the stamp records the origin used
    np.testing.assert_allclose(out.boxes[0, :2], pseudo[:2] + _rot(yaw) @ res.shift[0], atol=1e-9)
    assert np.linalg.norm(out.boxes[0, :2] - car[:2]) <= 0.12  # on the car: the shift is recovered
    assert np.linalg.norm(res.shift[0] - [0.35, 0.2]) <= 0.12


# ------------------------------------------------------------------------ AP difficulty limits
def _row(n, x0=0.0):
    return np.array([[x0 + 8.0 * i, 30.0, -1.0, 3.9, 1.6, 1.5, 0.0] for i in range(n)])


@pytest.mark.parametrize("difficulty, min_h", [("easy", 40.0), ("moderate", 25.0), ("hard", 25.0)])
@pytest.mark.parametrize("protocol", ["kitti", "exact"])
def test_a_detection_of_exactly_the_minimum_height_counts(difficulty, min_h, protocol):
    """KITTI ignores detections UNDER the difficulty's minimum height (40 / 25 / 25 px): one of
    exactly that height with no GT and the top score is a false positive (the AP of
    difficulty='all'), one 0.5 px lower is ignored (AP 100). 80 GTs of 50 px, all found."""
    gt = APGroundTruth(_row(80), np.ones(80, int), bbox_height=np.full(80, 50.0), occluded=np.zeros(80, int),
                       truncated=np.zeros(80))
    boxes = np.r_[_row(80), _row(1, x0=-60.0)]
    scores = np.r_[np.linspace(0.98, 0.5, 80), 0.99]

    def ap(h, diff):
        pred = APPredictions(boxes, scores, np.ones(81, int), bbox_height=np.r_[np.full(80, 50.0), h])
        r = average_precision([pred], [gt], difficulty=diff, protocol=protocol, classes=[1])
        return r.ap

    fp = ap(min_h, "all")
    assert all(v < 100.0 for v in fp.values())
    assert list(ap(min_h, difficulty).values()) == pytest.approx(list(fp.values()), abs=1e-9)
    assert all(v == 100.0 for v in ap(min_h - 0.5, difficulty).values())


# ------------------------------------------------------------------------------ compact codes
@pytest.fixture(scope="module")
def book():
    rng = np.random.default_rng(6)
    d, r = 160, 144  # 128 int16 coefficients, 16 int8 ones
    x = (rng.normal(0, 1, (3000, d)) / np.sqrt(1.0 + np.arange(d))).astype(np.float32)
    return x, codes.fit_codebook(x, r, sample=5000, seed=0)


def test_int8_codes_step_is_four_sigma_over_127(book):
    """_codes docstring: coefficients HI... are int8 with a step of 4 sigma / 127 (sigma over the
    fitting sample), so Gaussian coefficients clip beyond 4 sigma: ~0.006 % of them, not the 4.6 %
    a 2-sigma range would clip."""
    x, b = book
    c = (x.astype(np.float64) - x.astype(np.float64).mean(0)) @ b.basis
    sigma = np.sqrt((c[:, codes.HI:] ** 2).mean(0))
    np.testing.assert_allclose(b.step, 4.0 * sigma / 127.0, rtol=1e-6)
    _, lo = codes.encode_codes(x, b)
    assert np.mean(np.abs(lo.astype(int)) == 127) < 1e-3


def test_int16_codes_hold_twice_the_sample_range(book):
    """_codes: the int16 step is 2 max|c| / 32767, so a coefficient 1.5x the sample's largest is
    coded to within half a step, not clipped."""
    x, b = book
    c0 = (x.astype(np.float64) - b.mean) @ b.basis[:, 0]
    amax = float(np.abs(c0).max())
    np.testing.assert_allclose(b.step_hi[0], 2.0 * amax / 32767.0, rtol=1e-6)
    z = (b.mean + 1.5 * amax * b.basis[:, 0]).astype(np.float32)
    hi, _ = codes.encode_codes(z[None], b)
    assert abs(int(hi[0, 0])) < 32767
    assert abs(hi[0, 0] * b.step_hi[0] - 1.5 * amax) <= 0.01 * amax


# ------------------------------------------------------------------------- edit-store memory id
def test_memory_fingerprint_ignores_each_query_time_setting_and_sees_content(one_car):
    """memory_fingerprint docstring: the id of what the entries are; query-time settings (k,
    delta_1, delta_n, ef_search, num_threads) do not change it, each on its own; another label
    does."""
    from simfuse.repair.edit_store import memory_fingerprint

    memory = one_car[0]
    fp = memory_fingerprint(memory)
    for name, value in (("k", 2), ("delta_1", 0.3), ("delta_n", 0.2), ("ef_search", 32), ("num_threads", 1)):
        assert memory_fingerprint(memory.with_config(**{name: value})) == fp, name
    inst = [memory.instance(j) for j in range(len(memory))]
    inst[0] = inst[0]._replace(label=2)
    other = ObjectMemory.build(inst, memory.config, progress=False)
    assert memory_fingerprint(other) != fp


def test_registration_reaches_an_object_a_full_search_away():
    """register_bev tries shifts up to ``search`` (0.6 m) and the gate hands it the points within
    search + 0.5 m of the box (verified_query): a car 0.6 m ahead of the teacher's box along its
    heading (yaw 0.4), seen from ahead and a little aside (its +x end, 0.6 m beyond the box, and a
    patch of its +y side, which fixes nothing along the heading), is found."""
    rng = np.random.default_rng(8)
    memory = _memory(_cars(rng, [(4.2, 1.8, 1.5)]))
    yaw = 0.4
    car = np.array([15.0, -3.0, -0.9, 4.2, 1.8, 1.5, yaw])
    pseudo = car.copy()
    pseudo[:2] -= _rot(yaw) @ np.array([0.6, 0.0])
    origin = np.r_[car[:2] + _rot(yaw) @ np.array([14.0, 1.0]), 0.3]
    end = np.c_[np.full(200, 2.08), rng.uniform(-0.88, 0.88, 200), rng.uniform(-0.5, 0.74, 200)]
    side = np.c_[rng.uniform(-0.5, 0.5, 100), np.full(100, 0.88), rng.uniform(-0.5, 0.74, 100)]
    pts = _world(np.vstack([end, side]), car).astype(np.float32)
    res = VerifiedGate(thresholds=OPEN).query(memory, pts, pseudo[None], origin=origin)
    assert res.accepted.tolist() == [True]
    assert np.abs(res.shift[0] - [0.6, 0.0]).max() <= 0.051
