"""RepairConfig(clear_replacement=...): Eq. 6 that also clears the raw non-ground points inside the
replacement box (docs/decisions.md D-11.8), its edit-store format (version 2) and both adapters."""

from __future__ import annotations

import dataclasses
import json
import os
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes_mask
from simfuse.descriptor import DescriptorConfig
from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
from simfuse.repair import (ClearReplacement, RepairConfig, ScanEdit, apply_edit, clear_mask, clear_mask_naive,
                            clear_regions, empty_edit, repair_scan)
from simfuse.repair.edit_store import EditStore, EditStoreError
from simfuse.simulation import Resample, SimulationConfig

from .helpers import eq6_literal, in_box_literal

GROUND = -1.8
MID = "0123456789abcdef"
# keep every aligned point (no angular cone), so inserted points do not depend on the filter
KEEP_ALL = SimulationConfig(tau_az=np.pi, tau_el=np.pi / 2)


def _surface(rng, box, n):
    """Points on the side faces and roof of ``box`` (axis-aligned, yaw 0)."""
    x, y, z, l, w, h, _ = box
    u = rng.uniform(-0.5, 0.5, (n, 3)) * [l, w, h]
    face = rng.integers(0, 3, n)
    u[face == 0, 0] = -l / 2  # the face towards the sensor at the origin
    u[face == 1, 1] = np.where(rng.uniform(size=(face == 1).sum()) < 0.5, -w / 2, w / 2)
    u[face == 2, 2] = h / 2
    return (u + [x, y, z]).astype(np.float32)


@pytest.fixture(scope="module")
def case():
    """A 6 m source van in memory; the target scan has a 4 m pseudo box on a car, a neighbour's
    points inside the van-sized replacement box but outside the pseudo box, ground everywhere."""
    rng = np.random.default_rng(0)
    src_box = np.array([15.0, 0, GROUND + 1.0, 6.0, 2.4, 2.0, 0.0])
    src = _surface(rng, src_box, 400)
    tiny = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
    mem = ObjectMemory.build([SourceInstance(src, src_box, 1, np.zeros(3), "src", 0)],
                             MemoryConfig(descriptor=tiny, index="exact"), progress=False)
    mem = mem.with_config(delta_1=-1.0, delta_n=-1.0)  # accepts every encodable box
    pseudo = np.array([[15.0, 0, GROUND + 0.75, 4.0, 1.8, 1.5, 0.0]])
    car = _surface(rng, pseudo[0], 150)
    ground = np.c_[rng.uniform(8, 22, (600, 1)), rng.uniform(-4, 4, (600, 1)), np.full((600, 1), GROUND)]
    neighbour = np.c_[rng.uniform(17.2, 17.9, (40, 1)), rng.uniform(-1.0, 1.0, (40, 1)), rng.uniform(-1.4, -0.2, (40, 1))]
    outside = np.array([[19.0, 0.0, -1.0], [15.0, 3.0, -1.0], [17.5, 0.0, 0.6]])  # beyond x, beyond y, above the top
    scan = np.vstack([car, ground, neighbour, outside]).astype(np.float32)
    kinds = np.r_[np.zeros(len(car)), np.ones(len(ground)), np.full(len(neighbour), 2), np.full(len(outside), 3)]
    return {"memory": mem, "scan": scan, "kinds": kinds, "pseudo": pseudo}


def _repair(case, **kw):
    return repair_scan(case["scan"], case["pseudo"], np.array([1]), np.array([0.5]), case["memory"],
                       config=RepairConfig.paper(simulation=KEEP_ALL, **kw))


