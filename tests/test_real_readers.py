"""The readers of the two real labelled sets (issue 25): ``kitti_tiny30`` through
:func:`simfuse.io.read_kitti_frame` and ``aimotive_pandar64`` through ``benchmarks/_aimotive.py``
— counts as the READMEs give them, the project's conventions (LiDAR / body-frame points,
``[x, y, z, dx, dy, dz, yaw]`` centre boxes, intensity in [0, 1]), every labelled car holding its
points, and the sensor heights the READMEs state. Needs ``../shared`` (or ``SIMFUSE_SHARED``).
"""

from __future__ import annotations

import os
import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from simfuse.boxes import points_in_boxes_mask
from simfuse.io import read_kitti_frame

from benchmarks._aimotive import aimotive_frame_ids, aimotive_lidar_origin, read_aimotive_frame

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
TINY30 = SHARED / "data" / "kitti_tiny30"
AIMOTIVE = SHARED / "data" / "aimotive_pandar64"
MINI = SHARED / "data" / "openpcdet_kitti_mini"
needs_tiny30 = pytest.mark.skipif(not (TINY30 / "label_2").is_dir(), reason=(
    f"real KITTI frames not found at {TINY30} (a plain clone has no ../shared; set SIMFUSE_SHARED)"))
needs_aimotive = pytest.mark.skipif(not (AIMOTIVE / "boxes").is_dir(), reason=(
    f"real aiMotive frames not found at {AIMOTIVE} (a plain clone has no ../shared; set SIMFUSE_SHARED)"))


def ground_height(points: np.ndarray, origin: np.ndarray) -> float:
    """The most populated 5 cm z bin of the points 5-25 m from the sensor (the road), metres."""
    r = np.hypot(points[:, 0] - origin[0], points[:, 1] - origin[1])
    z = points[(r > 5) & (r < 25), 2]
    h, e = np.histogram(z, bins=np.arange(z.min(), z.max() + 0.05, 0.05))
    return float(e[h.argmax()] + 0.025)


def convention_counts(points: np.ndarray, cars: np.ndarray):
    """Points inside the boxes read, and inside the same boxes under two wrong conventions: the
    centre taken for the bottom (z lowered by dz / 2) and the heading turned by 90 degrees."""
    low, turned = cars.copy(), cars.copy()
    low[:, 2] -= cars[:, 5] / 2
    turned[:, 6] += np.pi / 2
    return tuple(int(points_in_boxes_mask(points, b).sum()) for b in (cars, low, turned))


def own_fraction(points: np.ndarray, box: np.ndarray):
    """(n, share): the points above the box's bottom + 0.25 m (no road) inside its footprint grown by
    0.3 m a side and up to 0.3 m above its top, and the share of them inside the box itself."""
    grown = box.copy()
    grown[3:5] += 0.6
    bottom, top = box[2] - box[5] / 2 + 0.25, box[2] + box[5] / 2 + 0.3
    grown[2], grown[5] = (bottom + top) / 2, top - bottom
    near = points_in_boxes_mask(points, grown[None])[0]
    n = int(near.sum())
    return n, (int((near & points_in_boxes_mask(points, box[None])[0]).sum()) / n if n else float("nan"))


@pytest.fixture(scope="module")
def kitti():
    return [read_kitti_frame(TINY30, f"{i:06d}") for i in range(30)]


@pytest.fixture(scope="module")
def aimotive():
    return [read_aimotive_frame(AIMOTIVE, i) for i in aimotive_frame_ids(AIMOTIVE)]


