"""The verified gate (issue 11): geometry against references, hand cases, the gate end to end,
calibration from source data, its storage and its bad-input rules."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse._rays import scan_rays
from simfuse.gate import BUILTIN_THRESHOLDS, PaperGate, VerifiedGate, VerifiedMatch, VerifyTuning, calibrate
from simfuse.memory import GateCalibration, MemoryConfig, ObjectMemory, SourceInstance
from simfuse.gate._verify import (coverage, coverage_naive, footprint_dims, free_space, free_space_naive,
                                    from_box_frame, pose_in_box_frame, register_bev, register_bev_naive, to_box_frame,
                                    view_flip)
from simfuse.repair import RepairConfig, repair_scan
from simfuse.simulation import SimulationConfig, simulate_target

from .helpers import OPEN, TINY
from .helpers import SurfaceFrame as _Frame
from .helpers import car_surface as _car
from .helpers import surface_frames as _frames
from .helpers import surface_memory as _memory
from .helpers import surface_scan as _scan


# --------------------------------------------------------------------------------- references
@pytest.mark.parametrize("seed", range(6))
def test_coverage_matches_naive(seed):
    rng = np.random.default_rng(seed)
    obs = rng.normal(0, 1, (rng.integers(0, 60), 3))
    posed = rng.normal(0, 1, (rng.integers(0, 80), 3))
    r = float(rng.uniform(0.05, 0.6))
    assert coverage(obs, posed, r) == pytest.approx(coverage_naive(obs, posed, r), abs=1e-12)


def test_coverage_radius_is_inclusive():
    obs = np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0]])
    posed = np.array([[0.0, 0, 0]])
    assert coverage(obs, posed, 0.25) == pytest.approx(2 / 3)
    assert coverage_naive(obs, posed, 0.25) == pytest.approx(2 / 3)
    assert coverage(obs[:0], posed, 0.2) == 0.0 and coverage(obs, posed[:0], 0.2) == 0.0


@pytest.mark.parametrize("seed", range(3))
def test_register_bev_matches_naive(seed):
    rng = np.random.default_rng(seed)
    posed = to_box_frame(_car(rng, np.zeros(3), 0.0, n=120), np.zeros(7) + [0, 0, 0, 1, 1, 1, 0])
    region = posed[rng.choice(len(posed), 40)] + np.r_[rng.uniform(-0.4, 0.4, 2), 0] + rng.normal(0, 0.03, (40, 3))
    dims = np.array([4.2, 1.8, 1.5])
    assert register_bev(region, posed, dims, 0.6) == pytest.approx(register_bev_naive(region, posed, dims, 0.6))


def test_register_bev_recovers_a_shift():
    rng = np.random.default_rng(1)
    car = to_box_frame(_car(rng, np.zeros(3), 0.0, n=600), np.array([0, 0, 0, 1, 1, 1, 0.0]))
    # the sensor saw two sides (an L): +y side and -x end, shifted by (0.4, -0.2)
    seen = car[(car[:, 1] > 0.85) | (car[:, 0] < -2.05)]
    tx, ty = register_bev(seen + [0.4, -0.2, 0], car, np.array([4.2, 1.8, 1.5]), 0.6)
    assert abs(tx - 0.4) <= 0.051 and abs(ty + 0.2) <= 0.051
    assert register_bev(seen[:0], car, np.array([4.2, 1.8, 1.5]), 0.6) == (0.0, 0.0)


def _faces(rng, size, faces, n):
    """``n`` points on each named BEV face (``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``) of a box of
    ``size`` centred at the origin, above a 0.3 m ground band (what the registration sees)."""
    size = np.asarray(size, float)
    out = []
    for f in faces:
        ax, sign = (0 if f[1] == "x" else 1), (1.0 if f[0] == "+" else -1.0)
        u = rng.uniform(-0.5, 0.5, (n, 3)) * size
        u[:, ax] = sign * size[ax] / 2
        u[:, 2] = rng.uniform(-size[2] / 2 + 0.3, size[2] / 2, n)
        out.append(u)
    return np.vstack(out)


def _flank_case(seed, truth):
    """A 3.1 x 1.4 m car seen as an L (its -x end and +y side) at ``truth`` in the pseudo box
    frame, and a 3.5 x 1.75 m source posed at the pseudo box as seen from its *other* flank (dense
    -y side, a few +y points): the real KITTI failure of docs/decisions.md D-11.16."""
    rng = np.random.default_rng(seed)
    obj, src = np.array([3.1, 1.4, 1.45]), np.array([3.5, 1.75, 1.55])
    seen = _faces(rng, obj, ["-x"], 150)
    seen = np.vstack([seen, _faces(rng, obj, ["+y"], 250)]) + np.r_[truth, 0.0] + rng.normal(0, 0.02, (400, 3))
    posed = np.vstack([_faces(rng, src, ["-x", "-y"], 200), _faces(rng, src, ["+y"], 20)])
    return seen, posed, src, obj


def test_footprint_dims_hand_values_and_errors():
    src, ps = np.array([4.0, 2.0, 1.5]), np.array([3.0, 1.5, 1.6])
    keep = (src.copy(), ps.copy())
    assert np.allclose(footprint_dims(src, ps, "mean"), np.sqrt([12.0, 3.0, 2.4]))
    assert footprint_dims(src, ps, "source").tolist() == src.tolist()
    assert footprint_dims(src, ps, "pseudo").tolist() == ps.tolist()
    assert footprint_dims(src, ps, "source") is not src  # a new array: the caller's is never handed back
    assert np.array_equal(src, keep[0]) and np.array_equal(ps, keep[1])
    with pytest.raises(ValueError, match="footprint"):
        footprint_dims(src, ps, "gt")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.3, 15.0), min_size=3, max_size=3), st.lists(st.floats(0.3, 15.0), min_size=3, max_size=3),
       st.floats(0.1, 10.0))
def test_footprint_mean_lies_between_its_parents_and_scales(a, b, k):
    a, b = np.array(a), np.array(b)
    m = footprint_dims(a, b, "mean")
    assert np.all(m >= np.minimum(a, b) * (1 - 1e-12)) and np.all(m <= np.maximum(a, b) * (1 + 1e-12))
    assert np.allclose(m, footprint_dims(b, a, "mean"))  # symmetric
    assert np.allclose(footprint_dims(k * a, k * b, "mean"), k * m)  # a size, not a shape: scales with both
    assert np.allclose(footprint_dims(a, a, "mean"), a)


@pytest.mark.parametrize("seed", range(3))
def test_registration_in_the_kept_footprint_does_not_slide_into_the_source_slack(seed):
    # the car sits exactly in the pseudo box: a shift must NOT be accepted. With the source's
    # larger footprint every shift within its slack holds all observed points, and the one-sided
    # distance term slides the box toward the posed source's dense flank.
    seen, posed, src, obj = _flank_case(seed, (0.0, 0.0))
    loose = np.array(register_bev(seen, posed, footprint_dims(src, obj, "source"), 0.6))
    assert np.abs(loose).max() >= 0.1  # the failure: the box moves 10 cm or more off a correct box
    for fp in ("mean", "pseudo"):
        t = np.array(register_bev(seen, posed, footprint_dims(src, obj, fp), 0.6))
        assert np.abs(t).max() <= 0.05 + 1e-9, fp
        assert t == pytest.approx(register_bev_naive(seen, posed, footprint_dims(src, obj, fp), 0.6))


@pytest.mark.parametrize("truth", [(0.3, -0.2), (-0.25, 0.15)])
def test_registration_in_the_kept_footprint_recovers_a_real_offset(truth):
    # the car is really off the pseudo box: the shift MUST be accepted, and the kept footprint
    # recovers it better than the source's
    seen, posed, src, obj = _flank_case(7, truth)
    t = np.array(register_bev(seen, posed, footprint_dims(src, obj, "mean"), 0.6))
    loose = np.array(register_bev(seen, posed, footprint_dims(src, obj, "source"), 0.6))
    assert np.abs(t - truth).max() <= 0.051
    assert np.abs(loose - truth).max() >= 0.1


def test_registration_error_shrinks_with_the_footprint_slack():
    # seeded random cars, the source 0-30 % larger per axis, seen from either end / flank, the
    # source posed from the same or the other flank: the footprint of the object's size (pseudo =
    # GT here) and the mean one land closer to the truth than the source's
    errs = {"source": [], "mean": [], "pseudo": []}
    for seed in range(40):
        rng = np.random.default_rng(1000 + seed)
        obj = np.array([rng.uniform(3.2, 4.8), rng.uniform(1.4, 1.9), 1.5])
        src = obj * rng.uniform(1.0, 1.3, 3)
        truth = rng.uniform(-0.3, 0.3, 2)
        fx, fy = rng.choice(["-x", "+x"]), rng.choice(["-y", "+y"])
        seen = np.vstack([_faces(rng, obj, [fx], 150), _faces(rng, obj, [fy], 250)]) + np.r_[truth, 0]
        other = {"-x": "+x", "+x": "-x", "-y": "+y", "+y": "-y"}
        gx, gy = (fx if rng.integers(2) else other[fx]), (fy if rng.integers(2) else other[fy])
        posed = _faces(rng, src, [gx, gy], 200)
        for k in errs:
            t = np.array(register_bev(seen + rng.normal(0, 0.02, seen.shape), posed, footprint_dims(src, obj, k), 0.6))
            errs[k].append(np.abs(t - truth).max())
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    assert mean["mean"] < 0.7 * mean["source"] and mean["pseudo"] < 0.5 * mean["source"], mean


def _wall_scan(x_wall, ys, zs):
    pts = np.array([[x_wall, y, z] for y in ys for z in zs], np.float32)
    return scan_rays(pts, np.zeros(3))


def test_free_space_hand_cases():
    ys, zs = np.linspace(-0.8, 0.8, 9), np.linspace(-0.5, 0.5, 5)
    posed = np.array([[10.0, y, z] for y in np.linspace(-1, 1, 21) for z in np.linspace(-0.6, 0.6, 7)])
    box = np.array([10.2, 0, 0, 1.0, 2.2, 1.4, 0])
    fs, n = free_space(posed, box, _wall_scan(10.05, ys, zs))  # the real returns are on the surface
    assert fs == 0.0 and n == 45
    fs, n = free_space(posed, box, _wall_scan(14.0, ys, zs))  # they went 4 m through it
    assert fs == 1.0 and n == 45
    fs, n = free_space(posed, box, _wall_scan(6.0, ys, zs))  # all occluded in front: no evidence
    assert (fs, n) == (1.0, 0)


@pytest.mark.parametrize("seed", range(4))
def test_free_space_matches_naive(seed):
    rng = np.random.default_rng(seed)
    posed = _car(rng, np.array([12.0, 3.0, -0.8]), 0.4, n=60).astype(np.float64)
    scan = np.r_[_car(rng, np.array([12.3, 3.1, -0.8]), 0.3, n=80), rng.uniform(-20, 20, (80, 3)).astype(np.float32)]
    rays = scan_rays(scan, np.zeros(3))
    box = np.array([12.0, 3.0, -0.8, 4.2, 1.8, 1.5, 0.4])
    fast = free_space(posed, box, rays)
    ref = free_space_naive(posed, box, rays)
    assert fast[1] == ref[1] and fast[0] == pytest.approx(ref[0])


def test_pose_in_box_frame_matches_simulate_target():
    """The gate scores exactly the geometry Target Simulation (heading="pseudo") inserts."""
    rng = np.random.default_rng(3)
    for trial in range(6):
        src_box = np.r_[rng.uniform(-30, 30, 2), -0.9, 4.0, 1.8, 1.6, rng.uniform(-np.pi, np.pi)]
        # points strictly inside the source box, so the replacement-box crop keeps them all
        pts = from_box_frame(rng.uniform(-0.47, 0.47, (200, 3)) * src_box[3:6], src_box).astype(np.float32)
        inst = SourceInstance(pts, src_box, 1, np.zeros(3), "s", 0)
        box = np.r_[rng.uniform(-30, 30, 2), -1.0, 4.3, 1.9, 1.4, rng.uniform(-np.pi, np.pi)]
        o_t = np.r_[rng.uniform(-2, 2, 2), rng.uniform(0, 3)]
        full = SimulationConfig(tau_az=math.pi, tau_el=math.pi, n_min=0, heading="pseudo")
        obj = simulate_target(box, inst, (np.zeros(3), o_t), config=full)
        flip = view_flip(pts, src_box, np.zeros(3), box[:3], box, o_t)
        posed = from_box_frame(pose_in_box_frame(pts, src_box, flip, box), box)
        got = np.sort(obj.points[:, :3].astype(np.float64), axis=0)
        want = np.sort(posed, axis=0)
        assert got.shape == want.shape and np.allclose(got, want, atol=1e-4), trial


# -------------------------------------------------------------------------------- the config
def test_verify_config_validation():
    with pytest.raises(ValueError, match="config.tuning.size_tol"):
        VerifiedGate(tuning=VerifyTuning(size_tol=0))
    with pytest.raises(ValueError, match="config.tuning.pool"):
        VerifyTuning(candidates=8, pool=4)
    with pytest.raises(ValueError, match="config.tuning.bins"):
        VerifyTuning(bins=(30, 10))
    with pytest.raises(ValueError, match="config.thresholds"):
        VerifiedGate(thresholds="sometimes")
    with pytest.raises(ValueError, match="config.footprint"):
        VerifiedGate(footprint="gt")
    assert VerifiedGate().footprint is None and RepairConfig.verified().active_gate.footprint == "mean"
    with pytest.raises(ValueError, match="4 .* triples"):
        VerifiedGate(thresholds=((0.1, 1.0, -1.0),))
    with pytest.raises(TypeError, match="config.thresholds"):
        VerifiedGate(thresholds=((0.1, 1.0),) * 4)
    assert VerifiedGate(thresholds=OPEN).thresholds == OPEN
    assert len(BUILTIN_THRESHOLDS) == VerifiedGate().n_bins
    assert VerifiedGate().bin_of([0, 9, 10, 29, 30, 99, 100]).tolist() == [0, 0, 1, 1, 2, 2, 3]


# ------------------------------------------------------------------------------- end to end
def test_verified_gate_accepts_a_matching_object_and_rejects_wrong_sizes():
    rng = np.random.default_rng(0)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.3])
    van = np.array([14.0, -4.0, -0.3, 6.5, 2.4, 2.7, -0.2])  # no source entry has this size
    pts = _scan(rng, [car, van])
    res = VerifiedGate(thresholds=OPEN).query(memory, pts, np.stack([car, van]))
    assert isinstance(res, VerifiedMatch)
    assert res.accepted.tolist() == [True, False]
    assert res.index[1] == -1 and res.label.tolist() == [1, 0]
    assert res.coverage[0] > 0.3 and res.support[0] > 100
    assert np.all(np.abs(memory.boxes[res.index[0], 3:6] / car[3:6] - 1) < 0.3)
    # the paper's gate has no size check: it accepts the van too (a too-generous gate)
    paper = memory.with_config(delta_1=-1.0).query(pts, np.stack([car, van]))
    assert paper.accepted.tolist() == [True, True]


def test_verified_gate_thresholds_per_bin_decide():
    rng = np.random.default_rng(1)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.3])
    pts = _scan(rng, [car])
    res = VerifiedGate(thresholds=OPEN).query(memory, pts, car[None])
    b = int(VerifiedGate().bin_of(res.support)[0])
    strict = [list(t) for t in OPEN]
    strict[b][0] = float(res.coverage[0]) + 1e-3  # just above this object's coverage: rejected
    assert not VerifiedGate(thresholds=strict).query(memory, pts, car[None]).accepted[0]
    strict[b][0] = float(res.coverage[0])  # equal: accepted (closed inequality)
    assert VerifiedGate(thresholds=strict).query(memory, pts, car[None]).accepted[0]
    strict[b][2] = float(res.similarity[0]) + 1e-6  # cosine floor above the match: rejected
    assert not VerifiedGate(thresholds=strict).query(memory, pts, car[None]).accepted[0]


def test_verified_gate_votes_among_size_consistent_candidates():
    rng = np.random.default_rng(2)
    a = _memory(rng, [(4.2, 1.8, 1.5)], n_frames=3, label=2)
    b = _memory(rng, [(9.0, 2.5, 3.0)], n_frames=5, label=3)  # the bus class: more entries, wrong size
    inst = [a.instance(j) for j in range(len(a))] + [b.instance(j) for j in range(len(b))]
    memory = ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False)
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.3])
    res = VerifiedGate(thresholds=OPEN).query(memory, _scan(rng, [car]), car[None])
    assert res.accepted[0] and res.label[0] == 2
    nb = res.neighbours[0][res.neighbours[0] >= 0]
    assert nb.size and np.all(np.asarray(memory.labels)[nb] == 2)


def test_verified_gate_bad_input_and_fallbacks():
    rng = np.random.default_rng(3)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.3])
    pts = _scan(rng, [car])
    with pytest.raises(ValueError, match="no gate calibration"):
        VerifiedGate(thresholds="calibration").query(memory, pts, car[None])
    with pytest.warns(UserWarning, match="built-in thresholds"):
        VerifiedGate().query(memory, pts, car[None])
    with pytest.raises(ValueError, match="bins"):
        VerifiedGate(tuning=VerifyTuning(bins=(5, 50))).query(memory, pts, car[None])
    with pytest.raises(TypeError, match="config.gate: expected PaperGate"):
        RepairConfig(gate=RepairConfig())
    empty = ObjectMemory.build([], MemoryConfig(descriptor=TINY, index="exact"), progress=False)
    res = VerifiedGate(thresholds=OPEN).query(empty, pts, car[None])
    assert res.accepted.tolist() == [False] and res.index.tolist() == [-1]
    with pytest.raises(ValueError, match="empty memory"):
        calibrate(empty, [], progress=False)


def test_calibrate_fits_stores_and_checks(tmp_path, monkeypatch):
    from simfuse.gate._calibrate import COSINE_GRID, COVERAGE_GRID, FREE_SPACE_GRID

    from .helpers import calibration_signals, fit_thresholds_literal, spy_calibration

    rng = np.random.default_rng(4)
    frames = _frames(rng, 6)
    inst = [SourceInstance(f.points[np.all(np.abs(to_box_frame(f.points, b)) <= b[3:6] / 2, axis=1)], b, 1,
                           np.zeros(3), f.frame_id, k) for f in frames for k, b in enumerate(f.boxes)]
    memory = ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False)
    seen = spy_calibration(monkeypatch)
    cal_mem = calibrate(memory, frames, progress=False, min_positives=3, seed=0)
    cal = cal_mem.calibration
    assert memory.calibration is None and isinstance(cal, GateCalibration)
    assert len(cal.thresholds) == 4 and cal.n_frames == 6
    assert sum(p for p, _ in cal.counts) >= 12 and sum(n for _, n in cal.counts) >= 12
    # the thresholds are the documented fit of the gate's own signals on these queries, worked out
    # independently (a brute force of the docstring's rule), inherited bins the nearest fitted one's
    cov, fs, cos, sup, pos = calibration_signals(seen)
    bins = VerifiedGate().bin_of(sup)
    assert [(int((pos & (bins == b)).sum()), int((~pos & (bins == b)).sum())) for b in range(4)] == list(cal.counts)
    fitted = [b for b in range(4) if cal.counts[b][0] >= 3]
    assert fitted and list(cal.inherited) == [b not in fitted for b in range(4)]
    for b, (t, (tpr, fpr), inh) in enumerate(zip(cal.thresholds, cal.rates, cal.inherited)):
        src = min(fitted, key=lambda c: (abs(c - b), -c))
        m = bins == src
        assert t == fit_thresholds_literal(cov[m], fs[m], cos[m], pos[m], 0.5,
                                           (COVERAGE_GRID, FREE_SPACE_GRID, COSINE_GRID)), b
        a = (cov > 0) & (cov >= t[0]) & (fs <= t[1]) & (cos >= t[2]) & (bins == b)
        assert tpr == (a[pos].sum() / (pos & (bins == b)).sum() if (pos & (bins == b)).any() else 0.0)
        assert fpr == (a[~pos].sum() / (~pos & (bins == b)).sum() if (~pos & (bins == b)).any() else 0.0)
    monkeypatch.undo()
    # deterministic for a seed
    assert calibrate(memory, frames, progress=False, min_positives=3, seed=0).calibration == cal
    # stored in the manifest, back on load
    cal_mem.save(tmp_path / "m")
    back = ObjectMemory.load(tmp_path / "m")
    assert back.calibration == cal
    import json

    assert json.loads((tmp_path / "m" / "manifest.json").read_text())["calibration"]["thresholds"] == \
        [list(t) for t in cal.thresholds]
    # a calibrated memory answers without a warning, with the calibration's thresholds
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        VerifiedGate().query(back, frames[0].points, frames[0].boxes)
    # a calibration fitted with other verify settings: a clear error, not a silent change
    with pytest.raises(ValueError, match="radius"):
        VerifiedGate(tuning=VerifyTuning(radius=0.3)).query(back, frames[0].points, frames[0].boxes)
    # a calibration from another descriptor config
    other = ObjectMemory.build(inst, MemoryConfig(descriptor=dataclasses.replace(TINY, k=3), index="exact",
                                                  delta_n=0.5), progress=False)
    with pytest.raises(ValueError, match="descriptor"):
        other.with_calibration(cal)
    with pytest.raises(TypeError, match="GateCalibration"):
        memory.with_calibration({"thresholds": []})
    with pytest.raises(ValueError, match="no usable source frame|positive queries"):
        calibrate(memory, [_Frame(frames[0].points[:10], np.zeros((0, 7)), "x")], progress=False)


# ------------------------------------------------------------------------------------ repair
def test_repair_scan_with_the_verified_gate_moves_the_box_by_the_registration():
    rng = np.random.default_rng(5)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.0])
    pts = _scan(rng, [car])
    pseudo = car + [0.35, 0.0, 0, 0, 0, 0, 0]  # the teacher's box is 35 cm off along the heading
    # the verified gate with the source's size and no resampling: the shift alone moves the box
    cfg = RepairConfig(gate=VerifiedGate(thresholds=OPEN),
                       simulation=SimulationConfig(heading="pseudo", cone="box"), resample=None)
    out = repair_scan(pts, pseudo[None], [1], [0.4], memory, config=cfg)
    assert out.simulated.tolist() == [True] and out.scores.tolist() == [1.0]
    assert abs(out.boxes[0, 0] - car[0]) < abs(pseudo[0] - car[0]) - 0.15
    assert out.edit.clear_boxes[0].tolist() == pseudo.tolist()  # Eq. 6 clears the original pseudo box
    with pytest.raises(TypeError, match="QueryResult"):
        repair_scan(pts, pseudo[None], [1], [0.4], memory, config=cfg, query=memory.query(pts, pseudo[None]))
    with pytest.raises(TypeError, match="paper gate expects a QueryResult"):
        repair_scan(pts, pseudo[None], [1], [0.4], memory, config=RepairConfig.paper(),
                    query=memory.search(np.zeros((1, TINY.dim), np.float32)))
    with pytest.raises(ValueError, match="config.gate"):
        RepairConfig(gate="strict")


@pytest.mark.parametrize("footprint", ["source", "mean", "pseudo"])
def test_the_gate_registers_in_the_configured_footprint(monkeypatch, footprint):
    from simfuse.gate import _verified as GV
    from simfuse.gate import _verified_naive as GN

    rng = np.random.default_rng(8)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.0])
    pts = _scan(rng, [car])
    pseudo = np.array([12.3, 2.1, -0.95, 3.9, 1.65, 1.4, 0.0])  # the teacher's box: off and smaller
    cfg = VerifiedGate(thresholds=OPEN, footprint=footprint)
    seen = {}
    for name, mod, attr in (("fast", GV, "register_bev"), ("naive", GN, "_register_bev_numpy")):
        def spy(region, posed, dims, search, _real=getattr(mod, attr), _name=name):
            seen[_name] = np.array(dims)
            return _real(region, posed, dims, search)
        monkeypatch.setattr(mod, attr, spy)
    fast = GV.verified_query(memory, pts, pseudo[None], np.zeros(3), cfg)
    naive = GV.verified_query_naive(memory, pts, pseudo[None], np.zeros(3), cfg)
    assert fast.accepted[0] and naive.accepted[0]
    src = np.asarray(memory.boxes)[fast.index[0], 3:6]
    want = {"source": src, "mean": np.sqrt(src * pseudo[3:6]), "pseudo": pseudo[3:6]}[footprint]
    assert np.allclose(seen["fast"], want) and np.allclose(seen["naive"], want)
    assert np.allclose(fast.shift, naive.shift)


def test_repair_frames_with_the_verified_gate_equals_per_frame_repair():
    from simfuse.repair import Frame, repair_frames
    from simfuse.simulation import Resample

    rng = np.random.default_rng(6)
    memory = _memory(rng, [(4.2, 1.8, 1.5), (4.6, 1.9, 1.6)])
    cfg = RepairConfig.verified(gate=VerifiedGate(thresholds=OPEN))
    assert cfg.gate.name == "verified" and isinstance(cfg.resample, Resample) and cfg.simulation.cone == "box"
    frames = []
    for f in range(3):
        boxes = np.array([np.r_[9 + 6 * k, rng.uniform(-5, 5), -0.9, 4.2, 1.8, 1.5, rng.uniform(-3, 3)] for k in range(2)])
        pseudo = boxes + np.c_[rng.normal(0, 0.2, (2, 2)), np.zeros((2, 5))]
        frames.append(Frame(f"t{f}", _scan(rng, boxes), pseudo, np.array([1, 1]), np.array([0.5, 0.6])))
    out = repair_frames(frames, memory, config=cfg, progress=False, chunk_frames=2)
    n_sim = 0
    for f in frames:
        one = repair_scan(f.points, f.boxes, f.labels, f.scores, memory, config=cfg)
        lab = out.labels[f.frame_id]
        assert np.array_equal(lab.simulated, one.simulated) and np.allclose(lab.boxes, one.boxes)
        assert np.array_equal(out.store[f.frame_id].points, one.edit.points)
        n_sim += int(one.simulated.sum())
    assert n_sim >= 4
