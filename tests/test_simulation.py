"""Target Simulation (method.md §3): invariants, hand cases, a literal per-point reference.

The step-7 filter tests use the paper's configuration, every parameter given explicitly (``_paper``), so
they keep testing method.md §3 whatever the library defaults become."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes_mask
from simfuse.memory import SourceInstance
from simfuse.simulation import SimulationConfig, simulate_target, wrap_angle

WIDE = SimulationConfig(tau_az=math.pi, tau_el=math.pi, n_min=0, phi_max=0.0)


def _source(rng, center, yaw, size=(4.2, 1.8, 1.5), n=200, features=1, origin=(0.0, 0.0, 0.0)):
    size = np.asarray(size)
    local = rng.uniform(-0.5, 0.5, size=(n, 3)) * size
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.c_[local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]] + center
    pts = np.c_[world, rng.uniform(0, 1, size=(n, features))].astype(np.float32)
    box = np.r_[center, size, yaw]
    return SourceInstance(points=pts, box=box, label=1, origin=np.asarray(origin, float), frame_id="src", box_index=0)


def _literal(box_t, src, o_s, o_t, target_points, phi_max):
    """Eq. 4-5 written out per point with math.* — the reference for the vectorised code."""
    ms = [float(np.median(src.points[:, i].astype(np.float64))) for i in range(3)]
    mt = list(box_t[:3]) if target_points is None or len(target_points) == 0 else [
        float(np.median(target_points[:, i].astype(np.float64))) for i in range(3)]
    vs = [ms[i] - o_s[i] for i in range(3)]
    vt = [mt[i] - o_t[i] for i in range(3)]
    d_yaw = math.atan2(vt[1], vt[0]) - math.atan2(vs[1], vs[0])
    d_yaw = float(wrap_angle(d_yaw))
    el = lambda v: math.atan2(v[2], math.hypot(v[0], v[1]))  # noqa: E731
    d_pitch = max(-phi_max, min(phi_max, el(vt) - el(vs)))
    cs = src.box[:3]
    ys = src.box[6]
    c = (box_t[0], box_t[1], box_t[2] - box_t[5] / 2 + src.box[5] / 2)
    out = []
    for p in src.points[:, :3].astype(np.float64):
        q = p - cs
        # Rz(-ys)
        q = (q[0] * math.cos(-ys) - q[1] * math.sin(-ys), q[0] * math.sin(-ys) + q[1] * math.cos(-ys), q[2])
        # Rx(d_pitch)
        q = (q[0], q[1] * math.cos(d_pitch) - q[2] * math.sin(d_pitch), q[1] * math.sin(d_pitch) + q[2] * math.cos(d_pitch))
        a = ys + d_yaw
        q = (q[0] * math.cos(a) - q[1] * math.sin(a), q[0] * math.sin(a) + q[1] * math.cos(a), q[2])
        out.append([c[0] + q[0], c[1] + q[1], c[2] + q[2]])
    return np.array(out), d_yaw, d_pitch


box_strategy = st.tuples(
    st.floats(-40, 40), st.floats(-40, 40), st.floats(-2, 2),
    st.floats(3.0, 5.5), st.floats(1.5, 2.2), st.floats(1.3, 2.0), st.floats(-math.pi, math.pi),
).filter(lambda b: math.hypot(b[0], b[1]) > 3.0)


@settings(max_examples=60, deadline=None)
@given(box_t=box_strategy, seed=st.integers(0, 10_000), phi=st.floats(0.0, 0.4))
def test_replacement_box_and_inserted_points(box_t, seed, phi):
    rng = np.random.default_rng(seed)
    src = _source(rng, center=rng.uniform([-30, -30, -1], [30, 30, 0]), yaw=rng.uniform(-np.pi, np.pi))
    box_t = np.asarray(box_t)
    o_t = rng.uniform(-1, 1, 3) * [0.5, 0.5, 2.0]
    cfg = SimulationConfig(tau_az=np.deg2rad(10), tau_el=np.deg2rad(10), n_min=5, phi_max=phi)
    out = simulate_target(box_t, src, (np.zeros(3), o_t), config=cfg)
    # bottom face and BEV centre are the target's, sizes are the source's
    np.testing.assert_allclose(out.box[:2], box_t[:2], atol=1e-12)
    np.testing.assert_allclose(out.box[2] - out.box[5] / 2, box_t[2] - box_t[5] / 2, atol=1e-9)
    np.testing.assert_allclose(out.box[3:6], src.box[3:6])
    assert -np.pi < out.box[6] <= np.pi
    assert abs(out.d_pitch) <= phi + 1e-12
    # every inserted point lies in the replacement box; features travel with their points
    if out.points.shape[0]:
        assert points_in_boxes_mask(out.points, out.box[None])[0].all()
        assert out.points.shape[1] == src.points.shape[1]
        assert set(map(float, out.points[:, 3])) <= set(map(float, src.points[:, 3]))


@settings(max_examples=40, deadline=None)
@given(box_t=box_strategy, seed=st.integers(0, 10_000), phi=st.sampled_from([0.0, 0.3]))
def test_rigid_transform_preserves_distances_and_matches_literal(box_t, seed, phi):
    rng = np.random.default_rng(seed)
    src = _source(rng, center=rng.uniform([-30, -30, -1], [30, 30, 0]), yaw=rng.uniform(-np.pi, np.pi), n=40)
    box_t = np.asarray(box_t)
    cfg = SimulationConfig(tau_az=math.pi, tau_el=math.pi, n_min=0, phi_max=phi)
    out = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=cfg)
    ref, d_yaw, d_pitch = _literal(box_t, src, np.zeros(3), np.zeros(3), None, phi)
    assert out.d_yaw == pytest.approx(d_yaw, abs=1e-12)
    assert out.d_pitch == pytest.approx(d_pitch, abs=1e-12)
    # compare the points that survived the crop with the literal transform of the same points
    inside_ref = points_in_boxes_mask(ref.astype(np.float32), out.box[None])[0]
    assert out.points.shape[0] == int(inside_ref.sum())
    np.testing.assert_allclose(out.points[:, :3], ref[inside_ref], atol=2e-5)
    if phi == 0.0:
        # without pitch the source box maps onto the replacement box exactly: nothing is cropped
        assert out.points.shape[0] == src.points.shape[0]
    d_src = np.linalg.norm(src.points[inside_ref, None, :3].astype(np.float64) - src.points[None, inside_ref, :3], axis=-1)
    d_out = np.linalg.norm(out.points[:, None, :3].astype(np.float64) - out.points[None, :, :3], axis=-1)
    np.testing.assert_allclose(d_out, d_src, atol=5e-5)


def test_coinciding_rays_only_translate():
    rng = np.random.default_rng(1)
    src = _source(rng, center=np.array([12.0, 5.0, -0.8]), yaw=0.7, n=100)
    # the target object and the target origin are shifted by the same vector: identical rays
    box_t = np.r_[src.box[:3] + [3.0, -2.0, 0.4], [4.0, 1.7, 1.3], -2.0]
    o_t = np.array([3.0, -2.0, 0.4])
    tgt = src.points + np.float32([3.0, -2.0, 0.4, 0.0])
    cfg = SimulationConfig(tau_az=math.pi, tau_el=math.pi, n_min=0, phi_max=0.5)
    out = simulate_target(box_t, src, (np.zeros(3), o_t), target_points=tgt, config=cfg)
    assert out.d_yaw == pytest.approx(0.0, abs=1e-9)
    assert out.d_pitch == pytest.approx(0.0, abs=1e-9)
    assert out.box[6] == pytest.approx(src.box[6])
    # pure translation: every point moved by the same vector
    c = np.array([box_t[0], box_t[1], box_t[2] - box_t[5] / 2 + src.box[5] / 2])
    delta = c - src.box[:3]
    inside = points_in_boxes_mask(src.points + np.r_[delta, 0].astype(np.float32), out.box[None])[0]
    np.testing.assert_allclose(out.points[:, :3], src.points[inside, :3] + delta, atol=1e-5)


def test_hand_case_quarter_turn():
    # source car straight ahead (+x), target car to the left (+y): d_yaw = +90 deg
    rng = np.random.default_rng(2)
    src = _source(rng, center=np.array([10.0, 0.0, -0.9]), yaw=0.0, n=60)
    box_t = np.array([0.0, 10.0, -0.95, 4.5, 1.9, 1.6, 0.3])
    out = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=WIDE)
    assert out.d_yaw == pytest.approx(np.pi / 2, abs=0.05)
    assert out.box[6] == pytest.approx(out.d_yaw)
    assert out.box[2] == pytest.approx(-0.95 - 0.8 + 0.75)


def test_empty_target_crop_uses_box_centre():
    rng = np.random.default_rng(3)
    src = _source(rng, center=np.array([10.0, 0.0, -0.9]), yaw=0.0)
    box_t = np.array([-10.0, 0.0, -0.9, 4.5, 1.9, 1.6, 0.0])
    a = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), target_points=np.zeros((0, 4)), config=WIDE)
    b = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=WIDE)
    assert a.d_yaw == b.d_yaw
    assert abs(float(wrap_angle(a.d_yaw - np.pi))) < 0.05
    np.testing.assert_array_equal(a.points, b.points)


def test_angular_filter_and_fallback():
    rng = np.random.default_rng(4)
    src = _source(rng, center=np.array([10.0, 0.0, -0.9]), yaw=0.0, n=300)
    box_t = np.array([10.0, 0.0, -0.9, 4.2, 1.8, 1.5, 0.0])
    narrow = SimulationConfig(tau_az=np.deg2rad(2.0), tau_el=np.deg2rad(2.0), n_min=5, phi_max=0.0)
    out = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=narrow)
    assert out.filtered and 5 <= out.points.shape[0] < 300
    az = np.degrees(np.abs(np.arctan2(out.points[:, 1], out.points[:, 0])))
    assert az.max() <= 2.0 + 1e-6
    # too narrow to keep n_min points: fall back to all aligned points
    tiny = SimulationConfig(tau_az=1e-6, tau_el=1e-6, n_min=5, phi_max=0.0)
    out2 = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=tiny)
    assert not out2.filtered and out2.points.shape[0] == 300


def test_inputs_not_modified_and_errors():
    rng = np.random.default_rng(5)
    src = _source(rng, center=np.array([10.0, 0.0, -0.9]), yaw=0.0)
    before = src.points.copy()
    box_t = np.array([5.0, 5.0, -0.9, 4.2, 1.8, 1.5, 0.0])
    simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), target_points=src.points)
    np.testing.assert_array_equal(src.points, before)
    with pytest.raises(ValueError, match="box: expected positive sizes"):
        simulate_target(np.array([0, 0, 0, 0, 1, 1, 0.0]), src, (np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError, match="origins"):
        simulate_target(box_t, src, np.zeros(3))
    with pytest.raises(ValueError, match=r"origins\[1\]: expected shape \(3,\)"):
        simulate_target(box_t, src, (np.zeros(3), np.zeros(2)))
    with pytest.raises(ValueError, match="source_instance.points: expected at least one point"):
        simulate_target(box_t, src._replace(points=np.zeros((0, 4), np.float32)), (np.zeros(3), np.zeros(3)))
    with pytest.raises(TypeError, match="source_instance"):
        simulate_target(box_t, object(), (np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError, match="config.tau_az"):
        SimulationConfig(tau_az=0.0)
    with pytest.raises(ValueError, match="config.phi_max"):
        SimulationConfig(phi_max=2.0)
    with pytest.raises(TypeError, match="config.n_min"):
        SimulationConfig(n_min=2.5)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi, 0.1 - 2 * np.pi]), [np.pi, np.pi, np.pi, 0.1])


def test_heading_pseudo_keeps_the_pseudo_axis():
    rng = np.random.default_rng(9)
    src = _source(rng, center=np.array([10.0, 0.0, -0.9]), yaw=0.4, n=80)
    box_t = np.array([0.0, 12.0, -0.9, 4.2, 1.8, 1.5, -1.1])
    cfg = SimulationConfig(tau_az=math.pi, tau_el=math.pi, n_min=0, heading="pseudo")
    out = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=cfg)
    # the replacement heading is the pseudo box's; the points may be turned by the flipped angle
    assert out.box[6] == pytest.approx(float(wrap_angle(box_t[6])))
    assert abs(float(wrap_angle(2 * (src.box[6] + out.d_yaw - box_t[6])))) < 1e-9
    assert points_in_boxes_mask(out.points, out.box[None])[0].all()
    aligned = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=WIDE)
    # of the two flips, the one closer to the ray-aligned rotation is chosen
    assert abs(float(wrap_angle(out.d_yaw - aligned.d_yaw))) <= np.pi / 2 + 1e-9
    with pytest.raises(ValueError, match="config.heading"):
        SimulationConfig(heading="gt")


def test_presets_are_valid_and_fall_back():
    from simfuse.simulation import SIMULATION_PRESETS, simulation_preset

    assert ("vehicle", "drone") in SIMULATION_PRESETS
    for cfg in SIMULATION_PRESETS.values():
        assert isinstance(cfg, SimulationConfig)
    assert simulation_preset("vehicle", "drone") is SIMULATION_PRESETS[("vehicle", "drone")]
    assert simulation_preset("drone", "vehicle") == SimulationConfig()
    with pytest.raises(TypeError):
        simulation_preset(1, "drone")


# --------------------------------------------------------------------------------------------
# Step 7 (angular filter) and its fallback, at the boundaries method.md §3 names. Every expected
# set below is worked out by hand from the spec (azimuths and elevations of grid points), never
# from simulate_target's own output. The configs are the paper's (method.md §3), given in full.


# Options beyond the paper that a SimulationConfig may carry, at their paper value (issue 11's
# close-range cone: "fixed" is method.md §3's tau_az / tau_el as given).
_PAPER_OPTIONS = {name: value for name, value in (("cone", "fixed"),)
                  if name in {f.name for f in dataclasses.fields(SimulationConfig)}}


def _paper(tau_az, tau_el, n_min, phi_max=0.0):
    """The paper's Target Simulation (method.md §3) with every parameter explicit."""
    return SimulationConfig(tau_az=tau_az, tau_el=tau_el, n_min=n_min, phi_max=phi_max, heading="aligned",
                            **_PAPER_OPTIONS)