# ------------------------------------------------------------------------------ repair_scan
def test_neighbour_inside_larger_replacement_box_is_removed_ground_and_outside_stay(case):
    scan, kinds = case["scan"], case["kinds"]
    off, on = _repair(case), _repair(case, clear_replacement=ClearReplacement())
    assert off.simulated.tolist() == [True] and on.simulated.tolist() == [True]
    box = on.boxes[0]
    assert box[3] == pytest.approx(6.0) and box[4] == pytest.approx(2.4)   # the van's size (method.md §3 step 6)
    in_new = in_box_literal(scan, box)
    nb = kinds == 2
    assert in_new[nb].all() and not in_box_literal(scan, case["pseudo"][0])[nb].any()
    raw_off, raw_on = off.points[:-off.edit.points.shape[0]], on.points[:-on.edit.points.shape[0]]
    key = lambda a: {tuple(p) for p in np.round(a[:, :3], 5)}  # noqa: E731
    # today: the neighbour's 40 points stay inside the new label box; with the option: none
    assert key(scan[nb]) <= key(raw_off)
    assert not (key(scan[nb]) & key(raw_on))
    # ground inside the replacement box (outside the pseudo box) stays; the points outside stay
    ground_ring = (kinds == 1) & in_new & ~in_box_literal(scan, case["pseudo"][0])
    assert ground_ring.sum() > 10 and key(scan[ground_ring]) <= key(raw_on)
    assert key(scan[kinds == 3]) <= key(raw_on)
    # exactly: removed = Eq. 6's pseudo box + (replacement box above the ground estimate + margin)
    floor = on.edit.clear_regions[0, 7]
    assert floor == pytest.approx(GROUND + 0.2)
    want = eq6_literal(scan[~(in_new & (scan[:, 2] > floor))], case["pseudo"], on.edit.points)
    np.testing.assert_array_equal(on.points, want)
    # nothing else changes: labels, boxes, scores and inserted points are the option-off ones
    for a, b in zip(off[1:5], on[1:5]):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(off.edit.points, on.edit.points)
    np.testing.assert_array_equal(on.edit.clear_regions[:, :7], on.edit.boxes)


def test_option_off_is_eq6_exactly(case):
    assert RepairConfig().clear_replacement is None and RepairConfig.paper().clear_replacement is None
    off = _repair(case)
    assert off.edit.clear_regions is None
    np.testing.assert_array_equal(off.points, eq6_literal(case["scan"], case["pseudo"], off.edit.points))


def test_verified_mean_size_clears_the_replacement_box_actually_inserted():
    """``RepairConfig.verified()`` sizes the replacement box as the geometric mean of the source's
    and the pseudo box's (D-11.12); with the clearing option the region cleared is that box, at
    its registered pose: not the source-size box, not the pseudo box."""
    from simfuse.gate import VerifiedGate

    from .helpers import OPEN
    from .helpers import surface_memory as _memory
    from .helpers import surface_scan as _scan

    rng = np.random.default_rng(11)
    src = np.array([4.8, 2.0, 1.7])
    memory = _memory(rng, [tuple(src)])
    car = np.array([12.0, 2.0, -0.9, 4.0, 1.7, 1.45, 0.3])   # pseudo box 4.0 m; mean size 4.38 m, source 4.8 m
    c, s_ = np.cos(car[6]), np.sin(car[6])
    band = lambda lo, hi, n: np.c_[rng.uniform(lo, hi, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-0.3, 0.3, n)]  # noqa: E731
    local = np.vstack([band(2.06, 2.14, 30), band(2.26, 2.36, 30)])   # inside the mean box / only the source-size one
    extra = np.c_[car[0] + c * local[:, 0] - s_ * local[:, 1], car[1] + s_ * local[:, 0] + c * local[:, 1],
                  car[2] + local[:, 2]]
    scan = np.vstack([_scan(rng, [car]), extra]).astype(np.float32)
    run = lambda **kw: repair_scan(scan, car[None], np.array([1]), np.array([0.5]), memory,  # noqa: E731
                                   config=RepairConfig.verified(gate=VerifiedGate(thresholds=OPEN), **kw))
    off, on = run(), run(clear_replacement=ClearReplacement())
    assert on.simulated.tolist() == [True] and off.simulated.tolist() == [True]
    np.testing.assert_array_equal(on.boxes, off.boxes)             # clearing comes after the gate and step 6
    box = on.edit.boxes[0]
    np.testing.assert_array_equal(box, on.boxes[0])
    np.testing.assert_allclose(box[3:6], np.sqrt(src * car[3:6]), rtol=1e-12)
    np.testing.assert_array_equal(on.edit.clear_regions[:, :7], on.edit.boxes)
    floor = on.edit.clear_regions[0, 7]
    in_mean, above = in_box_literal(scan, box), scan[:, 2] > floor
    src_pose = np.r_[box[:3], src, box[6]]
    src_only = in_box_literal(scan, src_pose) & ~in_mean & ~in_box_literal(scan, car) & above
    assert (in_mean & above & ~in_box_literal(scan, car)).sum() > 10 and src_only.sum() > 10
    raw_on = on.points[:-on.edit.points.shape[0]]
    key = lambda a: {tuple(p) for p in np.round(a[:, :3], 5)}  # noqa: E731
    assert not (key(scan[in_mean & above]) & key(raw_on))        # the mean box's non-ground points are gone
    assert key(scan[src_only]) <= key(raw_on)                     # a source-size box would have cleared these
    np.testing.assert_array_equal(on.points, eq6_literal(scan[~(in_mean & above)], car[None], on.edit.points))
    np.testing.assert_array_equal(apply_edit(scan, on.edit), on.points)


