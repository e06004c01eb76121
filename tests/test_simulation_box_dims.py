"""The replacement box's size policy (``SimulationConfig.box_dims`` / ``fit``, docs/decisions.md
D-11.12): the paper's step 6 stays the default, the pseudo box's size or the geometric mean are one
argument away, and the source points are either stretched to fill the kept box (reported in
``dims_scale``) or kept rigid and cropped."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes_mask, points_to_box_frame
from simfuse.memory import SourceInstance
from simfuse.simulation import SimulationConfig, simulate_target

WIDE = SimulationConfig(tau_az=math.pi, tau_el=math.pi, n_min=0, phi_max=0.0)


def _source(rng, center, yaw, size=(4.2, 1.8, 1.5), n=300, corners=False):
    size = np.asarray(size, np.float64)
    local = rng.uniform(-0.5, 0.5, size=(n, 3)) * size
    if corners:  # the 8 corners, pulled 1 mm inside so that float32 rounding keeps them in the box
        local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * (size / 2 - 1e-3)
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.c_[local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]] + center
    return SourceInstance(points=np.c_[world, np.arange(len(world))].astype(np.float32), box=np.r_[center, size, yaw],
                          label=1, origin=np.zeros(3), frame_id="src", box_index=0)


def test_default_is_the_papers_source_size_bitwise():
    rng = np.random.default_rng(0)
    src = _source(rng, np.array([12.0, -3.0, -0.8]), 0.4)
    box = np.array([0.5, 14.0, -0.9, 3.8, 1.7, 1.4, 1.2])
    a = simulate_target(box, src, (np.zeros(3), np.zeros(3)), config=WIDE)
    b = simulate_target(box, src, (np.zeros(3), np.zeros(3)),
                        config=dataclasses.replace(WIDE, box_dims="source", fit="crop"))
    assert SimulationConfig().box_dims == "source"
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.box, b.box)
    np.testing.assert_array_equal(a.box[3:6], src.box[3:6])
    assert a.dims_scale == (1.0, 1.0, 1.0)


@pytest.mark.parametrize("heading", ["aligned", "pseudo"])
def test_pseudo_size_scaled_maps_source_corners_onto_the_kept_box_corners(heading):
    rng = np.random.default_rng(1)
    src = _source(rng, np.array([10.0, 4.0, -1.0]), -0.7, size=(4.6, 1.9, 1.6), corners=True)
    box = np.array([-6.0, 11.0, -0.7, 4.0, 1.7, 1.45, 2.0])
    cfg = dataclasses.replace(WIDE, box_dims="pseudo", fit="scale", heading=heading)
    out = simulate_target(box, src, (np.zeros(3), np.zeros(3)), config=cfg)
    np.testing.assert_allclose(out.box[:6], box[:6], atol=1e-12)  # the pseudo box's centre, bottom face and size
    np.testing.assert_allclose(out.dims_scale, box[3:6] / src.box[3:6], rtol=1e-12)
    assert out.points.shape[0] == 8
    loc = np.abs(points_to_box_frame(out.points[:, :3].astype(np.float64), out.box))
    # every corner (pulled 1 mm in on the source) lands 1 mm x scale inside a corner of the kept box
    np.testing.assert_allclose(loc, np.broadcast_to(box[3:6] / 2 - 1e-3 * np.asarray(out.dims_scale), loc.shape),
                               atol=1e-5)


def test_mean_size_is_the_per_axis_geometric_mean():
    rng = np.random.default_rng(2)
    src = _source(rng, np.array([8.0, 0.0, -1.0]), 0.0, size=(5.0, 2.0, 1.8))
    box = np.array([0.0, 9.0, -0.9, 4.0, 1.8, 1.4, 0.3])
    out = simulate_target(box, src, (np.zeros(3), np.zeros(3)), config=dataclasses.replace(WIDE, box_dims="mean"))
    np.testing.assert_allclose(out.box[3:6], np.sqrt(box[3:6] * src.box[3:6]), rtol=1e-12)
    np.testing.assert_allclose(out.box[2] - out.box[5] / 2, box[2] - box[5] / 2, atol=1e-12)  # bottom faces meet
    assert points_in_boxes_mask(out.points, out.box[None])[0].all()
    assert out.points.shape[0] == src.points.shape[0]  # stretched to fit: nothing cropped


def test_crop_keeps_the_source_rigid_and_cuts_it_to_the_kept_box():
    rng = np.random.default_rng(3)
    src = _source(rng, np.array([8.0, 2.0, -1.0]), 0.5, size=(5.0, 2.0, 1.8), n=400)
    box = np.array([0.0, 9.0, -0.9, 4.0, 1.8, 1.4, 0.3])
    cfg = dataclasses.replace(WIDE, box_dims="pseudo", fit="crop", heading="pseudo")
    out = simulate_target(box, src, (np.zeros(3), np.zeros(3)), config=cfg)
    np.testing.assert_allclose(out.box[3:6], box[3:6])
    assert out.dims_scale == (1.0, 1.0, 1.0)
    assert 0 < out.points.shape[0] < src.points.shape[0]  # the 5 m source loses its ends in the 4 m box
    assert points_in_boxes_mask(out.points, out.box[None])[0].all()
    # rigid: the kept points' pairwise distances are those of the same source points (column 3 = source row)
    rows = out.points[:, 3].astype(np.int64)
    a = out.points[:, :3].astype(np.float64)
    b = src.points[rows, :3].astype(np.float64)
    da = np.linalg.norm(a[:, None] - a[None], axis=-1)
    db = np.linalg.norm(b[:, None] - b[None], axis=-1)
    np.testing.assert_allclose(da, db, atol=2e-5)


box_strategy = st.tuples(
    st.floats(-40, 40), st.floats(-40, 40), st.floats(-2, 2),
    st.floats(3.0, 5.5), st.floats(1.5, 2.2), st.floats(1.3, 2.0), st.floats(-math.pi, math.pi),
).filter(lambda b: math.hypot(b[0], b[1]) > 3.0)


@settings(max_examples=60, deadline=None)
@given(box_t=box_strategy, seed=st.integers(0, 10_000), policy=st.sampled_from(["pseudo", "mean"]),
       heading=st.sampled_from(["aligned", "pseudo"]))
def test_scaled_fit_keeps_every_source_point_inside_the_kept_box(box_t, seed, policy, heading):
    rng = np.random.default_rng(seed)
    size = rng.uniform([3.2, 1.5, 1.3], [6.0, 2.3, 2.2])
    src = _source(rng, rng.uniform([-30, -30, -1], [30, 30, 0]), rng.uniform(-np.pi, np.pi), size=size, n=200)
    # keep the source points 1 cm off the faces so that float32 rounding cannot push one out
    src = src._replace(points=src.points[np.all(np.abs(points_to_box_frame(src.points[:, :3], src.box))
                                                < size / 2 - 0.01, axis=1)])
    box_t = np.asarray(box_t)
    cfg = dataclasses.replace(WIDE, box_dims=policy, fit="scale", heading=heading)
    out = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=cfg)
    want = box_t[3:6] if policy == "pseudo" else np.sqrt(box_t[3:6] * size)
    np.testing.assert_allclose(out.box[3:6], want, rtol=1e-12)
    np.testing.assert_allclose(out.box[:2], box_t[:2], atol=1e-12)
    np.testing.assert_allclose(out.box[2] - out.box[5] / 2, box_t[2] - box_t[5] / 2, atol=1e-9)
    assert out.points.shape[0] == src.points.shape[0]
    assert points_in_boxes_mask(out.points, out.box[None])[0].all()
    # the stretch is exactly the per-axis ratio of the source extent to the kept one
    loc_s = points_to_box_frame(src.points[:, :3].astype(np.float64), src.box)
    loc_o = points_to_box_frame(out.points[:, :3].astype(np.float64), out.box)
    np.testing.assert_allclose(np.ptp(np.abs(loc_o), axis=0), np.ptp(np.abs(loc_s), axis=0) * out.dims_scale,
                               atol=2e-3)


@pytest.mark.parametrize("field, value", [("box_dims", "gt"), ("box_dims", None), ("fit", "stretch")])
def test_bad_policy_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"config.{field}"):
        SimulationConfig(**{field: value})


def test_repair_scan_replacement_boxes_follow_the_policy():
    from simfuse.gate import VerifiedGate
    from simfuse.repair import RepairConfig, repair_scan

    from .helpers import OPEN
    from .helpers import surface_memory as _memory
    from .helpers import surface_scan as _scan

    rng = np.random.default_rng(6)
    memory = _memory(rng, [(4.4, 1.9, 1.6)])
    car = np.array([12.0, 2.0, -0.9, 4.0, 1.7, 1.45, 0.3])  # a pseudo box ~10 % smaller than the sources
    pts = _scan(rng, [car])
    ref = RepairConfig.verified(gate=VerifiedGate(thresholds=OPEN))
    assert ref.simulation.box_dims == "mean"
    out = {}
    for policy in ("source", "pseudo", "mean"):
        cfg = dataclasses.replace(ref, simulation=dataclasses.replace(ref.simulation, box_dims=policy))
        r = repair_scan(pts, car[None], np.array([1]), np.array([0.5]), memory, config=cfg)
        assert r.simulated.tolist() == [True]
        out[policy] = (r.boxes[0], np.asarray(memory.boxes)[r.memory_index[0], 3:6])
    src = out["source"][1]
    np.testing.assert_allclose(out["source"][0][3:6], src)
    np.testing.assert_allclose(out["pseudo"][0][3:6], car[3:6])
    np.testing.assert_allclose(out["mean"][0][3:6], np.sqrt(src * car[3:6]))
    # the centre moves by the registration fitted in the box of the kept size (its footprint follows
    # box_dims, D-26.3), turned by the box's yaw; the bottom face stays the pseudo box's
    c, s = np.cos(car[6]), np.sin(car[6])
    for policy in ("source", "pseudo", "mean"):
        t = VerifiedGate(thresholds=OPEN, footprint=policy).query(memory, pts, car[None]).shift[0]
        want = car[:2] + [c * t[0] - s * t[1], s * t[0] + c * t[1]]
        np.testing.assert_allclose(out[policy][0][:2], want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(out[policy][0][2] - out[policy][0][5] / 2, car[2] - car[5] / 2, atol=1e-9)