GRID = (-1.5, -0.5, 0.0, 0.5, 1.5)


def _grid_source(offset=(0.0, 0.0, 0.0)):
    """25 points ``(10, y, z)`` for y, z in GRID (+ ``offset``), in a 4 m cube centred on (10, 0, 0) + offset.

    Seen from ``offset`` the point (10, y, z) has azimuth atan2(y, 10): 0, +-2.86 deg (|y| = 0.5),
    +-8.53 deg (|y| = 1.5); and elevation atan2(z, hypot(10, y)): at most 2.86 deg for |z| <= 0.5,
    at least 8.4 deg for |z| = 1.5. The coordinate-wise median is the cube centre, so the source ray
    is exactly +x.
    """
    yz = np.array([(y, z) for y in GRID for z in GRID])
    pts = np.c_[np.full(25, 10.0), yz, np.arange(25) / 25.0] + np.r_[offset, 0.0]
    box = np.r_[np.add((10.0, 0.0, 0.0), offset), 4.0, 4.0, 4.0, 0.0]
    return SourceInstance(points=pts.astype(np.float32), box=box, label=1, origin=np.asarray(offset, float),
                          frame_id="grid", box_index=0)


def _yz_set(points, offset=(0.0, 0.0)):
    return {(round(float(p[1]) - offset[0], 6), round(float(p[2]) - offset[1], 6)) for p in points}