@pytest.mark.parametrize("resample", [None, Resample()])
def test_replay_equals_repair(case, resample):
    # replaying the stored edit gives Eq. 6 plus the clearing, built without apply_edit: the raw rows
    # outside the pseudo box and not (inside the replacement box and above the ground estimate
    # + margin), in scan order, then the inserted points (repair_scan's own points are apply_edit's)
    scan = case["scan"]
    r = _repair(case, clear_replacement=ClearReplacement(), resample=resample)
    assert r.simulated.tolist() == [True] and r.edit.points.shape[0] > 0
    floor = r.edit.clear_regions[0, 7]
    assert floor == pytest.approx(GROUND + ClearReplacement().ground_margin)
    cleared = in_box_literal(scan, r.boxes[0]) & (scan[:, 2] > floor)
    assert cleared.sum() > 40  # the neighbour's points at least
    want = eq6_literal(scan[~cleared], case["pseudo"], r.edit.points)
    np.testing.assert_array_equal(apply_edit(scan, r.edit), want)
    np.testing.assert_array_equal(r.points, want)
    scan_copy = case["scan"].copy()
    apply_edit(case["scan"], r.edit)
    np.testing.assert_array_equal(case["scan"], scan_copy)  # the caller's array is untouched


def test_cleared_points_no_longer_occlude_when_resampling():
    """Resampling (D-11.4) inserts nothing behind a raw return that stays in the scan; a return the
    extra clearing removes no longer hides the inserted surface."""
    rng = np.random.default_rng(3)
    plane = lambda n, x: np.c_[np.full(n, x), rng.uniform(-1.2, 1.2, n), rng.uniform(GROUND, 0.2, n)]  # noqa: E731
    src_box = np.array([16.0, 0, GROUND + 1.0, 6.0, 2.4, 2.0, 0.0])
    tiny = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
    mem = ObjectMemory.build([SourceInstance(plane(600, 16.0).astype(np.float32), src_box, 1, np.zeros(3), "s", 0)],
                             MemoryConfig(descriptor=tiny, index="exact"), progress=False)
    mem = mem.with_config(delta_1=-1.0, delta_n=-1.0)
    pseudo = np.array([[16.0, 0, GROUND + 0.75, 2.0, 1.8, 1.5, 0.0]])     # x in [15, 17]; replacement [13, 19]
    blocker = np.array([[14.0, 0.0, -1.0]])                                  # in front of the surface at x = 16
    scan = np.vstack([plane(80, 16.0), blocker, np.c_[rng.uniform(8, 24, (400, 2)) * [1, 0.5], np.full(400, GROUND)]])
    scan = scan.astype(np.float32)
    run = lambda **kw: repair_scan(scan, pseudo, np.array([1]), np.array([0.5]), mem,  # noqa: E731
                                   config=RepairConfig.paper(simulation=KEEP_ALL, resample=Resample(), **kw))
    off, on = run(), run(clear_replacement=ClearReplacement())
    ray = blocker[0] / np.linalg.norm(blocker[0])
    hits = lambda pts: np.linalg.norm(np.cross(pts[:, :3], ray), axis=1) < 1e-3  # noqa: E731
    assert not hits(off.edit.points).any()                  # hidden behind the raw return at 14 m
    assert hits(on.edit.points).sum() == 1                  # cleared: the ray now meets the surface
    assert on.edit.points[hits(on.edit.points), 0][0] == pytest.approx(16.0, abs=0.35)
    assert on.edit.points.shape[0] > off.edit.points.shape[0]
    assert hits(off.points).sum() == 1 and not np.any(np.all(np.isclose(on.points[:, :3], blocker), axis=1))