@needs_tiny30
def test_kitti_tiny30_counts_and_conventions(kitti):
    names = Counter(n for f in kitti for n in f.names)
    assert names == {"Car": 64, "Van": 5, "Truck": 5, "Pedestrian": 12, "Cyclist": 5, "Tram": 2, "Misc": 2}
    for f in kitti:
        assert f.points.dtype == np.float32 and f.points.shape[1] == 4 and f.points.shape[0] > 10_000
        assert 0.0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 1.0  # reflectance in [0, 1]
        assert f.boxes.shape == (len(f.names), 7) and np.all(f.boxes[:, 3:6] > 0)
        assert np.all((f.boxes[:, 6] > -np.pi) & (f.boxes[:, 6] <= np.pi))
        cars = f.boxes[[n == "Car" for n in f.names]]
        if len(cars):
            # every labelled car holds its points (KITTI labels only cars the sensor saw)
            assert points_in_boxes_mask(f.points, cars).sum(1).min() >= 1, f.frame_id
    cars = [(f.points, f.boxes[[n == "Car" for n in f.names]]) for f in kitti]
    right, low, turned = np.sum([convention_counts(p, c) for p, c in cars if len(c)], axis=0)
    assert right > 1.3 * low and right > 2.0 * turned, (right, low, turned)
    shares = [s for p, c in cars for b in c for n, s in [own_fraction(p, b)] if n >= 10]
    assert len(shares) >= 50 and np.median(shares) >= 0.9 and np.percentile(shares, 10) >= 0.6


@needs_tiny30
def test_kitti_tiny30_sensor_height(kitti):
    # README: origin at the sensor, ~1.73 m above the ground
    h = [-ground_height(f.points, np.zeros(3)) for f in kitti]
    assert abs(np.median(h) - 1.73) <= 0.08 and min(h) >= 1.55 and max(h) <= 1.95, np.round(h, 3)


@pytest.mark.skipif(not (MINI / "kitti_infos_train.pkl").is_file() or not (TINY30 / "label_2").is_dir(),
                    reason=f"openpcdet_kitti_mini or kitti_tiny30 not found under {SHARED} (set SIMFUSE_SHARED)")
def test_kitti_frame_boxes_equal_openpcdet_gt_boxes_lidar():
    """Frames 000000-000005 are in both sets: OpenPCDet's own conversion (``gt_boxes_lidar`` of its
    infos) is the independent reference for the boxes read from label_2 + calib."""
    seen = set()
    for name in ("kitti_infos_train.pkl", "kitti_infos_val.pkl"):
        with open(MINI / name, "rb") as fh:
            infos = pickle.load(fh)
        for info in infos:
            idx = info["point_cloud"]["lidar_idx"]
            a = info["annos"]
            ref = np.asarray(a["gt_boxes_lidar"], np.float64).reshape(-1, 7)
            f = read_kitti_frame(TINY30, idx)
            keep = [n != "DontCare" for n in a["name"]][:ref.shape[0]]
            assert [n for n, k in zip(a["name"], keep) if k] == f.names[:ref.shape[0]]
            d = f.boxes[:ref.shape[0]] - ref
            d[:, 6] = np.mod(d[:, 6] + np.pi, 2 * np.pi) - np.pi
            assert np.abs(d).max() <= 1e-5, idx
            seen.add(idx)
    assert seen == {f"{i:06d}" for i in range(6)}, seen


@needs_aimotive
def test_aimotive_counts_and_conventions(aimotive):
    assert len(aimotive) == 35 and aimotive[0].frame_id == "frame_0033643" and aimotive[-1].frame_id == "frame_0033677"
    assert Counter(n for f in aimotive for n in f.names) == {"CAR": 175, "VAN": 70, "TRUCK": 35}
    np.testing.assert_allclose(aimotive_lidar_origin(AIMOTIVE), [1.1574, 0.0013, 1.6823], atol=1e-4)
    for f in aimotive:
        assert f.points.dtype == np.float32 and f.points.shape[1] == 4 and f.points.shape[0] > 100_000
        assert 0.0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 1.0 and f.points[:, 3].max() > 0.5  # 0-255 / 255
        assert f.boxes.shape == (len(f.names), 7) and f.track_ids.shape == (len(f.names),)
        assert np.all((f.boxes[:, 6] > -np.pi) & (f.boxes[:, 6] <= np.pi))
    per_car = [(f.frame_id, tid, n, float(np.hypot(*(b[:2] - f.origin[:2]))))
               for f in aimotive for b, nm, tid, n in zip(f.boxes, f.names, f.track_ids,
                                                            points_in_boxes_mask(f.points, f.boxes).sum(1))
               if nm == "CAR"]
    empty = [c for c in per_car if c[2] == 0]
    # every labelled car holds its points except a far, occluded track (the labels are tracked
    # through occlusion): 164 of 175 hold points, the 11 empty boxes are all beyond 60 m
    assert len(empty) <= 11 and all(c[3] > 60 for c in empty), empty
    cars = [(f.points, f.boxes[[n == "CAR" for n in f.names]]) for f in aimotive]
    right, low, turned = np.sum([convention_counts(p, c) for p, c in cars if len(c)], axis=0)
    assert right > 1.5 * low and right > 2.0 * turned, (right, low, turned)
    shares = [s for p, c in cars for b in c for n, s in [own_fraction(p, b)] if n >= 10]
    assert len(shares) >= 150 and np.median(shares) >= 0.9