def _expected(max_y, max_z):
    return {(y, z) for y in GRID for z in GRID if abs(y) <= max_y and abs(z) <= max_z}


FIVE = float(np.deg2rad(5.0))


@pytest.mark.parametrize("tau_az, tau_el, max_y, max_z", [
    (FIVE, FIVE, 0.5, 0.5),            # both filters: the 3 x 3 centre
    (FIVE, math.pi, 0.5, 1.5),         # azimuth only: the three middle columns
    (math.pi, FIVE, 1.5, 0.5),         # elevation only: the three middle rows
    (math.pi, math.pi, 1.5, 1.5),      # nothing filtered
])
def test_angular_filter_keeps_the_cone_on_both_axes(tau_az, tau_el, max_y, max_z):
    src = _grid_source()
    out = simulate_target(src.box.copy(), src, (np.zeros(3), np.zeros(3)), config=_paper(tau_az, tau_el, 0))
    assert out.d_yaw == 0.0 and out.d_pitch == 0.0  # identical rays: the points are not moved
    assert out.filtered
    assert _yz_set(out.points) == _expected(max_y, max_z)


@pytest.mark.parametrize("target_origin", [(-40.0, 100.0, 3.0), (25.0, -60.0, -2.0)])
def test_angular_filter_is_centred_on_the_ray_from_the_target_origin(target_origin):
    # The same cube and sensor, both moved by target_origin in the target frame: the rays from the
    # target origin are the ones of the zero-origin case, so the kept set is the same 3 x 3 centre.
    # (Rays taken from (0, 0, 0) instead would point ~100 deg away and keep nothing.)
    src = _grid_source()
    o_t = np.asarray(target_origin)
    box_t = src.box.copy()
    box_t[:3] += o_t
    out = simulate_target(box_t, src, (np.zeros(3), o_t), config=_paper(FIVE, FIVE, 9))
    assert out.d_yaw == 0.0
    assert out.filtered
    assert _yz_set(out.points, offset=(o_t[1], o_t[2])) == _expected(0.5, 0.5)
    np.testing.assert_array_equal(out.points[:, 0], np.float32(10.0 + o_t[0]))


