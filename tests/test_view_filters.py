"""Beam-pattern and visibility filters (simfuse.simulation.view_filters) against their references."""

from __future__ import annotations

import numpy as np
import pytest

from simfuse.repair import RepairConfig, repair_scan
from simfuse.simulation.view_filters import (BeamPattern, Visibility, beam_pattern_mask, beam_pattern_mask_naive,
                                  visibility_mask, visibility_mask_naive)

from .helpers import WIDE
from .helpers import car_scan as _scan
from .helpers import open_memory as _memory


@pytest.mark.parametrize("seed", range(5))
def test_fast_equals_naive(seed):
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(5, 20, (300, 1)), rng.uniform(-3, 3, (300, 1)), rng.uniform(-1.8, 0.2, (300, 1)),
                rng.uniform(0, 1, (300, 1))].astype(np.float32)
    bp = BeamPattern(elevations=tuple(np.deg2rad(np.linspace(-25, 2, 64))), tolerance=np.deg2rad(0.1))
    np.testing.assert_array_equal(beam_pattern_mask(pts, np.zeros(3), bp), beam_pattern_mask_naive(pts, np.zeros(3), bp))
    vis = Visibility(az_resolution=np.deg2rad(2.0), el_resolution=np.deg2rad(2.0), depth_tol=0.2)
    np.testing.assert_array_equal(visibility_mask(pts, np.zeros(3), vis), visibility_mask_naive(pts, np.zeros(3), vis))


def test_hand_cases():
    # two points on the same ray: the far one is hidden; a point on a beam is kept, between beams dropped
    pts = np.array([[10, 0, 0, 0], [20, 0, 0, 0], [10, 5, 0, 0]], np.float32)
    keep = visibility_mask(pts, np.zeros(3), Visibility())
    assert keep.tolist() == [True, False, True]
    bp = BeamPattern(elevations=(0.0, np.deg2rad(-2.0)), tolerance=np.deg2rad(0.1))
    q = np.array([[10, 0, 0, 0], [10, 0, np.tan(np.deg2rad(-1.0)) * 10, 0], [10, 0, np.tan(np.deg2rad(-2.0)) * 10, 0]],
                 np.float32)
    assert beam_pattern_mask(q, np.zeros(3), bp).tolist() == [True, False, True]
    with pytest.raises(ValueError, match="elevations"):
        BeamPattern(elevations=())
    with pytest.raises(ValueError, match="depth_tol"):
        Visibility(depth_tol=0.0)


def test_repair_with_filters_inserts_a_subset():
    mem = _memory()
    scan, boxes, labels, scores = _scan(7)
    plain = repair_scan(scan, boxes, labels, scores, mem, config=WIDE)
    vis = repair_scan(scan, boxes, labels, scores, mem,
                      config=RepairConfig.paper(simulation=WIDE.simulation, visibility=Visibility()))
    assert 0 < vis.edit.points.shape[0] < plain.edit.points.shape[0]
    assert {tuple(r) for r in vis.edit.points.tolist()} <= {tuple(r) for r in plain.edit.points.tolist()}
    with pytest.raises(TypeError, match="config.visibility"):
        RepairConfig(visibility=0.1)
