"""benchmarks/real_cross_sensor.py --pool: per-object rows of several runs pooled before the
summary (hand-made rows; no real data needed)."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import real_cross_sensor as rcs  # noqa: E402


def _row(cat, replaced, before=0.5, after=0.5, on=None):
    r = {"cat": cat, "replaced": replaced, "frame": "f", "row": 0}
    if cat != "fp":
        r.update(iou3d_before=before, iou3d_after=after, ioubev_before=before, ioubev_after=after,
                 dims_before=1.0, dims_after=0.9)
    else:
        r["on"] = on
    if replaced:
        r.update(inserted=10, outside=0, outside_1cm=0, outside_max=0.0)
    return r


def _run(seed, rows):
    return {"seed": seed, "directions": {"kitti:aimotive": {"default": {"frames": rows, "summary": {}},
                                                            "memory_entries": 3, "held_out": False}}}


def test_pool_sums_rows_across_runs():
    a = _run(0, [_row("well", True, 0.6, 0.62), _row("fp", True, on="VAN")] + [_row("poor", False)] * 3)
    b = _run(1, [_row("well", True, 0.6, 0.70)] * 19 + [_row("poor", False)])
    p = rcs.pool([a, b])["kitti:aimotive"]["default"]
    s = p["summary"]
    assert s["n"] == {"well": 20, "poor": 4, "fp": 1} and s["n_replaced"] == 21 and p["runs"] == 2
    assert abs(s["fp_share_of_replaced"] - 1 / 21) < 1e-4  # one run alone: 50 %
    assert abs(s["replaced_iou3d_after"] - (0.62 + 19 * 0.70) / 20) < 1e-4
    assert p["goals"]["fp_<=5%_of_replaced"] and p["goals"]["replaced_iou3d_+0.03"]
    assert not rcs.pool([a])["kitti:aimotive"]["default"]["goals"]["fp_<=5%_of_replaced"]
    assert "goals missed: none" in rcs.pooled_report([a, b], ["a.json", "b.json"])


def test_pool_keeps_only_repairs_every_run_has():
    a = _run(0, [_row("well", True)])
    b = _run(1, [_row("well", True)])
    b["directions"]["kitti:aimotive"]["overflow"] = {"frames": [_row("well", False)], "summary": {}}
    assert set(rcs.pool([a, b])["kitti:aimotive"]) == {"default"}


class _Stop(Exception):
    pass


def test_no_register_flag_adds_the_unregistered_repairs(tmp_path, monkeypatch):
    """``--no-register`` (D-22.32) adds ``noreg`` = the default repair with
    ``VerifiedGate(register=False)`` and, with ``--max-overflow``, ``overflow_noreg``; the other
    repairs keep the registration."""
    import pytest

    for d in ("kitti_tiny30", "aimotive_pandar64"):
        (tmp_path / "data" / d).mkdir(parents=True)
    seen = {}

    def fake(source, target, seed, progress, teacher, configs, size_norm=False):
        seen.update({k: make() for k, make in configs.items()})
        raise _Stop

    monkeypatch.setattr(rcs, "SHARED", tmp_path)
    monkeypatch.setattr(rcs, "kitti_scenes", lambda shared: [])
    monkeypatch.setattr(rcs, "aimotive_scenes", lambda shared: [])
    monkeypatch.setattr(rcs, "run_direction", fake)
    with pytest.raises(_Stop):
        rcs.main(["--no-register", "--max-overflow", "0.1", "--directions", "kitti:aimotive", "--out", str(tmp_path)])
    assert set(seen) == {"paper", "default", "overflow", "noreg", "overflow_noreg"}
    assert seen["noreg"].gate.register is False and seen["default"].gate.register is True
    assert seen["overflow_noreg"].gate.register is False and seen["overflow_noreg"].gate.max_overflow == 0.1
    assert seen["overflow"].gate.register is True
    assert seen["noreg"].simulation == seen["default"].simulation