def test_angular_filter_with_a_source_origin_away_from_zero():
    # A source sensor at (7, -3, 1) that saw the cube along +x, re-posed for a target sensor at zero.
    src = _grid_source(offset=(7.0, -3.0, 1.0))
    box_t = np.array([10.0, 0.0, 0.0, 4.0, 4.0, 4.0, 0.0])
    out = simulate_target(box_t, src, (src.origin, np.zeros(3)), config=_paper(FIVE, FIVE, 0))
    assert out.d_yaw == 0.0 and out.filtered
    assert _yz_set(out.points) == _expected(0.5, 0.5)


def test_fallback_boundary_is_n_min_survivors():
    # 9 points survive the 5-degree cone (hand count above).
    src = _grid_source()
    at = simulate_target(src.box.copy(), src, (np.zeros(3), np.zeros(3)), config=_paper(FIVE, FIVE, 9))
    assert at.filtered and _yz_set(at.points) == _expected(0.5, 0.5)  # exactly n_min survivors: filter applies
    below = simulate_target(src.box.copy(), src, (np.zeros(3), np.zeros(3)), config=_paper(FIVE, FIVE, 10))
    assert not below.filtered and _yz_set(below.points) == _expected(1.5, 1.5)  # one short: keep all
    assert below.n_aligned == 25