# ------------------------------------------------------------------------------ kernels
def _random_regions(rng, e):
    boxes = np.c_[rng.uniform(-5, 5, (e, 3)), rng.uniform(0.5, 4, (e, 3)), rng.uniform(-np.pi, np.pi, e)]
    return np.c_[boxes, boxes[:, 2] + rng.uniform(-2, 1, e)]


@pytest.mark.parametrize("seed", range(8))
def test_clear_mask_matches_naive(seed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-6, 6, (400, 4)).astype(np.float32)
    reg = _random_regions(rng, int(rng.integers(0, 5)))
    got = clear_mask(pts, reg)
    np.testing.assert_array_equal(got, clear_mask_naive(pts, reg))
    if reg.shape[0]:
        assert 0 < got.sum() or not points_in_boxes_mask(pts, reg[:, :7]).any()


def test_clear_mask_hand_made():
    pts = np.float32([[0, 0, -1.6], [0, 0, -1.0], [5, 0, -1.0], [0, 0, -1.5], [0, 0, 0.0]])
    reg = [[0, 0, -1.0, 4, 2, 2.0, 0, -1.5]]  # box z in [-2, 0], floor -1.5
    # ground (below the floor), non-ground, outside, exactly at the floor (stays), the top face (inside)
    assert clear_mask(pts, reg).tolist() == [False, True, False, False, True]
    assert clear_mask_naive(pts, reg).tolist() == [False, True, False, False, True]
    assert clear_mask(pts, np.zeros((0, 8))).tolist() == [False] * 5


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), raise_by=st.floats(0.0, 3.0))
def test_clear_mask_properties(seed, raise_by):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-6, 6, (200, 3)).astype(np.float32)
    reg = _random_regions(rng, 3)
    m = clear_mask(pts, reg)
    assert not np.any(m & ~points_in_boxes_mask(pts, reg[:, :7]).any(axis=0))   # only points inside a box
    higher = reg.copy()
    higher[:, 7] += raise_by
    assert not np.any(clear_mask(pts, higher) & ~m)                              # a higher floor removes less
    low = reg.copy()
    low[:, 7] = -1e9
    np.testing.assert_array_equal(clear_mask(pts, low), points_in_boxes_mask(pts, reg[:, :7]).any(axis=0))


def test_clear_regions_ground_estimate():
    rng = np.random.default_rng(1)
    ground = np.c_[rng.uniform(-4, 4, (300, 2)), rng.normal(-1.7, 0.01, 300)]
    car = np.c_[rng.uniform(-1.5, 1.5, (200, 2)), rng.uniform(-1.4, -0.3, 200)]
    deep = np.c_[rng.uniform(-1, 1, (500, 2)), np.full(500, -9.0)]      # far below: not in the column
    pts = np.vstack([ground, car, deep]).astype(np.float32)
    sitting = [0.0, 0, -0.95, 4, 2, 1.5, 0]
    sunk = [0.0, 0, -1.25, 4, 2, 1.5, 0]       # bottom 0.3 m under the road: the road still stays
    floating = [0.0, 0, -0.45, 4, 2, 1.5, 0]   # bottom 0.5 m above the road
    reg = clear_regions(pts, [sitting, sunk, floating])
    np.testing.assert_allclose(reg[:, 7], -1.5, atol=0.03)
    np.testing.assert_array_equal(reg[:, :7], [sitting, sunk, floating])
    # too few points in the footprint: the box's bottom face is the ground
    lone = clear_regions(pts[:3], [[30.0, 0, -0.95, 4, 2, 1.5, 0]], ClearReplacement(ground_margin=0.1))
    assert lone[0, 7] == pytest.approx(-1.7 + 0.1)
    assert clear_regions(pts, np.zeros((0, 7))).shape == (0, 8)


# ------------------------------------------------------------------------------ bad input
def test_bad_config():
    with pytest.raises(ValueError, match="ground_margin"):
        ClearReplacement(ground_margin=-0.1)
    with pytest.raises(ValueError, match="ground_quantile"):
        ClearReplacement(ground_quantile=1.5)
    with pytest.raises(ValueError, match="min_points"):
        ClearReplacement(min_points=0)
    with pytest.raises(TypeError, match="grow"):
        ClearReplacement(grow="1")
    with pytest.raises(TypeError, match="clear_replacement"):
        RepairConfig(clear_replacement=True)
    with pytest.raises(TypeError, match="config"):
        clear_regions(np.zeros((3, 3), np.float32), np.zeros((1, 7)) + 1, config=RepairConfig())


