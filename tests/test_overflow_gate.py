"""The verified gate's opt-in overflow test (D-25.10): a car-sized pseudo box set on the floor of a
van or truck has the vehicle's body above its roof; ``VerifiedGate(max_overflow=...)`` rejects it.
Hand cases at the boundaries of :func:`simfuse.gate.overflow_share`, the gate with and without the
field, its reference, the calibration it stays out of, and the real aiMotive vans (skipped without
``../shared``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from simfuse.gate import OVERFLOW_BAND, VerifiedGate, calibrate, overflow_share
from simfuse.gate._verified import verified_query
from simfuse.gate._verified_naive import verified_query_naive
from simfuse.repair import RepairConfig

from .test_verified_gate import OPEN, _car, _frames, _memory, _scan

BOX = np.array([[0.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0]])  # bottom face at z = 0, top at 1.5


def _pts(*zs, x=0.0, y=0.0):
    return np.array([[x, y, z] for z in zs], np.float64)  # float64: the boundaries are exact


def test_overflow_share_hand_cases_at_the_boundaries():
    # on the top face: inside (closed box), not above
    assert overflow_share(_pts(1.0, 1.5), BOX).tolist() == [0.0]
    # exactly top + band: above (closed band); just beyond it: ignored
    assert overflow_share(_pts(1.0, 1.5 + OVERFLOW_BAND), BOX)[0] == pytest.approx(0.5)
    assert overflow_share(_pts(1.0, 1.5 + OVERFLOW_BAND + 1e-3), BOX).tolist() == [0.0]
    # the car's own roof just above the top (a teacher's top-face error) does not count, up to the gap
    assert overflow_share(_pts(1.0, 1.5 + 0.3 - 1e-3), BOX, gap=0.3).tolist() == [0.0]
    assert overflow_share(_pts(1.0, 1.5 + 0.3 + 1e-3), BOX, gap=0.3)[0] == pytest.approx(0.5)
    assert overflow_share(_pts(1.0, 1.75), BOX, gap=0.25).tolist() == [0.0]  # exactly top + gap: not above
    assert overflow_share(_pts(1.0, 1.75), BOX)[0] == pytest.approx(0.5)  # default gap 0
    for bad in (-0.1, OVERFLOW_BAND, OVERFLOW_BAND + 1):
        with pytest.raises(ValueError, match="gap"):
            overflow_share(_pts(1.0), BOX, gap=bad)
    # ground: at or below bottom + ground_margin the point is not the body
    assert overflow_share(_pts(0.2, 2.0), BOX).tolist() == [1.0]
    assert overflow_share(_pts(0.2001, 2.0), BOX)[0] == pytest.approx(0.5)
    assert overflow_share(_pts(0.1, 2.0), BOX, ground_margin=0.05)[0] == pytest.approx(0.5)
    # nothing in the column: 0 (a box on nothing is the other checks' business)
    assert overflow_share(np.zeros((0, 3), np.float32), BOX).tolist() == [0.0]
    assert overflow_share(_pts(1.0, 2.0, x=2.01), BOX).tolist() == [0.0]  # beyond the footprint
    # the footprint turns with the box: (1.9, 0) is inside a box along x, outside one along y
    turned = BOX.copy()
    turned[0, 6] = np.pi / 2
    p = _pts(1.0, 2.0, x=1.9)
    assert overflow_share(p, BOX)[0] == pytest.approx(0.5) and overflow_share(p, turned)[0] == 0.0
    # one value per box, the band a parameter
    two = np.vstack([BOX, BOX + [10, 0, 0, 0, 0, 0, 0]])
    np.testing.assert_allclose(overflow_share(_pts(1.0, 2.0, 2.4), two), [2 / 3, 0.0])
    np.testing.assert_allclose(overflow_share(_pts(1.0, 2.0, 2.4), BOX, band=0.6), [0.5])


def test_max_overflow_validation_and_fingerprint():
    assert VerifiedGate().max_overflow is None
    assert VerifiedGate(max_overflow=0).max_overflow == 0.0 and VerifiedGate(max_overflow=1).max_overflow == 1.0
    for bad in (-0.01, 1.01, float("nan")):
        with pytest.raises(ValueError, match="config.max_overflow"):
            VerifiedGate(max_overflow=bad)
    with pytest.raises(TypeError, match="config.max_overflow"):
        VerifiedGate(max_overflow="0.1")
    assert VerifiedGate().overflow_gap == 0.0 and VerifiedGate(overflow_gap=0.3).overflow_gap == 0.3
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="config.overflow_gap"):
            VerifiedGate(max_overflow=0.1, overflow_gap=bad)
    # unset, it leaves the 0.1 fingerprint alone; set, it names a different repair
    assert RepairConfig(gate=VerifiedGate(max_overflow=None)).fingerprint() == RepairConfig().fingerprint()
    assert RepairConfig(gate=VerifiedGate(max_overflow=0.1)).fingerprint() != RepairConfig().fingerprint()
    assert (RepairConfig(gate=VerifiedGate(max_overflow=0.1)).fingerprint()
            != RepairConfig(gate=VerifiedGate(max_overflow=0.2)).fingerprint())
    assert (RepairConfig(gate=VerifiedGate(max_overflow=0.1)).fingerprint()
            != RepairConfig(gate=VerifiedGate(max_overflow=0.1, overflow_gap=0.3)).fingerprint())
    assert RepairConfig(gate=VerifiedGate(overflow_gap=0.3)).fingerprint() == RepairConfig().fingerprint()  # unread
    # the calibration does not depend on it
    assert VerifiedGate(max_overflow=0.1).signature() == VerifiedGate().signature()


def _van_case(seed=0):
    """A car and a car-sized pseudo box on the floor of a 2.3 m high van (its sides inside the
    box's footprint, as when a teacher's box cuts through the van)."""
    rng = np.random.default_rng(seed)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 3.0, -0.9, 4.2, 1.8, 1.5, 0.3])
    van = np.array([14.0, -4.0, -0.5, 5.2, 1.7, 2.3, -0.2])
    pts = _scan(rng, [car, van])
    on_van = np.r_[van[:2], van[2] - van[5] / 2 + 0.75, 4.2, 1.8, 1.5, van[6]]
    return memory, pts, np.stack([car, on_van])


def test_max_overflow_rejects_the_box_on_a_van_and_keeps_the_car():
    memory, pts, boxes = _van_case()
    share = overflow_share(pts, boxes)
    assert share[0] < 0.02 and share[1] > 0.3  # sky above the car, the van's body above the box
    base = VerifiedGate(thresholds=OPEN).query(memory, pts, boxes)
    assert base.accepted.tolist() == [True, True]  # without the test the van's box passes (the defect)
    cut = VerifiedGate(thresholds=OPEN, max_overflow=0.1).query(memory, pts, boxes)
    assert cut.accepted.tolist() == [True, False]
    assert cut.index[1] == -1 and cut.label[1] == 0 and np.all(cut.shift[1] == 0)
    # the rejected row's signals are still reported; the kept row is answered as before
    assert cut.coverage[1] == base.coverage[1] and cut.support[1] == base.support[1]
    np.testing.assert_array_equal(cut.shift[0], base.shift[0])
    assert cut.index[0] == base.index[0]
    # the boundary: a share equal to the limit passes, one just above it does not
    at = VerifiedGate(thresholds=OPEN, max_overflow=float(share[1])).query(memory, pts, boxes)
    below = VerifiedGate(thresholds=OPEN, max_overflow=float(np.nextafter(share[1], 0.0))).query(memory, pts, boxes)
    assert at.accepted.tolist() == [True, True] and below.accepted.tolist() == [True, False]


@pytest.mark.parametrize("gap", [0.0, 0.3])
@pytest.mark.parametrize("limit", [0.0, 0.1, 0.5, 1.0])
def test_max_overflow_fast_equals_naive(limit, gap):
    memory, pts, boxes = _van_case(seed=3)
    cfg = VerifiedGate(thresholds=OPEN, max_overflow=limit, overflow_gap=gap)
    fast = verified_query(memory, pts, boxes, np.zeros(3), cfg)
    naive = verified_query_naive(memory, pts, boxes, np.zeros(3), cfg)
    for f in ("accepted", "index", "label", "support"):
        np.testing.assert_array_equal(getattr(fast, f), getattr(naive, f), err_msg=f)
    np.testing.assert_allclose(fast.shift, naive.shift, atol=1e-9)
    assert fast.accepted[0] and fast.accepted[1] == (limit >= overflow_share(pts, boxes[1:], gap=gap)[0])


def test_calibration_ignores_max_overflow_and_serves_any_value(monkeypatch):
    import simfuse.gate._verified as fast

    rng = np.random.default_rng(5)
    frames = _frames(rng, 6)
    memory = _memory(rng, [(4.2, 1.8, 1.5)], n_frames=6)
    kw = dict(strict=False, min_positives=3, negative_weight=0.5, progress=False)
    plain = calibrate(memory, frames, **kw)

    def never(*a, **k):
        raise AssertionError("the calibration must fit its signals without the overflow test")

    monkeypatch.setattr(fast, "overflow_share", never)
    cut = calibrate(memory, frames, gate=VerifiedGate(max_overflow=0.05), **kw)
    assert plain.calibration.thresholds == cut.calibration.thresholds
    assert plain.calibration.counts == cut.calibration.counts
    m, pts, boxes = _van_case()
    with pytest.raises(AssertionError, match="without the overflow"):  # the patch bites where the test applies
        VerifiedGate(max_overflow=0.1).query(plain, pts, boxes)
    monkeypatch.undo()
    # a memory calibrated for the default gate answers a max_overflow gate without a compatibility error
    VerifiedGate(max_overflow=0.1).query(plain, pts, boxes)


SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
AIMOTIVE = SHARED / "data" / "aimotive_pandar64"


@pytest.mark.skipif(not AIMOTIVE.is_dir(), reason=f"real aiMotive frames not found under {AIMOTIVE} "
                                                  "(set SIMFUSE_SHARED to the shared folder)")
def test_real_aimotive_cars_pass_and_car_sized_boxes_on_vans_fail():
    """On real Pandar64 frames the labelled cars have (almost) nothing above them and a car-sized
    box on a van's floor, centred on the van, has its body above: the signal D-25.10 measured."""
    import sys

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root))
    try:
        from benchmarks._aimotive import aimotive_frame_ids, read_aimotive_frame
    finally:
        sys.path.remove(str(root))
    cars, vans = [], []
    for fid in aimotive_frame_ids(AIMOTIVE)[::5]:
        f = read_aimotive_frame(AIMOTIVE, fid)
        names = np.asarray(f.names)
        cars.append(overflow_share(f.points, f.boxes[names == "CAR"]))
        v = f.boxes[names == "VAN"].copy()
        v[:, 2] += -v[:, 5] / 2 + 0.8  # a 1.6 m car box on the van's floor
        v[:, 3:6] = [4.3, 1.85, 1.6]
        vans.append(overflow_share(f.points, v))
    cars, vans = np.concatenate(cars), np.concatenate(vans)
    assert cars.size >= 20 and vans.size >= 5
    assert np.mean(cars <= 0.1) >= 0.9
    assert np.mean(vans > 0.1) >= 0.8
