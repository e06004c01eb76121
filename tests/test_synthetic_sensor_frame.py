"""``SensorConfig(frame="sensor")``: a sweep and its boxes in the sensor's own tilted frame
(docs/decisions.md D-22.31), the frame Pi3DET's drone and quadruped frames come in."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes_mask
from simfuse.synthetic import PRESETS, SensorConfig, generate_scene, sensor_preset
from simfuse.synthetic.world import _attitude_matrix, _to_sensor_frame

angles = st.one_of(st.floats(-0.5, 0.5, allow_nan=False), st.floats(-0.1, 0.1, allow_nan=False))


def _elevation(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, np.float64)
    return np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))


def test_frame_is_validated_and_level_by_default():
    assert all(cfg.frame == "level" for cfg in PRESETS.values())
    with pytest.raises(ValueError, match=r"frame: expected one of \('level', 'sensor'\), got 'tilted'"):
        SensorConfig(frame="tilted")
    assert sensor_preset("drone_pi3det", frame="sensor").frame == "sensor"


@pytest.mark.parametrize("name, seed", [("quadruped_pi3det", 3), ("drone_pi3det", 11)])
def test_sensor_frame_scene_is_the_level_scene_turned_by_the_sweep_attitude(name, seed):
    """Same preset, same seed: the same sweep (height, attitude, returns), its points and boxes
    turned by ``A = Ry(pitch) Rx(roll)``; sizes kept; the in-box counts are those of the turned
    scan (an upright box no longer holds every point of a tilted car: the label inconsistency
    Pi3DET's converted labels carry too)."""
    lv = generate_scene(name, seed)
    sf = generate_scene(sensor_preset(name, frame="sensor"), seed)
    assert (sf.sensor_height, sf.roll, sf.pitch) == (lv.sensor_height, lv.roll, lv.pitch)
    assert abs(sf.roll) + abs(sf.pitch) > np.radians(0.5)  # a sweep that is tilted at all
    a = _attitude_matrix(lv.roll, lv.pitch)
    assert sf.points.shape == lv.points.shape and lv.boxes.shape[0] > 0
    np.testing.assert_allclose(sf.points[:, :3], lv.points[:, :3].astype(np.float64) @ a, atol=2e-4)
    np.testing.assert_array_equal(sf.points[:, 3], lv.points[:, 3])
    np.testing.assert_allclose(sf.boxes[:, :3], lv.boxes[:, :3] @ a, atol=1e-9)
    np.testing.assert_array_equal(sf.boxes[:, 3:6], lv.boxes[:, 3:6])
    np.testing.assert_allclose(sf.clutter_boxes[:, :3], lv.clutter_boxes[:, :3] @ a, atol=1e-9)
    np.testing.assert_array_equal(sf.num_points, points_in_boxes_mask(sf.points, sf.boxes).sum(1))
    # the sweep's own frame is where the beams have their nominal elevations; the level frame is not
    beams = sensor_preset(name).beam_elevations
    off = lambda p: np.abs(_elevation(p[:, :3])[:, None] - beams[None]).min(1).max()  # noqa: E731
    assert off(sf.points) < 1e-4
    assert off(lv.points) > np.radians(0.3)


def test_level_frame_scenes_are_unchanged_by_the_field():
    """``frame="level"`` spelled out is the preset itself: the same scene bit for bit."""
    a = generate_scene("vehicle", 4)
    b = generate_scene(sensor_preset("vehicle", frame="level"), 4)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.boxes, b.boxes)


def test_to_sensor_frame_hand_cases():
    box = np.array([[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    p, b = _to_sensor_frame(np.array([[10.0, 0.0, 0.0]]), box, 0.0, 0.0)
    np.testing.assert_allclose(p, [[10.0, 0.0, 0.0]])
    np.testing.assert_allclose(b, box)
    # pitch > 0 tilts the beams down, so in the sensor's frame a level point ahead lies higher
    p, b = _to_sensor_frame(np.array([[10.0, 0.0, 0.0]]), box, 0.0, np.radians(2.0))
    assert p[0, 2] == pytest.approx(10.0 * np.sin(np.radians(2.0)))
    assert b[0, 6] == pytest.approx(0.0, abs=1e-12) and b[0, 2] > -1.0
    # a roll leaves a heading along x where it is; a pitch leaves a heading along y where it is
    _, b = _to_sensor_frame(np.zeros((0, 3)), box, np.radians(5.0), 0.0)
    assert b[0, 6] == pytest.approx(0.0, abs=1e-12)
    yb = box.copy()
    yb[0, 6] = np.pi / 2
    _, b = _to_sensor_frame(np.zeros((0, 3)), yb, 0.0, np.radians(5.0))
    assert b[0, 6] == pytest.approx(np.pi / 2, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(angles, angles, st.integers(0, 2 ** 31 - 1))
def test_to_sensor_frame_is_a_rotation_and_keeps_boxes_upright(roll, pitch, seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 20, (30, 3))
    boxes = np.c_[rng.normal(0, 20, (5, 3)), rng.uniform(1, 5, (5, 3)), rng.uniform(-np.pi, np.pi, 5)]
    p, b = _to_sensor_frame(pts, boxes, roll, pitch)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), np.linalg.norm(pts, axis=1), rtol=1e-12)
    d0 = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(p[:, None] - p[None], axis=-1), d0, atol=1e-9)
    np.testing.assert_array_equal(b[:, 3:6], boxes[:, 3:6])
    # each box centre moves with the points; its yaw is the turned heading's direction in xy
    np.testing.assert_allclose(b[:, :3], _to_sensor_frame(boxes[:, :3], np.zeros((0, 7)), roll, pitch)[0], atol=1e-12)
    head = np.c_[np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(5)] @ _attitude_matrix(roll, pitch)
    np.testing.assert_allclose(np.cos(b[:, 6]) * head[:, 1] - np.sin(b[:, 6]) * head[:, 0], 0.0, atol=1e-12)
    assert np.all(np.cos(b[:, 6]) * head[:, 0] + np.sin(b[:, 6]) * head[:, 1] > 0)
    assert np.all(np.abs(b[:, 6]) <= np.pi)
    # Pi3DET's yaw term (the z Euler angle of the rotation, convert_boxes_from_vir_to_n) agrees to
    # second order in the attitude for platform attitudes (<= 0.1 rad), as the docstring says
    from scipy.spatial.transform import Rotation

    ez = Rotation.from_matrix(_attitude_matrix(roll, pitch).T).as_euler("xyz")[-1]
    gap = np.abs(np.angle(np.exp(1j * (b[:, 6] - boxes[:, 6] - ez))))
    if max(abs(roll), abs(pitch)) <= 0.1:
        assert np.all(gap <= 0.51 * (roll ** 2 + pitch ** 2) + 1e-12)