def test_angular_filter_intervals_are_closed():
    # Points at exactly tau_az and tau_el from the centre ray are kept (closed intervals, method.md §3
    # step 7). The angles are exact in float64: atan2(+-1, 0) = +-pi/2, which the (-pi, pi] wrap
    # leaves exact, and atan2(+-1, 1) = +-pi/4. The two points beyond (azimuth 116.6 deg, elevation
    # 56.3 deg) are dropped. A 4 m cube centred on (1, 0, 0) around a sensor at the origin.
    pts = np.float32([[1, 0, 0, 0], [2, 0, 0, 0], [0, 1, 0, 0], [0, -1, 0, 0], [1, 0, 1, 0], [1, 0, -1, 0],
                      [-0.5, 1, 0, 0], [1, 0, 1.5, 0]])
    # coordinate-wise median (1, 0, 0) is the cube centre: the source ray is +x and nothing moves
    src = SourceInstance(points=pts, box=np.array([1.0, 0, 0, 4, 4, 4, 0]), label=1, origin=np.zeros(3),
                         frame_id="edge", box_index=0)
    on_edge = {(1, 0, 0), (2, 0, 0), (0, 1, 0), (0, -1, 0), (1, 0, 1), (1, 0, -1)}
    # n_min = 6: losing either pair of edge points would also trip the fallback
    out = simulate_target(src.box.copy(), src, (np.zeros(3), np.zeros(3)), config=_paper(math.pi / 2, math.pi / 4, 6))
    assert out.d_yaw == 0.0 and out.filtered
    assert {tuple(map(float, p[:3])) for p in out.points} == on_edge


