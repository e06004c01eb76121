"""The synthetic world against one real KITTI frame (HDL-64E, training sample 000008).

The real frame is cropped to the left camera's field of view; the crop is estimated from the real
points themselves (azimuth range, lowest ``z / x``) and applied to the synthetic points too. Cars
whose box corners leave that crop are truncated in the real frame and are not compared.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from simfuse.boxes import points_in_boxes
from simfuse.synthetic import generate_scene_from_boxes, sensor_preset

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
FRAME = SHARED / "data" / "kitti_000008"

pytestmark = pytest.mark.skipif(
    not (FRAME / "points.npy").is_file(),
    reason=f"real KITTI frame not found at {FRAME} (a plain clone has no ../shared; set SIMFUSE_SHARED)",
)

KITTI_HEIGHT = 1.73  # HDL-64E above the road (KITTI setup)


@pytest.fixture(scope="module")
def real():
    pts = np.load(FRAME / "points.npy").astype(np.float64)
    boxes = np.load(FRAME / "boxes.npy")
    counts = np.load(FRAME / "num_points.npy")
    az = np.arctan2(pts[:, 1], pts[:, 0])
    crop = (az.min(), az.max(), (pts[:, 2] / pts[:, 0]).min())
    return pts, boxes, counts, crop


def _crop(points, crop):
    az_lo, az_hi, zx_lo = crop
    x = points[:, 0]
    az = np.arctan2(points[:, 1], x)
    keep = (x > 0) & (az >= az_lo) & (az <= az_hi) & (points[:, 2] >= zx_lo * x)
    return points[keep]


def _corners(b):
    c, s = np.cos(b[6]), np.sin(b[6])
    out = []
    for sx in (-0.5, 0.5):
        for sy in (-0.5, 0.5):
            for sz in (-0.5, 0.5):
                lx, ly = sx * b[3], sy * b[4]
                out.append((b[0] + c * lx - s * ly, b[1] + s * lx + c * ly, b[2] + sz * b[5]))
    return np.array(out)


def _truncated(boxes, crop):
    return np.array([len(_crop(_corners(b), crop)) < 8 for b in boxes])


def test_real_frame_convention(real):
    pts, boxes, counts, _ = real
    idx = np.asarray(points_in_boxes(pts, boxes))
    assert np.array_equal(np.bincount(idx[idx >= 0], minlength=len(boxes)), counts)


def test_points_per_car_within_factor_two_of_kitti(real):
    pts, boxes, counts, crop = real
    trunc = _truncated(boxes, crop)
    assert (~trunc).sum() >= 3  # 4 of the 6 cars are fully inside the camera crop
    cfg = sensor_preset("kitti_hdl64", attitude_std=0.0)  # the real frame is level
    syn = []
    for seed in range(4):  # car shapes / paint are random: take the median over a few draws
        sc = generate_scene_from_boxes(cfg, boxes, seed)
        q = _crop(sc.points, crop)
        idx = np.asarray(points_in_boxes(q, sc.boxes))
        syn.append(np.bincount(idx[idx >= 0], minlength=len(boxes)))
    syn = np.median(np.array(syn), axis=0)
    ratio = syn / counts
    ranges = np.hypot(boxes[:, 0], boxes[:, 1])
    msg = ", ".join(f"{r:.1f} m: real {c} syn {s:.0f}{' (truncated)' if t else ''}"
                    for r, c, s, t in zip(ranges, counts, syn, trunc))
    assert np.all((ratio[~trunc] > 0.5) & (ratio[~trunc] < 2.0)), msg


def _ring_spacing(points, boxes, height, r_lo=6.0, r_hi=12.0):
    """Radial spacing of consecutive ground rings: ground points away from cars, in 1-degree sectors,
    split into rings at radial gaps > 6 cm; returns the median spacing between ring centres."""
    big = boxes.copy()
    big[:, 3:6] += 1.0
    free = np.asarray(points_in_boxes(points, big)) < 0
    g = points[free & (np.abs(points[:, 2] + height) < 0.25)]
    r = np.hypot(g[:, 0], g[:, 1])
    az = np.degrees(np.arctan2(g[:, 1], g[:, 0]))
    gaps = []
    for a0 in np.arange(-40.0, 40.0, 1.0):
        rs = np.sort(r[(az >= a0) & (az < a0 + 1) & (r >= r_lo) & (r <= r_hi)])
        if rs.size < 10:
            continue
        rings = [x for x in np.split(rs, np.flatnonzero(np.diff(rs) > 0.06) + 1) if x.size >= 2]
        gaps.extend(np.diff([x.mean() for x in rings]))
    assert len(gaps) > 30, "too few ground rings found"
    return float(np.median(gaps))


def test_ground_ring_spacing_matches_kitti(real):
    pts, boxes, _, crop = real
    real_spacing = _ring_spacing(pts, boxes, KITTI_HEIGHT)
    sc = generate_scene_from_boxes(sensor_preset("kitti_hdl64", attitude_std=0.0), boxes, 0)
    syn_spacing = _ring_spacing(_crop(sc.points.astype(np.float64), crop), sc.boxes, sc.sensor_height)
    # measured: real 0.34 m, synthetic 0.37 m (uniform 0.515 deg lower block vs the real sensor's
    # slightly uneven ~0.48 deg); 20 % tolerance
    assert abs(syn_spacing / real_spacing - 1) < 0.2, (real_spacing, syn_spacing)


def test_azimuth_spacing_matches_kitti(real):
    """The preset's 2000 steps reproduce the real ring's ~0.18 deg point spacing."""
    pts, _, _, _ = real
    el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    band = (el > -6.1) & (el < -5.9) & (np.abs(az) < 20)
    d = np.diff(np.sort(az[band]))
    real_step = np.median(d[d > 0.12])  # spacing within a ring (smaller gaps are between two rings)
    assert abs(360.0 / sensor_preset("kitti_hdl64").azimuth_steps / real_step - 1) < 0.05, real_step