def test_bad_regions():
    pts = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match=r"regions: expected shape \(\*, 8\)"):
        clear_mask(pts, np.zeros((1, 7)))
    with pytest.raises(ValueError, match="regions"):
        clear_mask(pts, [[0, 0, 0, 1, 1, 1, 0, np.nan]])
    with pytest.raises(ValueError, match="regions"):
        clear_mask(pts, [[0, 0, 0, -1, 1, 1, 0, 0.0]])  # negative size
    box = np.array([[0.0, 0, 0, 4, 2, 1.5, 0]])
    bad = ScanEdit(np.array([0]), box, box, np.array([1]), np.array([0]), np.zeros((1, 3), np.float32),
                   np.array([0, 1]), np.zeros((2, 8)))
    with pytest.raises(ValueError, match=r"edit.clear_regions: expected shape \(1, 8\)"):
        apply_edit(pts, bad)


# ------------------------------------------------------------------------------ edit store
def _edit(regions=True, n_cols=4):
    box = np.array([[10.0, 0, -1.05, 4, 1.8, 1.5, 0], [20.0, 2, -1.05, 4, 1.8, 1.5, 0.3]])
    new = box.copy()
    new[:, 3:6] = [6.0, 2.4, 2.0]
    new[:, 2] = -0.8
    reg = np.c_[new, [-1.6, -1.55]] if regions else None
    pts = np.arange(5 * n_cols, dtype=np.float32).reshape(5, n_cols)
    return ScanEdit(np.array([0, 2]), box, new, np.array([1, 1]), np.array([3, 4]), pts, np.array([0, 2, 5]), reg)


def _same(a, b):
    for x, y in zip(a, b):
        if x is None or y is None:
            assert x is None and y is None
        else:
            np.testing.assert_array_equal(x, y)


def test_store_round_trip_with_and_without_regions(tmp_path):
    plain = EditStore({"a": _edit(False), "b": empty_edit(4)}, refresh_id="e1", memory_id=MID)
    assert plain.format_version == 1
    back = EditStore.load(plain.save(tmp_path / "v1.npz"))
    with np.load(tmp_path / "v1.npz") as z:
        assert "clear_regions" not in z.files and json.loads(str(z["header"]))["format_version"] == 1
    _same(back["a"], _edit(False))
    assert back["a"].clear_regions is None
    mixed = EditStore({"a": _edit(True), "b": empty_edit(4), "c": _edit(False)}, refresh_id="e1", memory_id=MID)
    assert mixed.format_version == 2
    back = EditStore.load(mixed.save(tmp_path / "v2.npz"))
    _same(back["a"], _edit(True))
    _same(back["c"], _edit(False))
    assert back["b"].n_objects == 0 and back["c"].clear_regions is None
    scan = np.c_[np.random.default_rng(0).uniform([6, -3, -1.8], [24, 5, 0.5], (500, 3)), np.zeros(500)]
    scan = scan.astype(np.float32)
    np.testing.assert_array_equal(apply_edit(scan, back["a"]), apply_edit(scan, _edit(True)))
    assert apply_edit(scan, back["a"]).shape[0] < apply_edit(scan, back["c"]).shape[0]


def _write_raw(path, header, arrays):
    np.savez(path, header=np.array(json.dumps(header)), **arrays)


def _v1_arrays():
    e = _edit(False)
    return {"frame_ids": np.array(["a"]), "frame_offsets": np.array([0, 2]), "rows": e.rows,
            "clear_boxes": e.clear_boxes, "boxes": e.boxes, "labels": e.labels, "memory_index": e.memory_index,
            "point_offsets": e.offsets, "points": e.points}


def test_store_written_by_older_simfuse_loads_and_applies_the_same(tmp_path):
    """A version-1 file exactly as the code before D-11.8 wrote it (no clear_regions array)."""
    header = {"magic": "simfuse-edit-store", "format_version": 1, "simfuse_version": "0.1.0", "refresh_id": "e3",
              "memory_id": MID, "n_columns": 4, "meta": {}}
    _write_raw(tmp_path / "old.npz", header, _v1_arrays())
    store = EditStore.load(tmp_path / "old.npz", refresh_id="e3")
    assert store["a"].clear_regions is None
    scan = np.random.default_rng(2).uniform([6, -3, -1.8, 0], [24, 5, 0.5, 1], (300, 4)).astype(np.float32)
    np.testing.assert_array_equal(apply_edit(scan, store["a"]), eq6_literal(scan, _edit(False).clear_boxes,
                                                                            _edit(False).points))


