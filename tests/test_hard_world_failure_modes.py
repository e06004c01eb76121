"""The real-sensor failure modes of issue 11 reproduce on the ``"hard"`` synthetic world with
the paper's repair: its gate (``RepairConfig.paper()``, ``MemoryConfig()``: delta_1 = 0.98,
delta_n = 0.95) and the measured Target Simulation preset of the pair.

These tests pin the *problem*, not a fix: each asserts that a failure is clearly present (well
outside the issue's goals), with margins below the values measured on these seeds (in comments).
The default ``RepairConfig()`` (the verified configuration since docs/decisions.md D-11.18) fixes
some of them; the tests therefore run on ``RepairConfig.paper()``, the paper-faithful config.
"""

from __future__ import annotations

from typing import Dict, List

import numpy as np
import pytest

from simfuse import (MemoryConfig, ObjectMemory, RepairConfig, iou_3d, points_in_boxes_mask, repair_scan,
                     simulation_preset)
from simfuse.io import instances_from_scenes
from simfuse.synthetic import emulate_teacher, generate_scenes

pytestmark = pytest.mark.slow


def _transfer(source: str, target: str, n_source: int, n_target: int) -> List[Dict]:
    """One row per pseudo box of ``n_target`` hard-world target scenes, repaired with a memory of
    ``n_source`` hard-world source scenes."""
    memory = ObjectMemory.build(instances_from_scenes(generate_scenes(source, range(n_source), world="hard",
                                                                      progress=False)),
                                config=MemoryConfig(), progress=False)
    config = RepairConfig.paper(simulation=simulation_preset(source, target))
    rows = []
    for i, sc in enumerate(generate_scenes(target, range(300_000, 300_000 + n_target), world="hard", progress=False)):
        pl = emulate_teacher(sc, seed=i)
        r = repair_scan(sc.points, pl.boxes, pl.labels, pl.scores, memory, origin=sc.origin, config=config)
        kept = r.points[: r.points.shape[0] - r.edit.points.shape[0]]  # raw points first, then inserted
        edit_row = {int(m): e for e, m in enumerate(r.edit.rows)}
        for m in range(pl.boxes.shape[0]):
            g = int(pl.gt_index[m])
            row = dict(sim=float(r.similarity[m]), accepted=bool(r.simulated[m]), fp=g < 0,
                       iou=float(iou_3d(pl.boxes[m:m + 1], sc.boxes[g:g + 1])[0, 0]) if g >= 0 else 0.0)
            if r.simulated[m]:
                e = edit_row[m]
                row.update(inserted=int(r.edit.offsets[e + 1] - r.edit.offsets[e]),
                           foreign=int(np.asarray(points_in_boxes_mask(kept, r.boxes[m:m + 1]))[0].sum()),
                           larger=bool(np.prod(r.boxes[m, 3:6]) > np.prod(pl.boxes[m, 3:6])))
                if g >= 0:
                    gt_dims, src_dims = sc.boxes[g, 3:6], memory.boxes[r.memory_index[m], 3:6]
                    row.update(wrong_size=bool(np.any(np.abs(src_dims / gt_dims - 1.0) > 0.25)),
                               dims_err_before=float(np.abs(pl.boxes[m, 3:6] - gt_dims).sum()),
                               dims_err_after=float(np.abs(r.boxes[m, 3:6] - gt_dims).sum()),
                               iou_after=float(iou_3d(r.boxes[m:m + 1], sc.boxes[g:g + 1])[0, 0]),
                               recorded=int(sc.num_points[g]))
            rows.append(row)
    return rows


@pytest.fixture(scope="module")
def drone() -> List[Dict]:
    return _transfer("vehicle", "drone", 12, 8)


def test_gate_cannot_tell_false_positives_from_cars(drone):
    good = [r for r in drone if not r["fp"] and r["iou"] >= 0.5]
    poor = [r for r in drone if not r["fp"] and r["iou"] < 0.5]
    fps = [r for r in drone if r["fp"]]
    assert len(good) > 50 and len(poor) > 40 and len(fps) > 25
    acc = {k: np.mean([r["accepted"] for r in v]) for k, v in (("good", good), ("poor", poor), ("fp", fps))}
    # measured 0.90 / 0.60 / 0.40; the goals are >= 0.90 / <= 0.35 / <= 0.03
    assert acc["good"] > 0.8 and acc["poor"] > 0.4 and acc["fp"] > 0.15, acc
    # the cosines overlap: many false positives score like well-localised cars (measured 40 %)
    low_good = np.percentile([r["sim"] for r in good], 10)
    assert np.mean([r["sim"] >= low_good for r in fps]) > 0.2


def test_wrong_size_match_imposes_its_size(drone):
    acc = [r for r in drone if r["accepted"] and not r["fp"]]
    wrong = [r for r in acc if r["wrong_size"]]
    # measured 20 % of the accepted real objects (goal: <= 5 % accepted)
    assert len(wrong) / len(acc) > 0.15
    before = np.mean([r["dims_err_before"] for r in wrong])
    after = np.mean([r["dims_err_after"] for r in wrong])
    assert after > before + 0.5, (before, after)  # measured 1.09 -> 2.30 m (sum of |d dims|)
    iou_b, iou_a = np.mean([r["iou"] for r in wrong]), np.mean([r["iou_after"] for r in wrong])
    assert iou_a < iou_b - 0.1, (iou_b, iou_a)  # measured 0.54 -> 0.38
    # ... and it drags the mean over all accepted objects down (measured 0.54 -> 0.49)
    assert np.mean([r["iou_after"] for r in acc]) < np.mean([r["iou"] for r in acc]) - 0.02


def test_inserted_density_is_not_the_targets(drone):
    ratio = np.array([r["inserted"] / max(r["recorded"], 1) for r in drone if r["accepted"] and not r["fp"]])
    # inserted / really recorded points on the GT object: measured 23 % within the goal's
    # 0.8-1.25 band, 42 % above 1.25, quartiles 0.65 / 1.08 / 1.83
    assert np.mean((ratio >= 0.8) & (ratio <= 1.25)) < 0.5
    assert np.mean(ratio > 1.25) > 0.2


def test_denser_source_sensor_pastes_too_many_points():
    """The issue's 20-30 m case: a 64-beam source pasted into a 32-beam target keeps its density."""
    rows = _transfer("kitti_hdl64", "nuscenes_hdl32", 8, 5)
    ratio = np.array([r["inserted"] / max(r["recorded"], 1) for r in rows if r["accepted"] and not r["fp"]])
    assert ratio.size > 20 and np.median(ratio) > 1.25, np.percentile(ratio, [25, 50, 75])  # measured 3.5 (quartiles 1.2 / 14.9)


def test_foreign_points_stay_in_larger_replacement_boxes(drone):
    larger = [r for r in drone if r["accepted"] and r["larger"]]
    assert len(larger) > 20
    # Eq. 6 clears only the pseudo box: ground / neighbour points remain in the bigger new box
    # (measured: 95 % of them keep some, 2,674 foreign beside 17,119 inserted points)
    assert np.mean([r["foreign"] > 0 for r in larger]) > 0.6
    assert sum(r["foreign"] for r in larger) > 0.08 * sum(r["inserted"] for r in larger)
