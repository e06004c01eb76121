"""Tests of the KITTI / OpenPCDet / MMDetection3D writers (simfuse.io) and the atomic helpers.

Everything written is read back with plain, independent readers defined here (pickle.load,
np.fromfile(...).reshape(-1, F), a line parser), never with simfuse's own readers, except for
the KITTI label round trip, which is the reader's purpose.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

import simfuse.io.kitti as kitti_mod
import simfuse.io.mmdet3d as mmdet3d_mod
import simfuse.io.openpcdet as openpcdet_mod
from simfuse.io import (
    read_kitti_labels,
    write_kitti_dataset,
    write_mmdet3d_gt_database,
    write_openpcdet_gt_database,
)
from simfuse._atomic import atomic_pickle, atomic_write_bytes, staged_directory
from simfuse.synthetic import Scene, world


# --- hand-made scenes ---------------------------------------------------------------------------

def _in_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Closed in-box test of method.md §1, written out for the tests."""
    d = points[:, :3].astype(np.float64) - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)


def make_scene(seed: int, m: int = 5, frame: int = 0) -> Scene:
    """m cars (one axis-aligned with points exactly on its faces, one empty), points inside them
    and background points well away from them."""
    rng = np.random.default_rng(seed)
    az = (np.arange(m) + 0.5) * 2 * np.pi / m
    r = rng.uniform(8, 40, m)
    dz = rng.uniform(1.4, 1.8, m)
    boxes = np.column_stack([r * np.cos(az), r * np.sin(az), -1.8 + dz / 2, rng.uniform(3.8, 4.8, m),
                             rng.uniform(1.7, 2.0, m), dz, rng.uniform(-np.pi, np.pi, m)])
    boxes[0] = [10.0, 2.0, -1.0, 4.0, 2.0, 1.5, 0.0]  # float32-exact faces
    pts = [np.array([[12.0, 2.0, -1.0, 0.5], [8.0, 3.0, -0.25, 0.25], [10.0, 1.0, -1.75, 1.0]])]  # on faces
    for j, box in enumerate(boxes):
        n = 0 if j == m - 1 else int(rng.integers(5, 200))
        loc = rng.uniform(-0.5, 0.5, (n, 3)) * box[3:6]
        c, s = np.cos(box[6]), np.sin(box[6])
        xyz = np.column_stack([c * loc[:, 0] - s * loc[:, 1], s * loc[:, 0] + c * loc[:, 1], loc[:, 2]]) + box[:3]
        pts.append(np.column_stack([xyz, rng.uniform(0, 1, n)]))
    bg = np.column_stack([rng.uniform(-60, 60, (3000, 2)), rng.uniform(-1.8, 2, 3000), rng.uniform(0, 1, 3000)])
    far = np.ones(3000, dtype=bool)
    for box in boxes:
        far &= np.hypot(bg[:, 0] - box[0], bg[:, 1] - box[1]) > np.hypot(box[3], box[4])
    pts.append(bg[far])
    points = rng.permutation(np.concatenate(pts)).astype(np.float32)
    num = np.array([_in_box(points, b).sum() for b in boxes], dtype=np.int64)
    assert num[0] >= 3 and num[-1] == 0
    return Scene(points, boxes, np.ones(m, dtype=np.int64), num, np.zeros(3), "handmade", f"handmade_{frame:06d}",
                 1.8, 0.0, 0.0, np.zeros((0, 7)), seed=seed)


@pytest.fixture(scope="module")
def scenes():
    return [make_scene(s, m=4 + s, frame=s) for s in range(3)]


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _tree(root: Path):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _snapshot(root: Path):
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


# --- KITTI --------------------------------------------------------------------------------------