def test_store_bad_files(tmp_path):
    header = {"magic": "simfuse-edit-store", "format_version": 2, "refresh_id": "e3", "memory_id": MID,
              "n_columns": 4, "meta": {}}
    _write_raw(tmp_path / "v2_missing.npz", header, _v1_arrays())
    with pytest.raises(EditStoreError, match="format version 2 without clear_regions"):
        EditStore.load(tmp_path / "v2_missing.npz")
    _write_raw(tmp_path / "v1_extra.npz", dict(header, format_version=1),
               dict(_v1_arrays(), clear_regions=np.zeros((2, 8))))
    with pytest.raises(EditStoreError, match="format version 1 with clear_regions"):
        EditStore.load(tmp_path / "v1_extra.npz")
    _write_raw(tmp_path / "v4.npz", dict(header, format_version=4), _v1_arrays())
    with pytest.raises(EditStoreError, match="format version 4, this simfuse reads 1, 2, 3"):
        EditStore.load(tmp_path / "v4.npz")
    half = np.c_[_edit(False).boxes, [-1.6, np.nan]]
    half[1, :7] = np.nan
    _write_raw(tmp_path / "half.npz", header, dict(_v1_arrays(), clear_regions=half))
    with pytest.raises(EditStoreError, match="clear_regions for some of its objects only"):
        EditStore.load(tmp_path / "half.npz")
    bad = np.c_[_edit(False).boxes, [-1.6, -1.6]]
    bad[0, 3] = -1.0
    _write_raw(tmp_path / "neg.npz", header, dict(_v1_arrays(), clear_regions=bad))
    with pytest.raises(EditStoreError, match="clear_regions"):
        EditStore.load(tmp_path / "neg.npz")


# ------------------------------------------------------------------------------ adapters
def test_openpcdet_apply_edits_clears_regions_and_skips_stale_ones(case):
    from simfuse.integrations import openpcdet as sp

    r = _repair(case, clear_replacement=ClearReplacement())
    store = EditStore({"000001": r.edit}, refresh_id="e0", memory_id=MID)
    other = np.array([[40.0, 0, -1.05, 4, 1.8, 1.5, 0]])
    d = {"frame_id": "000001", "points": case["scan"], "gt_boxes": np.vstack([other, case["pseudo"]]),
         "gt_classes": np.array([1, 1]), "gt_scores": np.array([0.6, 0.5])}
    out = sp.apply_edits(d, store)                        # the edited row moved to row 1: followed by its box
    np.testing.assert_array_equal(out["points"], r.points)
    nb = case["scan"][case["kinds"] == 2]
    assert not (set(map(tuple, nb)) & set(map(tuple, out["points"][:-r.edit.points.shape[0]])))  # no neighbour left
    np.testing.assert_allclose(out["gt_boxes"][1], r.boxes[0])
    plain = sp.apply_edits(d, EditStore({"000001": _repair(case).edit}, refresh_id="e0", memory_id=MID))
    assert plain["points"].shape[0] == out["points"].shape[0] + 40   # today's: the 40 neighbour points stay
    stale = dict(d, gt_boxes=np.vstack([other, case["pseudo"] + [0, 0.5, 0, 0, 0, 0, 0]]))
    with pytest.warns(sp.StaleEditWarning):
        gone = sp.apply_edits(stale, store)
    np.testing.assert_array_equal(gone["points"], case["scan"])     # a stale object's region is skipped too