def test_azimuth_difference_is_wrapped_behind_the_sensor():
    # The target car is straight behind the target sensor (centre ray azimuth pi), so half of its
    # points have azimuth near -pi: only the wrapped difference puts them inside the cone.
    src = _grid_source()
    box_t = np.array([-10.0, 0.0, 0.0, 4.0, 4.0, 4.0, 0.0])
    out = simulate_target(box_t, src, (np.zeros(3), np.zeros(3)), config=_paper(FIVE, FIVE, 0))
    assert abs(out.d_yaw) == pytest.approx(math.pi)
    assert out.filtered
    # the source is turned by pi: (10, y, z) -> (-10, -y, z); the kept set is the 3 x 3 centre
    got = {(round(-float(p[1]), 4), round(float(p[2]), 4)) for p in out.points}
    assert got == _expected(0.5, 0.5)


def _literal_filter_and_crop(aligned, box_out, o_t, tau_az, tau_el):
    """Steps 7-8 written out per point with math.*: (survivor mask, in-box mask, ambiguous mask).

    ``aligned`` are the float32 aligned points (method.md §1: points are float32). A point within
    1e-6 rad of a cone edge or 1e-4 m of a box face is *ambiguous*: float rounding may put it on
    either side, so a test using this reference discards such draws.
    """
    c = box_out[:3]
    caz = math.atan2(c[1] - o_t[1], c[0] - o_t[0])
    cel = math.atan2(c[2] - o_t[2], math.hypot(c[0] - o_t[0], c[1] - o_t[1]))
    cy, sy = math.cos(box_out[6]), math.sin(box_out[6])
    surv, inside, amb = [], [], []
    for p in aligned[:, :3].astype(np.float64):
        v = p - o_t
        az = abs(float(wrap_angle(math.atan2(v[1], v[0]) - caz)))
        el = abs(math.atan2(v[2], math.hypot(v[0], v[1])) - cel)
        d = p - c
        lx, ly, lz = cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1], d[2]
        margin = min(box_out[3] / 2 - abs(lx), box_out[4] / 2 - abs(ly), box_out[5] / 2 - abs(lz))
        surv.append(az <= tau_az and el <= tau_el)
        inside.append(margin >= 0)
        amb.append(abs(az - tau_az) < 1e-6 or abs(el - tau_el) < 1e-6 or abs(margin) < 1e-4)
    return np.array(surv), np.array(inside), np.array(amb)


@settings(max_examples=80, deadline=None)
@given(box_t=box_strategy, seed=st.integers(0, 10_000), phi=st.sampled_from([0.0, 0.25]),
       tau=st.tuples(st.floats(0.01, 0.4), st.floats(0.01, 0.4)), n_rel=st.sampled_from([-1, 0, 1, 40]))
def test_filter_and_crop_match_literal_reference_with_origins(box_t, seed, phi, tau, n_rel):
    """Steps 1-8 against the literal reference, with both origins away from zero and narrow cones,
    and n_min placed at, just below and just above the number of survivors."""
    rng = np.random.default_rng(seed)
    o_s = rng.uniform(-3, 3, 3)
    o_t = rng.uniform(-20, 20, 3) * [1, 1, 0.1]
    box_t = np.asarray(box_t) + np.r_[o_t[:2], 0, 0, 0, 0, 0]
    src = _source(rng, center=o_s + rng.uniform([-30, -30, -1], [30, 30, 0]), yaw=rng.uniform(-np.pi, np.pi), n=120,
                  origin=o_s)
    src = src._replace(points=np.c_[src.points[:, :3], np.arange(120)].astype(np.float32))  # feature = point id
    ref, d_yaw, _ = _literal(box_t, src, o_s, o_t, None, phi)
    box_out = np.r_[box_t[:2], box_t[2] - box_t[5] / 2 + src.box[5] / 2, src.box[3:6], float(wrap_angle(src.box[6] + d_yaw))]
    surv, inside, amb = _literal_filter_and_crop(ref.astype(np.float32), box_out, o_t, *tau)
    assume(not amb.any())
    n_min = max(0, int(surv.sum()) + n_rel)
    cfg = _paper(tau[0], tau[1], n_min, phi)
    out = simulate_target(box_t, src, (o_s, o_t), config=cfg)
    filtered = int(surv.sum()) >= n_min
    assert out.filtered == filtered
    want = (surv if filtered else np.ones_like(surv)) & inside
    got = out.points[:, 3].astype(np.int64)
    assert sorted(got.tolist()) == np.flatnonzero(want).tolist()
    np.testing.assert_allclose(out.points[:, :3], ref[got], atol=2e-5)
    np.testing.assert_allclose(out.box, box_out, atol=1e-9)
