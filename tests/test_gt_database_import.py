"""Importers of gt databases (simfuse.io.gt_database) on files written in the real layouts."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from simfuse.io.gt_database import (
    instances_from_scenes,
    iter_mmdet3d_gt_database,
    iter_openpcdet_gt_database,
    read_dbinfos,
)
from simfuse.io import mmdet3d as mmdet3d_writers
from simfuse.io import openpcdet as openpcdet_writers
from simfuse.synthetic import Scene

from .helpers import hand_scene


def _scene(seed: int) -> Scene:
    return hand_scene(seed)


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def _assert_same_instances(got, want, atol=1e-5):
    assert len(got) == len(want) > 0
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.box, w.box, atol=1e-6)
        assert g.label == w.label
        assert g.points.shape[0] == w.points.shape[0]
        np.testing.assert_allclose(_sorted_rows(g.points[:, :3]), _sorted_rows(w.points[:, :3]), atol=atol)
        np.testing.assert_allclose(g.origin, 0.0)


def test_openpcdet_kitti_round_trip(tmp_path):
    writers = openpcdet_writers
    scenes = [_scene(s) for s in range(3)]
    pkl = writers.write_openpcdet_gt_database(scenes, tmp_path, dataset="kitti")
    infos = read_dbinfos(pkl)
    got = list(iter_openpcdet_gt_database(pkl, tmp_path, classes=[next(iter(infos))]))
    want = list(instances_from_scenes(scenes))
    _assert_same_instances(got, want)
    # the writer numbers frames by their position in `scenes`, KITTI-style zero-padded
    assert {g.frame_id for g in got} == {f"{i:06d}" for i in range(len(scenes))}
    assert all(g.points.shape[1] == 4 for g in got)


def test_openpcdet_nuscenes_five_columns_and_velocity(tmp_path):
    writers = openpcdet_writers
    scenes = [_scene(s) for s in range(2)]
    pkl = writers.write_openpcdet_gt_database(scenes, tmp_path, dataset="nuscenes")
    infos = read_dbinfos(pkl)
    rec = next(iter(infos.values()))[0]
    assert np.asarray(rec["box3d_lidar"]).shape == (9,)
    got = list(iter_openpcdet_gt_database(pkl, tmp_path, num_point_features=5))
    assert all(g.points.shape[1] == 5 and g.box.shape == (7,) for g in got)
    _assert_same_instances(got, list(instances_from_scenes(scenes)))


def test_mmdet3d_bottom_centre(tmp_path):
    writers = mmdet3d_writers
    scenes = [_scene(s) for s in range(2)]
    pkl = writers.write_mmdet3d_gt_database(scenes, tmp_path, prefix="kitti")
    got = list(iter_mmdet3d_gt_database(pkl, tmp_path))
    _assert_same_instances(got, list(instances_from_scenes(scenes)))
    # Reading the same files as if they were OpenPCDet's (centre-relative) is off by dz/2 in z.
    wrong = list(iter_openpcdet_gt_database(pkl, tmp_path))
    assert not np.allclose(wrong[0].box[2], got[0].box[2])


def _write_db(tmp_path, records, arrays, name="Car"):
    (tmp_path / "gt_database").mkdir(exist_ok=True)
    for rec, arr in zip(records, arrays):
        arr.tofile(tmp_path / rec["path"])
    pkl = tmp_path / "db.pkl"
    with open(pkl, "wb") as f:
        pickle.dump({name: records}, f)
    return pkl


def _record(i, box, n, path=None):
    return {
        "name": "Car", "path": path or f"gt_database/0_Car_{i}.bin", "image_idx": "000000", "gt_idx": i,
        "box3d_lidar": np.asarray(box, dtype=np.float32), "num_points_in_gt": n, "difficulty": 0,
    }


def test_filters_min_points_and_class(tmp_path):
    box = [10, 0, -1, 4, 2, 1.5, 0.3]
    recs = [_record(0, box, 3), _record(1, box, 12)]
    arrs = [np.zeros((3, 4), np.float32), np.zeros((12, 4), np.float32)]
    pkl = _write_db(tmp_path, recs, arrs)
    got = list(iter_openpcdet_gt_database(pkl, classes=["Car"], min_points=5))
    assert [g.box_index for g in got] == [1]
    np.testing.assert_allclose(got[0].points[:, :3], np.tile(np.float32(box[:3]), (12, 1)))
    with pytest.raises(ValueError, match="Pedestrian"):
        list(iter_openpcdet_gt_database(pkl, classes=["Pedestrian"]))


def test_float64_fallback_and_truncated_file(tmp_path):
    box = [10, 0, -1, 4, 2, 1.5, 0.3]
    pts = np.random.default_rng(0).normal(size=(7, 4))
    pkl = _write_db(tmp_path, [_record(0, box, 7)], [pts.astype(np.float64)])
    got = list(iter_openpcdet_gt_database(pkl))
    np.testing.assert_allclose(got[0].points[:, 3], pts[:, 3], rtol=1e-6)
    # truncate: 7 records announced, 5 stored
    pts[:5].astype(np.float32).tofile(tmp_path / "gt_database/0_Car_0.bin")
    with pytest.raises(ValueError, match="0_Car_0.bin"):
        list(iter_openpcdet_gt_database(pkl))


def test_fakelidar_boxes(tmp_path):
    # fake-lidar [x, y, z_bottom, w, l, h, r]
    fake = [10.0, 2.0, -1.7, 1.8, 4.2, 1.5, 0.4]
    pkl = _write_db(tmp_path, [_record(0, fake, 2)], [np.zeros((2, 4), np.float32)])
    (got,) = list(iter_openpcdet_gt_database(pkl, fakelidar=True))
    np.testing.assert_allclose(got.box, [10.0, 2.0, -1.7 + 0.75, 4.2, 1.8, 1.5, -(0.4 + np.pi / 2)], atol=1e-6)
    # points are relative to the *stored* xyz, i.e. the bottom centre for fake-lidar
    np.testing.assert_allclose(got.points[:, 2], -1.7, atol=1e-6)


def test_bad_files(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        read_dbinfos(tmp_path / "nope.pkl")
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="bad.pkl"):
        read_dbinfos(bad)
    foreign = tmp_path / "foreign.pkl"
    with open(foreign, "wb") as f:
        pickle.dump([1, 2, 3], f)
    with pytest.raises(ValueError, match="foreign.pkl"):
        read_dbinfos(foreign)
    lacking = tmp_path / "lacking.pkl"
    with open(lacking, "wb") as f:
        pickle.dump({"Car": [{"name": "Car"}]}, f)
    with pytest.raises(ValueError, match="lacks keys"):
        list(iter_openpcdet_gt_database(lacking))


def test_scene_instances_carry_enlarged_context():
    scene = hand_scene(11)
    with_ctx = list(instances_from_scenes([scene]))
    without = list(instances_from_scenes([scene], context_margin=None))
    assert all(i.context is None for i in without)
    for inst in with_ctx:
        got = {tuple(r) for r in inst.context.tolist()}
        assert {tuple(r) for r in inst.points.tolist()} <= got
        assert inst.context.shape[0] >= inst.points.shape[0]
