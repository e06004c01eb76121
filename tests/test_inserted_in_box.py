"""Inserted points stay inside their own replacement box (issue 25, docs/decisions.md D-25.2).

Resampling onto the target's rays (D-11.4) put a point where a ray crossing the box met the
surface tolerance of a posed point near a face — up to ``tol`` (0.3 m) beyond that face: about 2-6 %
of the default repair's inserted points lay outside their box on real frames, by up to 0.22 m.
The resampling now ends with the step-8 crop. Checked here on random posed objects and rays
(hypothesis), on synthetic frames (hypothesis over seeds) and on every real frame of both sets.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.io import instances_from_scenes
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.repair import RepairConfig, apply_edit, repair_scan
from simfuse.simulation import Resample, resample_to_scan, scan_rays
from simfuse.simulation._resample import resample_to_scan_naive
from simfuse.synthetic import TeacherConfig, emulate_teacher

from .helpers import eq6_literal, hand_scene, in_box_literal

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
TOL = 0.01  # metres: the bound (the crop makes it 0 on simfuse's own in-box test)


def outside_distance(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(P,) metres from each point to the closed box, written out in float64 (0 inside)."""
    d = np.asarray(points, np.float64)[:, :3] - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    local = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]]
    return np.linalg.norm(np.maximum(np.abs(local) - np.asarray(box[3:6]) / 2, 0.0), axis=1)


def assert_edit_in_boxes(scan: np.ndarray, out, where: str) -> int:
    """Every inserted point of ``out.edit`` within TOL of its replacement box, and passing the
    literal closed in-box test; the replay and Eq. 6 written out reproduce the repaired scan.
    Returns the points checked."""
    e = out.edit
    assert np.array_equal(apply_edit(scan, e), out.points), where
    # Eq. 6 written out: the raw rows outside every cleared (pseudo) box, then the inserted points
    assert e.clear_regions is None and np.array_equal(eq6_literal(scan, e.clear_boxes, e.points), out.points), where
    assert np.all(out.simulated[e.rows]) and int(out.simulated.sum()) == e.n_objects, where
    for k in range(e.n_objects):
        ins = e.points[e.offsets[k]:e.offsets[k + 1]]
        d = outside_distance(ins, e.boxes[k])
        assert d.max(initial=0.0) <= TOL, (where, int(e.rows[k]), float(d.max()))
        assert in_box_literal(ins, e.boxes[k]).all(), (where, int(e.rows[k]))
        assert np.array_equal(out.boxes[e.rows[k]], e.boxes[k])
    return int(e.points.shape[0])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), tol=st.floats(0.05, 0.6), yaw=st.floats(-np.pi, np.pi),
       near_face=st.booleans())
def test_resampled_points_lie_in_the_box(seed, tol, yaw, near_face):
    """Posed points anywhere in (or on the faces of) a box, rays of a scan all around: every
    resampled point, fast and reference, inside the box. Before D-25.2 points beyond a face
    within the surface tolerance came back."""
    rng = np.random.default_rng(seed)
    centre = np.r_[rng.uniform(4, 30), rng.uniform(-10, 10), rng.uniform(-1.2, 0.2)]
    box = np.r_[centre, rng.uniform(3.5, 5.0), rng.uniform(1.6, 2.1), rng.uniform(1.3, 1.9), yaw]
    local = rng.uniform(-0.5, 0.5, (150, 3))
    if near_face:  # on the faces, where the tolerance reaches outside
        axis = rng.integers(0, 3, 150)
        local[np.arange(150), axis] = np.sign(local[np.arange(150), axis]) * 0.5
    local *= box[3:6]
    c, s = np.cos(yaw), np.sin(yaw)
    xyz = np.c_[c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]] + centre
    posed = np.c_[xyz, rng.uniform(0, 1, 150)].astype(np.float32)
    # returns behind and around the box (the real object is cleared): rays through every part of it
    far = centre + rng.uniform(-3, 3, (400, 3)) * [1, 1, 0.6]
    scan = np.c_[far * rng.uniform(1.2, 2.0, (400, 1)), rng.uniform(0, 1, 400)].astype(np.float32)
    rays = scan_rays(scan, np.zeros(3), occluder=np.zeros(400, bool))
    cfg = Resample(tol_min=min(tol, 0.3), tol_max=tol)
    for fn in (resample_to_scan, resample_to_scan_naive):
        out = fn(posed, box, rays, cfg)
        assert outside_distance(out, box).max(initial=0.0) == 0.0 and in_box_literal(out, box).all(), fn.__name__


