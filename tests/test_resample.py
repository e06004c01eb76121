"""Target-faithful replacement (issue 11 item 3): resampling onto the target scan's rays, the
box-extent angular window, against references and hand cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simfuse._rays import scan_rays, slab
from simfuse.memory import SourceInstance
from simfuse.repair import RepairConfig
from simfuse.simulation import (Resample, SimulationConfig, box_angular_extent, resample_to_scan,
                                simulate_target)
from simfuse.simulation._resample import resample_to_scan_naive


def _plane(x, ys, zs, feat=0.5):
    return np.array([[x, y, z, feat] for y in ys for z in zs], np.float32)


def test_resample_puts_one_point_per_ray_on_the_surface():
    # a dense posed wall at x = 10 (2 cm spacing); the scan's rays: a coarse 7 x 5 grid of returns
    # on the ground far behind (the real object is gone, the rays are what the sensor sampled)
    posed = _plane(10.0, np.linspace(-1, 1, 101), np.linspace(-0.5, 0.5, 51))
    box = np.array([10.0, 0, 0, 0.2, 2.2, 1.2, 0])
    scan = _plane(30.0, np.linspace(-2.4, 2.4, 7), np.linspace(-1.2, 1.2, 5))
    out = resample_to_scan(posed, box, scan_rays(scan, np.zeros(3)))
    assert out.shape == (35, 4)  # every ray crosses the wall: one point each
    assert np.allclose(out[:, 0], 10.0, atol=0.03) and np.allclose(out[:, 3], 0.5)
    # each inserted point lies on its ray
    d = scan[:, :3] / np.linalg.norm(scan[:, :3], axis=1, keepdims=True)
    o = out[:, :3] / np.linalg.norm(out[:, :3], axis=1, keepdims=True)
    assert np.all(np.max(o.astype(np.float64) @ d.T.astype(np.float64), axis=1) > 1 - 1e-6)


def test_resample_occlusion_by_kept_points_only():
    posed = _plane(10.0, np.linspace(-1, 1, 41), np.linspace(-0.5, 0.5, 21))
    box = np.array([10.0, 0, 0, 0.2, 2.2, 1.2, 0])
    front = _plane(6.0, np.linspace(-0.6, 0.6, 3), [0.0])  # something 4 m in front of the surface
    assert resample_to_scan(posed, box, scan_rays(front, np.zeros(3))).shape[0] == 0
    # the same returns inside a cleared (Eq. 6) box are not occluders: the surface is inserted
    cleared = scan_rays(front, np.zeros(3), occluder=np.zeros(3, bool))
    assert resample_to_scan(posed, box, cleared).shape[0] == 3


@pytest.mark.parametrize("seed", range(5))
def test_resample_matches_naive(seed):
    rng = np.random.default_rng(seed)
    centre = np.r_[rng.uniform(6, 25), rng.uniform(-8, 8), -0.8]
    box = np.r_[centre, 4.0, 1.8, 1.5, rng.uniform(-np.pi, np.pi)]
    posed = np.c_[centre + rng.uniform(-1, 1, (12, 3)) * [2.0, 0.9, 0.7], rng.uniform(0, 1, 12)].astype(np.float32)
    scan = np.c_[rng.uniform(-30, 30, (400, 2)), rng.uniform(-2, 1, 400), rng.uniform(0, 1, 400)].astype(np.float32)
    occ = rng.random(400) < 0.5
    rays = scan_rays(scan, np.zeros(3), occluder=occ)
    cfg = Resample(tol_max=0.6, tol_min=0.3)
    fast = resample_to_scan(posed, box, rays, cfg)
    ref = resample_to_scan_naive(posed, box, rays, cfg)
    order = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    assert fast.shape == ref.shape and np.allclose(order(fast), order(ref), atol=1e-5)


def test_resample_config_validation():
    with pytest.raises(ValueError, match="tol_max"):
        Resample(tol_min=0.3, tol_max=0.1)
    with pytest.raises(ValueError, match="neighbours"):
        Resample(neighbours=0)
    with pytest.raises(TypeError, match="config.resample"):
        RepairConfig(resample=0.2)


def test_box_cone_keeps_a_near_car_whole():
    """A car 4 m away spans about +-30 deg of azimuth: the fixed 15 deg cone cuts it to its middle."""
    rng = np.random.default_rng(0)
    src_box = np.array([4.0, 0.0, -0.9, 4.2, 1.8, 1.5, math.pi / 2])
    local = rng.uniform(-0.5, 0.5, (300, 3)) * src_box[3:6]
    c, s = math.cos(src_box[6]), math.sin(src_box[6])
    pts = np.c_[local[:, 0] * c - local[:, 1] * s + 4.0, local[:, 0] * s + local[:, 1] * c, local[:, 2] - 0.9]
    inst = SourceInstance(pts.astype(np.float32), src_box, 1, np.zeros(3), "s", 0)
    fixed = SimulationConfig(heading="pseudo", tau_az=math.radians(15), n_min=8)
    boxed = SimulationConfig(heading="pseudo", tau_az=math.radians(15), n_min=8, cone="box")
    n_fixed = simulate_target(src_box, inst, (np.zeros(3), np.zeros(3)), config=fixed).points.shape[0]
    n_box = simulate_target(src_box, inst, (np.zeros(3), np.zeros(3)), config=boxed).points.shape[0]
    assert n_box == 300 and n_fixed < 200
    # far away the box cone is the fixed one (the extent is smaller than tau)
    far = src_box + [36.0, 0, 0, 0, 0, 0, 0]
    inst_far = SourceInstance((pts + [36.0, 0, 0]).astype(np.float32), far, 1, np.zeros(3), "s", 0)
    a = simulate_target(far, inst_far, (np.zeros(3), np.zeros(3)), config=fixed).points
    b = simulate_target(far, inst_far, (np.zeros(3), np.zeros(3)), config=boxed).points
    assert np.array_equal(a, b)
    ext = box_angular_extent(src_box, src_box[:3], np.zeros(3))
    assert math.degrees(ext[0]) == pytest.approx(math.degrees(math.atan2(2.1, 4.0 - 0.9)), abs=0.01)
    with pytest.raises(ValueError, match="config.cone"):
        SimulationConfig(cone="wide")


def test_slab_hand_cases():
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])
    hit, t_in = slab(d, np.zeros(3), np.array([10.0, 0, 0, 2, 2, 2, 0]))
    assert hit.tolist() == [True, False, False] and t_in[0] == pytest.approx(9.0)