def test_kitti_dataset_layout_and_round_trip(tmp_path, scenes):
    out = write_kitti_dataset(scenes, tmp_path / "kitti")
    root = tmp_path / "kitti"
    assert out == root / "training"
    ids = (root / "ImageSets" / "train.txt").read_text().split()
    assert ids == ["000000", "000001", "000002"]
    for i, sc in enumerate(scenes):
        sid = f"{i:06d}"
        pts = np.fromfile(root / "training" / "velodyne" / f"{sid}.bin", dtype=np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(pts, sc.points)
        label = root / "training" / "label_2" / f"{sid}.txt"
        calib = root / "training" / "calib" / f"{sid}.txt"
        lines = [ln.split() for ln in label.read_text().splitlines()]
        assert len(lines) == sc.boxes.shape[0] and all(len(f) == 15 for f in lines)
        # independent check of the camera-frame encoding (cam x = -ly, cam y = -lz, cam z = lx)
        for f, b in zip(lines, sc.boxes):
            assert f[0] == "Car" and float(f[1]) == 0.0 and int(f[2]) == 0
            h, w, l, x, y, z, ry = map(float, f[8:15])
            np.testing.assert_allclose([h, w, l], b[[5, 4, 3]], atol=1e-7)
            np.testing.assert_allclose([x, y, z], [-b[1], -(b[2] - b[5] / 2), b[0]], atol=1e-7)
            assert abs(_wrap(ry - (-b[6] - np.pi / 2))) < 1e-7 and -np.pi <= ry <= np.pi
            x1, y1, x2, y2 = map(float, f[4:8])
            assert 0 <= x1 <= x2 <= 1241 and 0 <= y1 <= y2 <= 374
            if b[0] > 5:  # in front of the camera: a real projection
                assert x2 > x1 and y2 > y1
        cal = {}
        for ln in calib.read_text().splitlines():
            k, v = ln.split(":", 1)
            cal[k] = np.array(v.split(), dtype=np.float64)
        assert list(cal) == ["P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"]
        np.testing.assert_array_equal(cal["R0_rect"], np.eye(3).ravel())
        np.testing.assert_array_equal(cal["Tr_velo_to_cam"], [0, -1, 0, 0, 0, 0, -1, 0, 1, 0, 0, 0])
        p2 = cal["P2"].reshape(3, 4)
        assert p2[0, 0] > 100 and p2[2, 2] == 1
        boxes, names = read_kitti_labels(label, calib)
        assert names == ["Car"] * sc.boxes.shape[0]
        assert boxes.shape == sc.boxes.shape and boxes.dtype == np.float64
        np.testing.assert_allclose(boxes[:, :6], sc.boxes[:, :6], atol=1e-6)
        assert np.all(np.abs(_wrap(boxes[:, 6] - sc.boxes[:, 6])) < 1e-6)
        assert np.all((boxes[:, 6] > -np.pi) & (boxes[:, 6] <= np.pi))


def test_kitti_testing_split_and_empty_frame(tmp_path):
    empty = Scene(np.zeros((0, 4)), np.zeros((0, 7)), np.zeros(0), np.zeros(0), np.zeros(3), "x", "x_0", 1.8, 0, 0)
    write_kitti_dataset([empty], tmp_path, split="testing")
    assert (tmp_path / "ImageSets" / "test.txt").read_text().split() == ["000000"]
    assert (tmp_path / "testing" / "label_2" / "000000.txt").read_text() == ""
    assert (tmp_path / "testing" / "velodyne" / "000000.bin").stat().st_size == 0
    boxes, names = read_kitti_labels(tmp_path / "testing" / "label_2" / "000000.txt",
                                     tmp_path / "testing" / "calib" / "000000.txt")
    assert boxes.shape == (0, 7) and names == []


def test_kitti_val_list_and_image_placeholders(tmp_path, scenes):
    """What MMDetection3D's converter reads besides the scans (tests_frameworks/ runs the real one)."""
    import struct
    import zlib

    write_kitti_dataset(scenes, tmp_path, val=[2, 0])
    assert (tmp_path / "ImageSets" / "train.txt").read_text().split() == ["000001"]
    assert (tmp_path / "ImageSets" / "val.txt").read_text().split() == ["000000", "000002"]
    pngs = sorted((tmp_path / "training" / "image_2").iterdir())
    assert [p.name for p in pngs] == ["000000.png", "000001.png", "000002.png"]
    png = pngs[0].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png[12:16] == b"IHDR"
    width, height, depth, colour = struct.unpack(">IIBB", png[16:26])
    assert (width, height, depth, colour) == (1242, 375, 8, 0)
    n = struct.unpack(">I", png[33:37])[0]                      # the IDAT chunk after IHDR
    assert png[37:41] == b"IDAT"
    raw = zlib.decompress(png[41:41 + n])
    assert len(raw) == height * (width + 1) and not any(raw)     # filter byte 0 + black pixels, every row
    assert struct.unpack(">I", png[41 + n:45 + n])[0] == zlib.crc32(png[37:41 + n]) & 0xFFFFFFFF
    write_kitti_dataset(scenes, tmp_path / "plain", images=False)
    assert not (tmp_path / "plain" / "training" / "image_2").exists()
    assert (tmp_path / "plain" / "ImageSets" / "val.txt").read_text() == ""
    with pytest.raises(ValueError, match=r"val: expected positions in \[0, 3\), got 3"):
        write_kitti_dataset(scenes, tmp_path, val=[3])
    with pytest.raises(ValueError, match="only the 'training' split has a val list"):
        write_kitti_dataset(scenes, tmp_path, split="testing", val=[0])
    with pytest.raises(TypeError, match="images: expected a bool"):
        write_kitti_dataset(scenes, tmp_path, images="yes")


def test_read_kitti_labels_skips_dontcare_and_checks_fields(tmp_path, scenes):
    write_kitti_dataset(scenes[:1], tmp_path)
    label = tmp_path / "training" / "label_2" / "000000.txt"
    calib = tmp_path / "training" / "calib" / "000000.txt"
    text = label.read_text() + "DontCare -1 -1 -10 0 0 10 10 -1 -1 -1 -1000 -1000 -1000 -10\n"
    label.write_text(text)
    boxes, names = read_kitti_labels(label, calib)
    assert boxes.shape[0] == scenes[0].boxes.shape[0] and "DontCare" not in names
    label.write_text("Car 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match="15 or 16 fields"):
        read_kitti_labels(label, calib)


def test_kitti_rewrite_replaces_old_frames(tmp_path, scenes):
    write_kitti_dataset(scenes, tmp_path)
    write_kitti_dataset(scenes[:1], tmp_path)
    assert sorted(p.name for p in (tmp_path / "training" / "velodyne").iterdir()) == ["000000.bin"]
    assert not [p for p in tmp_path.rglob("*") if ".simfuse-tmp-" in p.name]


# --- OpenPCDet ----------------------------------------------------------------------------------

_OPCD_KITTI_KEYS = {"name", "path", "image_idx", "gt_idx", "box3d_lidar", "num_points_in_gt", "difficulty", "bbox",
                    "score"}
_OPCD_NUSC_KEYS = {"name", "path", "image_idx", "gt_idx", "box3d_lidar", "num_points_in_gt"}
_MMDET_KEYS = {"name", "path", "image_idx", "gt_idx", "box3d_lidar", "num_points_in_gt", "difficulty", "group_id"}


def _load(pkl: Path):
    with open(pkl, "rb") as f:
        return pickle.load(f)


def _check_points(root, rec, sc, i, cols, ref, intensity_scale):
    pts = np.fromfile(root / rec["path"], dtype=np.float32).reshape(-1, cols)
    want = sc.points[_in_box(sc.points, sc.boxes[i])]
    assert pts.shape[0] == want.shape[0] == rec["num_points_in_gt"] == sc.num_points[i]
    np.testing.assert_array_equal(pts[:, :3], (want[:, :3].astype(np.float64) - ref).astype(np.float32))
    np.testing.assert_allclose(pts[:, :3].astype(np.float64) + ref, want[:, :3], rtol=0, atol=2e-5)
    np.testing.assert_allclose(pts[:, 3], want[:, 3] * intensity_scale, rtol=1e-6)
    if cols == 5:
        assert np.all(pts[:, 4] == 0)


def test_openpcdet_kitti_layout(tmp_path, scenes):
    pkl = write_openpcdet_gt_database(scenes, tmp_path)
    assert pkl == tmp_path / "kitti_dbinfos_train.pkl"
    infos = _load(pkl)
    assert isinstance(infos, dict) and list(infos) == ["Car"]
    recs = infos["Car"]
    assert len(recs) == sum(sc.boxes.shape[0] for sc in scenes)
    files = sorted(p.name for p in (tmp_path / "gt_database").iterdir())
    assert files == sorted(Path(r["path"]).name for r in recs)
    for rec in recs:
        assert set(rec) == _OPCD_KITTI_KEYS
        i, sc_idx = rec["gt_idx"], int(rec["image_idx"])
        sc = scenes[sc_idx]
        assert rec["name"] == "Car" and isinstance(rec["path"], str)
        assert rec["path"] == f"gt_database/{rec['image_idx']}_Car_{i}.bin"
        assert isinstance(rec["image_idx"], str) and rec["image_idx"] == f"{sc_idx:06d}"
        assert type(rec["gt_idx"]) is int and type(rec["num_points_in_gt"]) is int
        assert type(rec["difficulty"]) is int and rec["difficulty"] == 0
        assert type(rec["score"]) is float and rec["score"] == -1.0
        assert rec["box3d_lidar"].shape == (7,) and rec["box3d_lidar"].dtype == np.float64
        np.testing.assert_array_equal(rec["box3d_lidar"], sc.boxes[i])
        assert rec["bbox"].shape == (4,) and rec["bbox"].dtype == np.float64
        _check_points(tmp_path, rec, sc, i, 4, sc.boxes[i, :3], 1.0)
    assert any(r["num_points_in_gt"] == 0 for r in recs), "empty boxes are written too"
    assert any(r["num_points_in_gt"] >= 3 and r["gt_idx"] == 0 for r in recs)


def test_openpcdet_nuscenes_layout(tmp_path, scenes):
    pkl = write_openpcdet_gt_database(scenes, tmp_path, dataset="nuscenes")
    assert pkl == tmp_path / "nuscenes_dbinfos_10sweeps_withvelo.pkl"
    infos = _load(pkl)
    assert list(infos) == ["car"]
    for rec in infos["car"]:
        assert set(rec) == _OPCD_NUSC_KEYS
        assert type(rec["image_idx"]) is int and type(rec["gt_idx"]) is int
        assert rec["path"] == f"gt_database_10sweeps_withvelo/{rec['image_idx']}_car_{rec['gt_idx']}.bin"
        sc, i = scenes[rec["image_idx"]], rec["gt_idx"]
        assert rec["box3d_lidar"].shape == (9,) and rec["box3d_lidar"].dtype == np.float64
        np.testing.assert_array_equal(rec["box3d_lidar"][:7], sc.boxes[i])
        assert np.all(rec["box3d_lidar"][7:] == 0)
        _check_points(tmp_path, rec, sc, i, 5, sc.boxes[i, :3], 255.0)


def test_openpcdet_class_name(tmp_path, scenes):
    infos = _load(write_openpcdet_gt_database(scenes[:1], tmp_path, class_name="Vehicle"))
    assert list(infos) == ["Vehicle"] and infos["Vehicle"][0]["path"].startswith("gt_database/000000_Vehicle_")


# --- MMDetection3D ------------------------------------------------------------------------------

@pytest.mark.parametrize("prefix,cols,name,box_cols,scale", [("kitti", 4, "Car", 7, 1.0), ("nuscenes", 5, "car", 9, 255.0)])
def test_mmdet3d_layout(tmp_path, scenes, prefix, cols, name, box_cols, scale):
    pkl = write_mmdet3d_gt_database(scenes, tmp_path, prefix=prefix)
    assert pkl == tmp_path / f"{prefix}_dbinfos_train.pkl"
    infos = _load(pkl)
    assert list(infos) == [name]
    recs = infos[name]
    assert [r["group_id"] for r in recs] == list(range(len(recs)))
    assert len(recs) == sum(sc.boxes.shape[0] for sc in scenes)
    for rec in recs:
        assert set(rec) == _MMDET_KEYS
        assert type(rec["image_idx"]) is int and type(rec["gt_idx"]) is int and type(rec["group_id"]) is int
        assert type(rec["difficulty"]) is int and type(rec["num_points_in_gt"]) is int
        assert rec["path"] == f"{prefix}_gt_database/{rec['image_idx']}_{name}_{rec['gt_idx']}.bin"
        sc, i = scenes[rec["image_idx"]], rec["gt_idx"]
        b = rec["box3d_lidar"]
        assert b.shape == (box_cols,) and b.dtype == np.float32
        bottom = sc.boxes[i].copy()
        bottom[2] -= bottom[5] / 2
        np.testing.assert_allclose(b[:7], bottom, rtol=0, atol=1e-5)
        assert np.all(b[7:] == 0)
        _check_points(tmp_path, rec, sc, i, cols, b[:3].astype(np.float64), scale)


# --- generated scenes ---------------------------------------------------------------------------

def test_writers_on_generated_scenes(tmp_path):
    gen = [world.generate_scene("vehicle", 0), world.generate_scene("nuscenes_hdl32", 1)]
    infos = _load(write_openpcdet_gt_database(gen, tmp_path / "opcd"))
    recs = infos["Car"]
    assert len(recs) == sum(sc.boxes.shape[0] for sc in gen)
    for rec in recs:
        sc = gen[int(rec["image_idx"])]
        assert rec["num_points_in_gt"] == sc.num_points[rec["gt_idx"]]
        _check_points(tmp_path / "opcd", rec, sc, rec["gt_idx"], 4, sc.boxes[rec["gt_idx"], :3], 1.0)
    mm = _load(write_mmdet3d_gt_database(gen, tmp_path / "mm", prefix="nuscenes"))["car"]
    assert [r["num_points_in_gt"] for r in mm] == [r["num_points_in_gt"] for r in recs]
    write_kitti_dataset(gen, tmp_path / "kitti")
    for i, sc in enumerate(gen):
        d = tmp_path / "kitti" / "training"
        boxes, _ = read_kitti_labels(d / "label_2" / f"{i:06d}.txt", d / "calib" / f"{i:06d}.txt")
        np.testing.assert_allclose(boxes[:, :6], sc.boxes[:, :6], atol=1e-6)


# --- atomicity ----------------------------------------------------------------------------------

class _Boom(RuntimeError):
    pass


def _fail_on_call(monkeypatch, module, name, n):
    real = getattr(module, name)
    calls = {"k": 0}

    def wrapper(*a, **kw):
        calls["k"] += 1
        if calls["k"] == n:
            raise _Boom("injected failure")
        return real(*a, **kw)

    monkeypatch.setattr(module, name, wrapper)


@pytest.mark.parametrize("writer,module,hook", [
    (lambda s, r: write_openpcdet_gt_database(s, r), openpcdet_mod, "_object_points"),
    (lambda s, r: write_openpcdet_gt_database(s, r, dataset="nuscenes"), openpcdet_mod, "_object_points"),
    (lambda s, r: write_mmdet3d_gt_database(s, r), mmdet3d_mod, "_object_points"),
    (lambda s, r: write_kitti_dataset(s, r), kitti_mod, "_label_lines"),
])
def test_failure_mid_write_leaves_nothing(tmp_path, scenes, monkeypatch, writer, module, hook):
    _fail_on_call(monkeypatch, module, hook, 3)
    with pytest.raises(_Boom):
        writer(scenes, tmp_path)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []
    assert not [p for p in tmp_path.rglob("*") if ".simfuse-tmp-" in p.name]


@pytest.mark.parametrize("writer,module,hook,n", [
    (lambda s, r: write_openpcdet_gt_database(s, r), openpcdet_mod, "_object_points", 7),
    (lambda s, r: write_mmdet3d_gt_database(s, r), mmdet3d_mod, "_object_points", 7),
    (lambda s, r: write_kitti_dataset(s, r), kitti_mod, "_label_lines", 2),
])
def test_failure_keeps_previous_database(tmp_path, scenes, monkeypatch, writer, module, hook, n):
    writer(scenes[:2], tmp_path)
    before = _snapshot(tmp_path)
    _fail_on_call(monkeypatch, module, hook, n)
    with pytest.raises(_Boom):
        writer(scenes[1:], tmp_path)
    assert _snapshot(tmp_path) == before
    assert not [p for p in tmp_path.rglob("*") if ".simfuse-tmp-" in p.name]


def test_failure_while_pickling_keeps_previous(tmp_path, scenes, monkeypatch):
    write_openpcdet_gt_database(scenes[:1], tmp_path)
    before = _snapshot(tmp_path)

    def bad_dumps(*a, **kw):
        raise _Boom("pickle failed")

    monkeypatch.setattr(openpcdet_mod.pickle, "dumps", bad_dumps)
    with pytest.raises(_Boom):
        write_openpcdet_gt_database(scenes, tmp_path)
    assert _snapshot(tmp_path) == before, "the new directory is not swapped in before the index is ready"


def test_atomic_helpers(tmp_path):
    target = tmp_path / "a" / "x.bin"
    atomic_write_bytes(target, b"old")
    real_fsync = os.fsync

    def bad_fsync(fd):
        raise _Boom("disk full")

    import simfuse._atomic as at

    at.os.fsync = bad_fsync
    try:
        with pytest.raises(_Boom):
            atomic_write_bytes(target, b"new-and-longer")
        with pytest.raises(_Boom):
            atomic_pickle(target, {"k": 1})
    finally:
        at.os.fsync = real_fsync
    assert target.read_bytes() == b"old" and sorted(p.name for p in target.parent.iterdir()) == ["x.bin"]
    d = tmp_path / "dir"
    with staged_directory(d) as tmp:
        (tmp / "f").write_text("1")
    with pytest.raises(_Boom):
        with staged_directory(d) as tmp:
            (tmp / "g").write_text("2")
            raise _Boom("stop")
    assert sorted(p.name for p in d.iterdir()) == ["f"]
    with staged_directory(d) as tmp:
        (tmp / "h").write_text("3")
    assert sorted(p.name for p in d.iterdir()) == ["h"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "dir"]


# --- bad input ----------------------------------------------------------------------------------

@pytest.mark.parametrize("writer", [
    write_kitti_dataset, write_openpcdet_gt_database, write_mmdet3d_gt_database,
])
def test_bad_input(tmp_path, scenes, writer):
    with pytest.raises(TypeError, match="single Scene"):
        writer(scenes[0], tmp_path)
    with pytest.raises(ValueError, match="at least one"):
        writer([], tmp_path)
    with pytest.raises(TypeError, match=r"scenes\[1\]"):
        writer([scenes[0], scenes[0].points], tmp_path)
    with pytest.raises(TypeError, match="root"):
        writer(scenes, 42)
    bad = Scene(scenes[0].points, scenes[0].boxes, np.full(scenes[0].boxes.shape[0], 3), scenes[0].num_points,
                np.zeros(3), "x", "x", 1.8, 0, 0)
    with pytest.raises(ValueError, match="labels"):
        writer([bad], tmp_path)
    nan = Scene(np.full((2, 4), np.nan), np.zeros((0, 7)), np.zeros(0), np.zeros(0), np.zeros(3), "x", "x", 1.8, 0, 0)
    with pytest.raises(ValueError, match="points"):
        writer([nan], tmp_path)
    with pytest.raises(ValueError, match="class_name"):
        writer(scenes, tmp_path, class_name="a/b")
    assert _tree(tmp_path) == []


def test_bad_options(tmp_path, scenes):
    with pytest.raises(ValueError, match="split"):
        write_kitti_dataset(scenes, tmp_path, split="val")
    with pytest.raises(ValueError, match="dataset"):
        write_openpcdet_gt_database(scenes, tmp_path, dataset="waymo")
    with pytest.raises(ValueError, match="prefix"):
        write_mmdet3d_gt_database(scenes, tmp_path, prefix="lyft")
    with pytest.raises(TypeError, match="label_path"):
        read_kitti_labels(3, tmp_path / "c.txt")
    assert _tree(tmp_path) == []


def test_atomic_writes_get_umask_permissions(tmp_path):
    import os
    import stat

    from simfuse._atomic import atomic_write_bytes, staged_directory

    old = os.umask(0o022)
    try:
        f = atomic_write_bytes(tmp_path / "a.bin", b"x")
        with staged_directory(tmp_path / "d") as d:
            (d / "inner.txt").write_text("y")
    finally:
        os.umask(old)
    assert stat.S_IMODE(f.stat().st_mode) == 0o644  # not mkstemp's private 0600
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755  # not mkdtemp's 0700
