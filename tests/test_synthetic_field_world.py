"""The ``"field"`` world and the size-shifted worlds (issue 22): cars out to 72 m whose labelable
part is distributed like the labelled cars of real KITTI frames (D-22.2), and per-dataset car
sizes from the SN literature (``car_sizes`` / ``CAR_SIZE_STATS``, D-22.1)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from simfuse.synthetic import (CAR_SIZE_STATS, WORLD_PRESETS, WorldConfig, car_sizes, generate_scene,
                               generate_scenes, sensor_preset, world_preset)
from simfuse.synthetic._layout import CAR, sample_layout

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
TINY30 = SHARED / "data" / "kitti_tiny30"
needs_tiny30 = pytest.mark.skipif(
    not (TINY30 / "label_2").is_dir(),
    reason=f"real KITTI frames not found at {TINY30} (a plain clone has no ../shared; set SIMFUSE_SHARED)")


def _layouts(world, seeds):
    return [sample_layout(np.random.default_rng(np.random.SeedSequence([s, 0])), world) for s in seeds]


def _car_distances(world, seeds):
    """(BEV distance of every car centre, cars within 27 m per scene) over the layouts."""
    ds, near = [], []
    for lay in _layouts(world, seeds):
        b = lay.car_boxes[lay.labels == CAR]
        d = np.hypot(b[:, 0], b[:, 1])
        ds.append(d)
        near.append(int((d <= 27.0).sum()))
    return np.concatenate(ds), np.array(near)


def _real_kitti_cars():
    """(distances, points per car) of the labelled Cars of the 30 real frames."""
    from simfuse.boxes import points_in_boxes
    from simfuse.io import read_kitti_labels

    dist, npts = [], []
    for lab in sorted((TINY30 / "label_2").glob("*.txt")):
        lb = read_kitti_labels(lab, TINY30 / "calib" / lab.name)
        boxes = np.array([b for b, n in zip(lb.boxes, lb.names) if n == "Car"]).reshape(-1, 7)
        if len(boxes):
            pts = np.fromfile(TINY30 / "velodyne" / f"{lab.stem}.bin", dtype=np.float32).reshape(-1, 4)
            idx = np.asarray(points_in_boxes(pts, boxes))
            npts += list(np.bincount(idx[idx >= 0], minlength=len(boxes)))
            dist += list(np.hypot(boxes[:, 0], boxes[:, 1]))
    return np.array(dist), np.array(npts)


def _labelable(scenes):
    """Distances and point counts of the cars a KITTI annotator could label: front 90 deg, >= 1 point."""
    d, n = [], []
    for s in scenes:
        b, k = s.boxes[s.labels == 1], s.num_points[s.labels == 1]
        m = (b[:, 0] > 0) & (np.abs(np.arctan2(b[:, 1], b[:, 0])) < np.pi / 4) & (k >= 1)
        d += list(np.hypot(b[m, 0], b[m, 1]))
        n += list(k[m])
    return np.array(d), np.array(n)


def _ks(a, b):
    """Two-sample Kolmogorov-Smirnov statistic."""
    grid = np.concatenate([a, b])
    fa = np.searchsorted(np.sort(a), grid, side="right") / a.size
    fb = np.searchsorted(np.sort(b), grid, side="right") / b.size
    return float(np.abs(fa - fb).max())


# ------------------------------------------------------------------------------------------
# the field world


def test_field_world_preset_and_old_worlds_unchanged():
    assert set(WORLD_PRESETS) == {"default", "hard", "field"}
    field, hard = world_preset("field"), world_preset("hard")
    # the hard world's vehicles and clutter, only the cars' count and placement differ
    differ = {f for f in WorldConfig.__dataclass_fields__ if getattr(field, f) != getattr(hard, f)}
    assert differ == {"num_cars", "car_range", "car_distance_power"}
    assert field.car_range[0] <= 4.0 and field.car_range[1] >= 70.0
    # every older world keeps power 1 and its exact random stream
    assert WorldConfig().car_distance_power == 1.0 and hard.car_distance_power == 1.0
    d, _ = _car_distances(hard, range(20))
    assert d.max() <= 27.0
    for bad in (-1.0, 3.5, float("nan")):
        with pytest.raises(ValueError, match="car_distance_power"):
            WorldConfig(car_distance_power=bad)
    with pytest.raises(TypeError, match="car_distance_power"):
        WorldConfig(car_distance_power="flat")  # type: ignore[arg-type]


def test_distance_power_draws_the_requested_density():
    """Without overlaps (one car a scene) the distances follow density r**power exactly."""
    for power in (1.0, 0.0, -0.75):
        w = WorldConfig(num_cars=(1, 1), num_poles=(0, 0), num_walls=(0, 0), num_bushes=(0, 0),
                        car_range=(4.0, 72.0), car_distance_power=power, clear_radius=0.0)
        d, _ = _car_distances(w, range(3000))
        k = power + 1.0
        u = (d ** k - 4.0 ** k) / (72.0 ** k - 4.0 ** k)  # the CDF maps them to U(0, 1)
        assert abs(np.median(u) - 0.5) < 0.04 and abs(np.percentile(u, 90) - 0.9) < 0.03, power


def test_field_world_keeps_the_near_field_of_the_hard_world():
    _, near_hard = _car_distances(world_preset("hard"), range(100, 160))
    d, near_field = _car_distances(world_preset("field"), range(100, 160))
    # measured on seeds 10000-10199: 23.5 vs 24.2 cars within 27 m; 60 scenes: s.e. ~1.1
    assert abs(near_field.mean() - near_hard.mean()) < 3.5, (near_field.mean(), near_hard.mean())
    assert d.max() > 70.0 and np.mean(d > 50.0) > 0.2


@needs_tiny30
@pytest.mark.slow
def test_field_world_labelable_cars_match_real_kitti():
    """The calibration of D-22.2, re-measured: the cars a KITTI annotator can label (front 90 deg,
    >= 1 LiDAR point) in kitti_hdl64 scans of the KITTI-sized field world, against the labelled
    Cars of 30 real KITTI frames (median 31.3 m, p90 60.1 m; 62 points median). 16 scans give
    ~210 such cars; measured on 48 (studies/field_world_calibration/field_world_calibration.py): median 34.4 m,
    p90 64.4 m, KS 0.13, 38 points median."""
    rd, rn = _real_kitti_cars()
    assert rd.size == 64 and rn.min() >= 1  # every labelled real car has points
    seeds = range(7000, 7016)
    field = world_preset("field", **car_sizes("kitti"))
    d, n = _labelable(generate_scenes("kitti_hdl64", seeds, world=field, progress=False))
    assert d.size > 150
    assert abs(np.median(d) - np.median(rd)) < 5.0, (np.median(d), np.median(rd))
    assert abs(np.percentile(d, 90) - np.percentile(rd, 90)) < 6.0
    assert _ks(d, rd) < 0.17  # the 5 % critical value at n = 64
    assert 0.5 < np.median(n) / np.median(rn) < 2.0, (np.median(n), np.median(rn))
    # area-uniform placement (the hard world's rule, on the same range and counts) does not fit
    d1, _ = _labelable(generate_scenes("kitti_hdl64", seeds, world=field.replace(car_distance_power=1.0),
                                       progress=False))
    assert _ks(d1, rd) > 0.2 and np.median(d1) > np.median(rd) + 8.0


def test_field_scene_generates_far_cars_with_points():
    sc = generate_scene("vehicle", 3, world="field")
    d = np.hypot(sc.boxes[:, 0], sc.boxes[:, 1])
    far = (d > 50.0) & (sc.labels == 1)
    assert far.any() and sc.boxes.shape[0] > 30
    # far cars are sparse but not all empty: the OS1-64 reaches them
    assert np.median(sc.num_points[far]) < np.median(sc.num_points[d < 20.0])
    assert (sc.num_points[far] > 0).any()


# ------------------------------------------------------------------------------------------
# size-shifted worlds


def test_car_size_stats_are_the_published_means():
    assert set(CAR_SIZE_STATS) == {"kitti", "nuscenes", "waymo", "lyft"}
    assert CAR_SIZE_STATS["kitti"] == (3.88, 1.63, 1.53)
    # ST3D's SIZE_RES (target - source) are reproduced exactly
    diff = lambda t, s: tuple(round(a - b, 2) for a, b in zip(CAR_SIZE_STATS[t], CAR_SIZE_STATS[s]))  # noqa: E731
    assert diff("kitti", "nuscenes") == (-0.75, -0.34, -0.2)
    assert diff("kitti", "waymo") == (-0.91, -0.49, -0.26)
    assert diff("lyft", "waymo") == (-0.07, -0.2, -0.08)
    with pytest.raises(TypeError):
        CAR_SIZE_STATS["kitti"] = (1.0, 1.0, 1.0)  # type: ignore[index]
    doc = " ".join(CAR_SIZE_STATS.__doc__.split())
    assert "Train in Germany, Test in the USA" in doc and "CVMI-Lab/ST3D" in doc


def test_car_sizes_overrides_and_errors():
    o = car_sizes("nuscenes")
    w = world_preset("field", **o)
    assert w.car_length[0] == 4.63 and w.compact_fraction == 0.0 and w.van_fraction == 0.0
    assert w.num_trucks == world_preset("field").num_trucks  # trucks / clutter untouched
    o["car_length"] = (9.0, 0.1, 8.0, 10.0)
    assert car_sizes("nuscenes")["car_length"][0] == 4.63  # a fresh dict each call
    with pytest.raises(ValueError, match="valid datasets.*nuscenes"):
        car_sizes("nuScenes")
    with pytest.raises(TypeError, match="dataset"):
        car_sizes(3)  # type: ignore[arg-type]


@pytest.mark.parametrize("dataset", ["kitti", "nuscenes", "waymo", "lyft"])
def test_size_shifted_world_measures_the_published_mean(dataset):
    """Mean GT car size over generated layouts within 3 cm of CAR_SIZE_STATS (about 1,000 cars:
    s.e. 1.4 cm in length)."""
    w = world_preset("field", **car_sizes(dataset))
    dims = np.concatenate([lay.car_boxes[lay.labels == CAR, 3:6] for lay in _layouts(w, range(20))])
    assert dims.shape[0] > 800
    mean = dims.mean(axis=0)
    assert np.all(np.abs(mean - np.array(CAR_SIZE_STATS[dataset])) < 0.03), (dataset, mean)
    assert 0.35 < dims[:, 0].std() < 0.55


def test_nuscenes_cars_are_larger_than_kitti_cars_in_scans():
    """The shift shows in the scans, not only in the boxes: the same seed, bigger boxes, more points."""
    sensor = sensor_preset("vehicle", num_beams=32, azimuth_steps=512)
    k = [generate_scene(sensor, s, world=world_preset("field", **car_sizes("kitti"))) for s in range(3)]
    n = [generate_scene(sensor, s, world=world_preset("field", **car_sizes("nuscenes"))) for s in range(3)]
    vol = lambda scs: np.mean(np.concatenate([np.prod(s.boxes[s.labels == 1, 3:6], axis=1) for s in scs]))  # noqa: E731
    assert vol(n) > 1.4 * vol(k)  # (4.63*1.97*1.73)/(3.88*1.63*1.53) = 1.63