@pytest.fixture(scope="module")
def hand_memory():
    scenes = [hand_scene(s, n_boxes=4) for s in range(20)]
    return ObjectMemory.build(instances_from_scenes(scenes), MemoryConfig(index="exact"), progress=False)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(1000, 10**6))
def test_synthetic_frames_insert_inside_their_boxes(hand_memory, seed):
    """Synthetic frames (cars of points filling their boxes, ground clutter), the emulated teacher,
    the default repair (built-in thresholds) and the paper's gate with resampling: every inserted
    point inside its replacement box."""
    scene = hand_scene(seed, n_boxes=4, n_clutter=400)
    pl = emulate_teacher(scene, seed=seed, config=TeacherConfig(recall_max=1.0))
    for cfg in (RepairConfig(), RepairConfig.paper(resample=Resample())):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an uncalibrated memory: the documented built-in thresholds
            out = repair_scan(scene.points, pl.boxes, pl.labels, pl.scores, hand_memory, origin=scene.origin,
                              config=cfg)
        assert_edit_in_boxes(scene.points, out, f"seed {seed} {cfg.gate}")


def _real_sets():
    from benchmarks.real_cross_sensor import aimotive_scenes, kitti_scenes

    return {"kitti": kitti_scenes(SHARED), "aimotive": aimotive_scenes(SHARED)}


@pytest.mark.slow
@pytest.mark.skipif(not (SHARED / "data" / "kitti_tiny30").is_dir() or not (SHARED / "data" / "aimotive_pandar64").is_dir(),
                    reason=f"real kitti_tiny30 / aimotive_pandar64 not found under {SHARED / 'data'} "
                           "(a plain clone has no ../shared; set SIMFUSE_SHARED)")
def test_every_real_frame_inserts_inside_its_boxes():
    """Both directions, every target frame, the emulated teacher (non-car objects as clutter), the
    default repair: the Eq. 6 replay and every inserted point inside its replacement box. The
    memory is uncalibrated (built-in thresholds): the invariant is the simulation's, not the gate's."""
    sets = _real_sets()
    checked = 0
    for src, tgt in (("kitti", "aimotive"), ("aimotive", "kitti")):
        memory = ObjectMemory.build(instances_from_scenes(sets[src]), progress=False)
        for i, scene in enumerate(sets[tgt]):
            pl = emulate_teacher(scene, seed=i, config=TeacherConfig(fp_prob=1.0))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = repair_scan(scene.points, pl.boxes, pl.labels, pl.scores, memory, origin=scene.origin)
            checked += assert_edit_in_boxes(scene.points, out, f"{src}->{tgt} {scene.frame_id}")
    assert checked > 20_000  # the check saw the inserted objects


def test_a_surface_on_the_face_keeps_one_point_per_ray():
    """A posed wall lying on the box's front face (a tight label), rays crossing it obliquely: the
    earliest posed point within the tolerance of a ray has its foot in front of the face, outside
    the box. D-25.2 clamps that depth onto the face (1 mm inside) instead of dropping the point, so
    every ray keeps its point, as the sampling density of the target asks (D-11.4)."""
    box = np.array([10.0, 0, 0, 0.2, 4.2, 1.2, 0])  # front face at x = 9.9
    wall = np.array([[9.9, y, z, 0.5] for y in np.linspace(-2, 2, 81) for z in np.linspace(-0.5, 0.5, 21)],
                    np.float32)
    ys, zs = np.linspace(-3.6, 3.6, 9), np.linspace(-1.0, 1.0, 5)
    scan = np.array([[20.0, y, z, 0.1] for y in ys for z in zs], np.float32)  # returns behind the wall
    rays = scan_rays(scan, np.zeros(3), occluder=np.zeros(scan.shape[0], bool))
    cfg = Resample(tol_min=0.2, tol_max=0.3)
    for fn in (resample_to_scan, resample_to_scan_naive):
        out = fn(wall, box, rays, cfg)
        assert out.shape[0] == scan.shape[0], fn.__name__  # every ray crosses the wall
        assert in_box_literal(out, box).all()
        np.testing.assert_allclose(out[:, 0], 9.901, atol=2e-4)  # on the face, FACE_MARGIN inside