@needs_aimotive
def test_aimotive_sensor_height(aimotive):
    # README: body frame with the ground near the car at z ~ 0, the LiDAR 1.6823 m up
    for f in aimotive:
        g = ground_height(f.points, f.origin)
        assert abs(g) <= 0.1 and abs(f.origin[2] - g - 1.68) <= 0.1, (f.frame_id, g)


def test_read_kitti_frame_refuses_a_scan_of_the_wrong_size(tmp_path):
    for d in ("velodyne", "label_2", "calib"):
        (tmp_path / d).mkdir()
    np.zeros(6, np.float32).tofile(tmp_path / "velodyne" / "000000.bin")
    with pytest.raises(ValueError, match="multiple of 4"):
        read_kitti_frame(tmp_path, "000000")
    with pytest.raises(ValueError, match="no scan"):
        read_kitti_frame(tmp_path, "000001")


def test_aimotive_reader_on_a_written_frame_and_its_refusals(tmp_path):
    """A frame written here: centre, extents and the quaternion's yaw come back as boxes, intensity
    is scaled to [0, 1]; a points file of the wrong shape or range is refused naming the frame."""
    import json

    for d in ("points", "boxes", "calibration"):
        (tmp_path / d).mkdir()
    rt = np.eye(4)
    rt[:3, 3] = [1.0, 0.0, 1.5]
    (tmp_path / "calibration" / "extrinsic_matrices.json").write_text(json.dumps({"RT_body_from_M_LIDAR_M": rt.tolist()}))
    yaw = 0.7
    obj = {"BoundingBox3D Origin X": 12.0, "BoundingBox3D Origin Y": -3.0, "BoundingBox3D Origin Z": 0.8,
           "BoundingBox3D Extent X": 4.5, "BoundingBox3D Extent Y": 1.9, "BoundingBox3D Extent Z": 1.5,
           "BoundingBox3D Orientation Quat W": np.cos(yaw / 2), "BoundingBox3D Orientation Quat X": 0.0,
           "BoundingBox3D Orientation Quat Y": 0.0, "BoundingBox3D Orientation Quat Z": np.sin(yaw / 2),
           "ObjectType": "CAR", "ObjectId": 7}
    (tmp_path / "boxes" / "frame_1.json").write_text(json.dumps({"CapturedObjects": [obj]}))
    np.save(tmp_path / "points" / "frame_1.npy", np.float32([[12.0, -3.0, 0.8, 255.0], [5.0, 0.0, 0.0, 51.0]]))
    assert aimotive_frame_ids(tmp_path) == ["frame_1"]
    f = read_aimotive_frame(tmp_path, "frame_1")
    np.testing.assert_allclose(f.boxes, [[12.0, -3.0, 0.8, 4.5, 1.9, 1.5, yaw]], atol=1e-12)
    np.testing.assert_allclose(f.points[:, 3], [1.0, 0.2], atol=1e-7)
    np.testing.assert_allclose(f.origin, [1.0, 0.0, 1.5])
    assert f.names == ["CAR"] and f.track_ids.tolist() == [7]
    np.save(tmp_path / "points" / "frame_1.npy", np.float32([[1.0, 2.0, 3.0]]))
    with pytest.raises(ValueError, match="frame_1.*N, 4"):
        read_aimotive_frame(tmp_path, "frame_1")
    np.save(tmp_path / "points" / "frame_1.npy", np.float32([[1.0, 2.0, 3.0, 300.0]]))
    with pytest.raises(ValueError, match="frame_1.*0-255"):
        read_aimotive_frame(tmp_path, "frame_1")