def test_openpcdet_repair_pseudo_labels_carries_regions(case, tmp_path):
    from simfuse.integrations import openpcdet as sp

    # row 0: the car (label 1, score 0.5); row 1: an ignored row (negative label), never repaired
    gb = np.array([np.r_[case["pseudo"][0], 1, 0.5], [40.0, 0, -1.05, 4, 1.8, 1.5, 0, -1, 0.3]])
    ps = {"000001": {"gt_boxes": gb.astype(np.float32), "cls_scores": None, "iou_scores": gb[:, 8].copy(),
                     "memory_counter": np.zeros(2)}}
    cfg = RepairConfig.paper(simulation=KEEP_ALL, clear_replacement=ClearReplacement())
    res = sp.repair_pseudo_labels(ps, lambda fid: case["scan"], case["memory"], epoch=0, out_dir=tmp_path,
                                  config=cfg, progress=False)
    store = sp.load_edit_store(tmp_path, 0, memory=case["memory"], pseudo_labels=ps)
    e = store["000001"]
    # format 3: the edits also record their scans (D-23.1), clear regions ride along
    assert e.clear_regions is not None and e.clear_regions.shape == (1, 8) and store.format_version == 3
    d = {"frame_id": "000001", "points": case["scan"], "gt_boxes": gb[:, :7], "gt_classes": gb[:, 7],
         "gt_scores": gb[:, 8]}
    out = sp.apply_edits(d, store)
    np.testing.assert_array_equal(out["points"], apply_edit(case["scan"], res.store["000001"]))
    nb = case["scan"][case["kinds"] == 2]
    assert not (set(map(tuple, nb)) & set(map(tuple, out["points"][:-e.points.shape[0]])))
    assert res.pseudo_labels["000001"]["gt_boxes"][1].tolist() == gb[1].astype(np.float32).tolist()  # ignored row


def test_mmdet3d_transform_applies_regions(case, tmp_path):
    pytest.importorskip("mmengine", reason="the mmdet3d adapter needs mmengine (test extra)")
    import simfuse.integrations.mmdet3d as sm
    from simfuse.boxes import boxes_to_bottom_center

    preds = {7: (boxes_to_bottom_center(case["pseudo"]).astype(np.float32), np.float32([0.5]), np.zeros(1, np.int64))}
    cfg = RepairConfig.paper(simulation=KEEP_ALL, clear_replacement=ClearReplacement())
    res = sm.repair_predictions(preds, lambda k: case["scan"], case["memory"], epoch=2, out_dir=tmp_path, config=cfg)
    e = res.store["7"]
    assert e.clear_regions is not None
    with np.load(sm.store_path(tmp_path, 2)) as z:
        assert "clear_regions" in z.files
    out = sm.ApplySimFuseEdits(tmp_path)({"sample_idx": 7, "points": case["scan"].copy()})
    np.testing.assert_array_equal(out["points"], apply_edit(case["scan"], e))
    kept_raw = out["points"][:-e.points.shape[0]]
    nb = case["scan"][case["kinds"] == 2]
    assert not (set(map(tuple, nb)) & set(map(tuple, kept_raw)))
    # the same refresh without the option: the transform keeps the neighbour (today's behaviour)
    res0 = sm.repair_predictions(preds, lambda k: case["scan"], case["memory"], epoch=3, out_dir=tmp_path,
                                 config=RepairConfig.paper(simulation=KEEP_ALL))
    out0 = sm.ApplySimFuseEdits(tmp_path)({"sample_idx": 7, "points": case["scan"].copy()})
    assert res0.store["7"].clear_regions is None
    assert out0["points"].shape[0] == out["points"].shape[0] + nb.shape[0]


def test_st3d_refresh_and_resume_carry_regions(case, tmp_path):
    from simfuse.integrations.openpcdet import ST3DSettings, refresh_edit_store, resume_edit_store

    gb = np.array([np.r_[case["pseudo"][0], 1, 0.5]], np.float32)
    ps = {"000001": {"gt_boxes": gb, "cls_scores": None, "iou_scores": gb[:, 8].copy(), "memory_counter": np.zeros(1)}}
    settings = ST3DSettings(case["memory"], progress=False,
                            repair_config=RepairConfig.paper(simulation=KEEP_ALL, clear_replacement=ClearReplacement()))
    store = refresh_edit_store(ps, lambda fid: case["scan"], settings, epoch=2, out_dir=tmp_path)
    assert store["000001"].clear_regions is not None
    calls = []
    os.utime(tmp_path / "simfuse_e2.npz", (1, 1))            # a repair would rewrite the file
    back = resume_edit_store(ps, tmp_path / "ps_label_e2.pkl", lambda fid: calls.append(fid) or case["scan"],
                             settings, out_dir=tmp_path)
    # read from disk, not repaired again; the one frame re-read only to check its scan (D-23.1)
    assert calls == ["000001"] and (tmp_path / "simfuse_e2.npz").stat().st_mtime == 1
    _same(back["000001"], store["000001"])
