"""``simfuse memory calibrate`` from OpenPCDet nuScenes and Waymo infos and from MMDetection3D v2
infos (issue 23 item 6, docs/decisions.md D-23.13): synthetic vehicle scenes written in each
framework's layout (the gt databases with simfuse's writers; the infos and point files as the
frameworks' converters write them, by the helpers below), calibrated through the CLI and compared
with ``ObjectMemory.calibrate`` in Python on the scenes themselves; the MMDetection3D KITTI camera
boxes checked against OpenPCDet's own ``gt_boxes_lidar`` of the real six-frame sample."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from simfuse import ObjectMemory
from simfuse.cli import main
from simfuse.gate import calibrate
from simfuse.cli._calibrate import memory_frame_ids
from simfuse.cli._sources import detect_format, read_source_infos
from simfuse.io import kitti_calibration, write_openpcdet_gt_database
from simfuse.repair import Frame
from simfuse.synthetic import generate_scenes

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
MINI = SHARED / "data" / "openpcdet_kitti_mini"
SEEDS = range(200, 206)
MIN_POS = 15  # bins with fewer positives inherit; below it the 0-9 pts bin of 6 frames checks nothing (D-23.12)


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes("vehicle", SEEDS, progress=False)


def _cars(sc):
    return np.asarray(sc.labels) == 1


def _build(root, scenes, argv_extra, **writer):
    db = write_openpcdet_gt_database(scenes, root / "src", **writer)
    mem = root / "mem"
    assert main(["--quiet", "memory", "build", "--dbinfos", str(db), "--out", str(mem), *argv_extra]) == 0
    return mem


def _calibrate(mem, infos, points, *extra):
    out = mem.parent / "cal"
    rc = main(["--quiet", "memory", "calibrate", str(mem), "--infos", str(infos), "--points", str(points),
               "--min-positives", str(MIN_POS), "--seed", "1", "--out", str(out), *map(str, extra)])
    assert rc == 0
    return ObjectMemory.load(out).calibration


def _python(mem, frames):
    return calibrate(ObjectMemory.load(mem), frames, seed=1, min_positives=MIN_POS, progress=False).calibration


def _own_ids(mem, read, want):
    """The CLI finds each frame's own entries in the memory (by box) whatever the infos call the frame."""
    assert memory_frame_ids(ObjectMemory.load(mem), read) == want
    return want


KITTI_IDS = [f"{i:06d}" for i in range(len(SEEDS))]  # simfuse's KITTI-layout gt database: image_idx "000000"
INDEX_IDS = [str(i) for i in range(len(SEEDS))]  # OpenPCDet's nuScenes gt database: image_idx = the info's index


# ------------------------------------------------------------------------------------ nuScenes
def write_nuscenes(scenes, root):
    """OpenPCDet nuScenes infos (``fill_trainval_infos``'s keys that its dataset reads) and the
    ``samples/LIDAR_TOP/*.pcd.bin`` files: (N, 5) float32 x y z intensity (0..255) ring."""
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    infos = []
    for i, sc in enumerate(scenes):
        rel = f"samples/LIDAR_TOP/n000-2018-07-24__LIDAR_TOP__{1532400000000000 + i}.pcd.bin"
        p = np.asarray(sc.points, np.float32)
        np.c_[p[:, :3], p[:, 3] * np.float32(255.0), np.zeros(len(p), np.float32)].astype(np.float32).tofile(root / rel)
        m = len(sc.boxes)
        names = np.array(["car" if c == 1 else "truck" for c in sc.labels])
        infos.append({"lidar_path": rel, "token": f"tok{i}", "sweeps": [], "timestamp": i,
                      "gt_boxes": np.c_[np.asarray(sc.boxes), np.zeros((m, 2))], "gt_names": names,
                      "num_lidar_pts": np.asarray(sc.num_points), "num_radar_pts": np.zeros(m, np.int64)})
    with open(root / "nuscenes_infos_10sweeps_train.pkl", "wb") as f:
        pickle.dump(infos, f)
    return root / "nuscenes_infos_10sweeps_train.pkl"


def _nus_frames(scenes, ids):
    for sc, fid in zip(scenes, ids):
        p = np.asarray(sc.points, np.float32)
        pts = np.c_[p[:, :3], p[:, 3] * np.float32(255.0), np.zeros(len(p), np.float32)].astype(np.float32)
        keep = _cars(sc) & (np.asarray(sc.num_points) > 0)
        yield Frame(fid, pts, np.asarray(sc.boxes)[keep], np.ones(int(keep.sum()), np.int64), np.ones(int(keep.sum())),
                    (0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def nus(scenes, tmp_path_factory):
    root = tmp_path_factory.mktemp("nus")
    mem = _build(root, scenes, ["--classes", "car", "--num-point-features", "5"], dataset="nuscenes")
    data = root / "v1.0-trainval"
    return mem, write_nuscenes(scenes, data), data


def test_openpcdet_nuscenes_equals_python(scenes, nus):
    mem, infos, data = nus
    fmt, read = read_source_infos(infos, data)
    assert fmt == "openpcdet-nuscenes"
    assert read[0].frame_id == "n000-2018-07-24__LIDAR_TOP__1532400000000000.pcd"  # Path(lidar_path).stem
    cal = _calibrate(mem, infos, data, "--num-point-features", 5)  # --classes: the manifest's ['car']
    assert cal.n_frames == len(SEEDS)
    ref = _python(mem, _nus_frames(scenes, _own_ids(mem, read, INDEX_IDS)))
    assert cal.to_dict() == ref.to_dict()


# ------------------------------------------------------------------------------------ Waymo
def write_waymo(scenes, root, sequence="segment-1234_with_camera_labels"):
    """OpenPCDet Waymo infos (``process_single_sequence``'s keys) and ``waymo_processed_data/
    {sequence}/{sample_idx:04d}.npy``: (N, 6) float32 x y z intensity elongation NLZ-flag, raw
    intensity (OpenPCDet's get_lidar applies tanh), plus points in a no-label zone (flag 1)."""
    d = root / "waymo_processed_data" / sequence
    d.mkdir(parents=True)
    infos = []
    for i, sc in enumerate(scenes):
        p = np.asarray(sc.points, np.float32)
        raw = np.arctanh(np.clip(p[:, 3], 0.0, 0.999)).astype(np.float32)
        rows = np.c_[p[:, :3], raw, np.zeros(len(p)), -np.ones(len(p))]
        nlz = np.c_[np.full((5, 3), 50.0), np.zeros((5, 2)), np.ones(5)]  # dropped by get_lidar
        np.save(d / f"{i:04d}.npy", np.concatenate([rows, nlz]).astype(np.float32))
        m = len(sc.boxes)
        annos = {"name": np.array(["Vehicle" if c == 1 else "Cyclist" for c in sc.labels]),
                 "difficulty": np.zeros(m, np.int32), "num_points_in_gt": np.asarray(sc.num_points),
                 "gt_boxes_lidar": np.c_[np.asarray(sc.boxes), np.zeros((m, 2))]}
        infos.append({"point_cloud": {"num_features": 5, "lidar_sequence": sequence, "sample_idx": i},
                      "frame_id": f"{sequence}_{i:03d}", "annos": annos})
    with open(root / "waymo_infos_train.pkl", "wb") as f:
        pickle.dump(infos, f)
    return root / "waymo_infos_train.pkl", root / "waymo_processed_data"


def test_openpcdet_waymo_equals_python(scenes, tmp_path):
    mem = _build(tmp_path, scenes, ["--classes", "Vehicle"], class_name="Vehicle", truck_name="Cyclist")
    infos, points = write_waymo(scenes, tmp_path)
    fmt, read = read_source_infos(infos, points)
    assert fmt == "openpcdet-waymo" and read[2].frame_id == "segment-1234_with_camera_labels_002"
    cal = _calibrate(mem, infos, points, "--num-point-features", 4)
    frames = []
    for sc, r, fid in zip(scenes, read, _own_ids(mem, read, KITTI_IDS)):
        p = np.asarray(sc.points, np.float32).copy()
        p[:, 3] = np.tanh(np.arctanh(np.clip(p[:, 3], 0.0, 0.999)).astype(np.float32))  # as get_lidar reads it
        keep = _cars(sc) & (np.asarray(sc.num_points) > 0)
        frames.append(Frame(fid, p, np.asarray(sc.boxes)[keep], np.ones(int(keep.sum()), np.int64),
                            np.ones(int(keep.sum())), (0.0, 0.0, 0.0)))
    assert cal.to_dict() == _python(mem, frames).to_dict()
    # a Waymo memory is 'Vehicle': --classes Car (KITTI's name) is refused before any work
    rc = main(["--quiet", "memory", "calibrate", str(mem), "--infos", str(infos), "--points", str(points),
               "--classes", "Car", "--out", str(tmp_path / "x")])
    assert rc == 2 and not (tmp_path / "x").exists()


# ------------------------------------------------------------------------------------ MMDetection3D v2
def _lidar2cam():
    c = kitti_calibration()
    tr = np.vstack([c["Tr_velo_to_cam"], [0, 0, 0, 1.0]])
    r0 = np.eye(4)
    r0[:3, :3] = c["R0_rect"]
    return r0 @ tr


def _to_camera(boxes, lidar2cam):
    """LiDAR boxes (method.md §1) to KITTI camera boxes [x, y, z, l, h, w, ry] (bottom centre), as
    mmdet3d's update_kitti_infos_to_v2 stores them (written out here, not simfuse's inverse)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    bottom = np.c_[b[:, :2], b[:, 2] - b[:, 5] / 2, np.ones(len(b))]
    xyz = (lidar2cam @ bottom.T).T[:, :3]
    return np.c_[xyz, b[:, 3], b[:, 5], b[:, 4], -b[:, 6] - np.pi / 2]


def write_mmdet3d(scenes, root, dataset):
    """MMDetection3D v2 infos (``metainfo`` + ``data_list``) and ``points/{i:06d}.bin`` files."""
    (root / "points").mkdir(parents=True)
    cats = {"Pedestrian": 0, "Cyclist": 1, "Car": 2} if dataset == "kitti" else {"car": 0, "truck": 1}
    cols = 4 if dataset == "kitti" else 5
    data_list = []
    l2c = _lidar2cam()
    for i, sc in enumerate(scenes):
        p = np.asarray(sc.points, np.float32)
        (p if cols == 4 else np.c_[p[:, :3], p[:, 3] * np.float32(255.0), np.zeros(len(p))]).astype(
            np.float32).tofile(root / "points" / f"{i:06d}.bin")
        b = np.asarray(sc.boxes, np.float64)
        if dataset == "kitti":
            b3d, labels = _to_camera(b, l2c), [2 if c == 1 else -1 for c in sc.labels]
        else:  # nuScenes: LiDAR gravity centre
            b3d, labels = b, [0 if c == 1 else 1 for c in sc.labels]
        inst = [{"bbox_3d": list(map(float, row)), "bbox_label_3d": int(lab), "bbox_label": int(lab),
                 "num_lidar_pts": int(n)} for row, lab, n in zip(b3d, labels, sc.num_points)]
        info = {"sample_idx": i, "lidar_points": {"num_pts_feats": cols, "lidar_path": f"{i:06d}.bin"},
                "instances": inst}
        if dataset == "kitti":
            info["images"] = {"CAM2": {"img_path": f"{i:06d}.png", "lidar2cam": l2c.tolist()}}
        data_list.append(info)
    with open(root / f"{dataset}_infos_train.pkl", "wb") as f:
        pickle.dump({"metainfo": {"categories": cats, "dataset": dataset, "info_version": "1.1"},
                     "data_list": data_list}, f)
    return root / f"{dataset}_infos_train.pkl", root / "points"


@pytest.mark.parametrize("dataset", ["kitti", "nuscenes"])
def test_mmdet3d_v2_equals_python(scenes, tmp_path, dataset):
    if dataset == "kitti":
        mem = _build(tmp_path, scenes, ["--classes", "Car"])
    else:
        mem = _build(tmp_path, scenes, ["--classes", "car", "--num-point-features", "5"], dataset="nuscenes")
    infos, points = write_mmdet3d(scenes, tmp_path, dataset)
    fmt, read = read_source_infos(infos, points)
    assert fmt == "mmdet3d" and [r.frame_id for r in read] == [str(i) for i in range(len(scenes))]
    for r, sc in zip(read, scenes):  # the boxes come back in the centre convention of method.md §1
        keep = _cars(sc) & (np.asarray(sc.num_points) > 0)
        got = r.boxes[np.array([n in ("Car", "car") for n in r.names], bool)]
        np.testing.assert_allclose(got, np.asarray(sc.boxes)[keep], atol=1e-9)
    cal = _calibrate(mem, infos, points, "--num-point-features", 4 if dataset == "kitti" else 5)
    ids = _own_ids(mem, read, KITTI_IDS if dataset == "kitti" else INDEX_IDS)
    frames = [Frame(fid, np.fromfile(r.scan, np.float32).reshape(-1, r.columns),
                    np.asarray(sc.boxes)[_cars(sc) & (np.asarray(sc.num_points) > 0)],
                    np.ones(int((_cars(sc) & (np.asarray(sc.num_points) > 0)).sum()), np.int64),
                    np.ones(int((_cars(sc) & (np.asarray(sc.num_points) > 0)).sum())), (0.0, 0.0, 0.0))
              for r, sc, fid in zip(read, scenes, ids)]
    assert cal.to_dict() == _python(mem, frames).to_dict()


def test_mmdet3d_waymo_boxes_are_bottom_centre(tmp_path):
    box = [10.0, 2.0, -1.0, 4.5, 1.9, 1.6, 0.3]  # LiDARInstance3DBoxes: z at the bottom
    info = {"sample_idx": 7, "lidar_points": {"num_pts_feats": 6, "lidar_path": "7.bin"},
            "instances": [{"bbox_3d": box, "bbox_label_3d": 0}, {"bbox_3d": box, "bbox_label_3d": -1}]}
    path = tmp_path / "waymo_infos_train.pkl"
    path.write_bytes(pickle.dumps({"metainfo": {"categories": {"Car": 0}, "dataset": "waymo"}, "data_list": [info]}))
    _, (r,) = read_source_infos(path, tmp_path)
    np.testing.assert_allclose(r.boxes, [[10.0, 2.0, -0.2, 4.5, 1.9, 1.6, 0.3]])
    assert r.names == ["Car"] and r.columns == 6 and r.scan == tmp_path / "7.bin"


def test_bad_infos_named(tmp_path, scenes):
    def err(path, **kw):
        with pytest.raises(ValueError) as exc:
            read_source_infos(path, tmp_path, **kw)
        return str(exc.value)

    p = tmp_path / "x.pkl"
    p.write_bytes(pickle.dumps({"Car": [{"name": "Car"}]}))
    assert "gt-database index" in err(p)
    p.write_bytes(pickle.dumps([{"foo": 1}]))
    assert "--infos" in err(p) and "--format" in err(p)
    p.write_bytes(pickle.dumps({"metainfo": {"categories": {"Car": 0}, "dataset": "lyft"}, "data_list": []}))
    assert "'lyft'" in err(p)
    p.write_bytes(pickle.dumps({"metainfo": {"categories": {"Car": 0}, "dataset": "kitti"}, "data_list": [
        {"sample_idx": 0, "lidar_points": {"lidar_path": "0.bin"}, "instances": [{"bbox_3d": [0] * 7,
                                                                                  "bbox_label_3d": 0}]}]}))
    assert "lidar2cam" in err(p)
    infos = write_nuscenes(scenes[:1], tmp_path / "n")
    assert "--format: openpcdet-waymo given" in err(infos, fmt="openpcdet-waymo")
    assert detect_format([{"point_cloud": {"lidar_idx": "0"}, "annos": {}}], p) == "openpcdet-kitti"


needs_mini = pytest.mark.skipif(
    not (MINI / "kitti_infos_train.pkl").is_file(),
    reason=f"OpenPCDet's KITTI sample not found at {MINI} (a plain clone has no ../shared; set SIMFUSE_SHARED)")


@needs_mini
def test_mmdet3d_kitti_camera_boxes_match_openpcdet_on_real_frames(tmp_path):
    """The real six frames: MMDetection3D v2 infos made as update_kitti_infos_to_v2 makes them
    (bbox_3d = location, dimensions, rotation_y; lidar2cam = R0_rect @ Tr_velo_to_cam) read back to
    OpenPCDet's own gt_boxes_lidar (its boxes3d_kitti_camera_to_lidar)."""
    with open(MINI / "kitti_infos_train.pkl", "rb") as f:
        infos = pickle.load(f)
    names = sorted({str(n) for i in infos for n in i["annos"]["name"] if n != "DontCare"})
    data_list = []
    for i in infos:
        a, c = i["annos"], i["calib"]
        m = len(a["gt_boxes_lidar"])
        r0 = np.eye(4)
        r0[:3, :3] = np.asarray(c["R0_rect"])[:3, :3]
        tr = np.asarray(c["Tr_velo_to_cam"])
        tr = np.vstack([tr[:3], [0, 0, 0, 1.0]])
        inst = [{"bbox_3d": [*a["location"][k], *a["dimensions"][k], float(a["rotation_y"][k])],
                 "bbox_label_3d": names.index(str(a["name"][k]))} for k in range(m)]
        data_list.append({"sample_idx": int(i["point_cloud"]["lidar_idx"]), "instances": inst,
                          "lidar_points": {"num_pts_feats": 4, "lidar_path": f"{i['point_cloud']['lidar_idx']}.bin"},
                          "images": {"CAM2": {"lidar2cam": (r0 @ tr).tolist()}}})
    path = tmp_path / "kitti_infos_train.pkl"
    path.write_bytes(pickle.dumps({"metainfo": {"categories": {n: k for k, n in enumerate(names)},
                                                "dataset": "kitti"}, "data_list": data_list}))
    _, read = read_source_infos(path, MINI / "training" / "velodyne")
    for r, i in zip(read, infos):
        want = np.asarray(i["annos"]["gt_boxes_lidar"], np.float64)
        assert r.names == [str(n) for n in i["annos"]["name"][: len(want)]]
        got = r.boxes.copy()
        d = (got[:, 6] - want[:, 6] + np.pi) % (2 * np.pi) - np.pi  # OpenPCDet leaves yaw unwrapped
        np.testing.assert_allclose(got[:, :6], want[:, :6], atol=1e-5)
        np.testing.assert_allclose(d, 0.0, atol=1e-6)
        assert r.scan.is_file()


TINY30 = SHARED / "data" / "kitti_tiny30"


@pytest.mark.skipif(not (TINY30 / "label_2").is_dir(),
                    reason=f"kitti_tiny30 not found at {TINY30} (a plain clone has no ../shared; set SIMFUSE_SHARED)")
def test_real_kitti_tiny30_right_setup_calibrates(tmp_path, capsys):
    """30 real KITTI frames (64 cars) as MMDetection3D v2 infos (bbox_3d straight from the label
    files' camera fields, lidar2cam from the real calib files): a right setup at the default
    --min-positives 20 calibrates without refusal, and equals the Python calibration on the frames
    read with simfuse's KITTI label reader."""
    from simfuse.boxes import points_in_boxes_mask
    from simfuse.io import read_kitti_calibration, read_kitti_objects
    from simfuse.memory import SourceInstance

    data_list, frames, inst = [], [], []
    for n, lab in enumerate(sorted((TINY30 / "label_2").glob("*.txt"))):
        c = read_kitti_calibration(TINY30 / "calib" / lab.name)
        r0 = np.eye(4)
        r0[:3, :3] = c["R0_rect"]
        l2c = r0 @ np.vstack([c["Tr_velo_to_cam"], [0, 0, 0, 1.0]])
        rows = [line.split() for line in lab.read_text().splitlines() if line.split() and line.split()[0] != "DontCare"]
        # label fields: type trunc occ alpha x1 y1 x2 y2 h w l x y z ry -> bbox_3d [x, y, z, l, h, w, ry]
        inst_v2 = [{"bbox_3d": [float(r[11]), float(r[12]), float(r[13]), float(r[10]), float(r[8]), float(r[9]),
                                float(r[14])], "bbox_label_3d": 2 if r[0] == "Car" else -1} for r in rows]
        data_list.append({"sample_idx": n, "instances": inst_v2, "images": {"CAM2": {"lidar2cam": l2c.tolist()}},
                          "lidar_points": {"num_pts_feats": 4, "lidar_path": f"{lab.stem}.bin"}})
        o = read_kitti_objects(lab, TINY30 / "calib" / lab.name)
        boxes = o.boxes[np.array([nm == "Car" for nm in o.names], bool)]
        pts = np.fromfile(TINY30 / "velodyne" / f"{lab.stem}.bin", np.float32).reshape(-1, 4)
        frames.append(Frame(lab.stem, pts, boxes, np.ones(len(boxes), np.int64), np.ones(len(boxes)), (0.0, 0.0, 0.0)))
        inside = points_in_boxes_mask(pts, boxes)
        inst += [SourceInstance(pts[inside[j]], boxes[j], 1, np.zeros(3), lab.stem, j)
                 for j in range(len(boxes)) if inside[j].any()]
    infos = tmp_path / "kitti_infos_train.pkl"
    infos.write_bytes(pickle.dumps({"metainfo": {"categories": {"Pedestrian": 0, "Cyclist": 1, "Car": 2},
                                                 "dataset": "kitti"}, "data_list": data_list}))
    mem = tmp_path / "mem"
    ObjectMemory.build(inst, progress=False, class_names=["Car"]).save(mem)
    rc = main(["--quiet", "memory", "calibrate", str(mem), "--infos", str(infos), "--points", str(TINY30 / "velodyne")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    with_cars = len({i.frame_id for i in inst})  # frames without a car have no entry to find
    assert 0 < with_cars < 30 and "on 30 source frames" in out and f"{with_cars} of them found in the memory" in out
    cal = ObjectMemory.load(mem).calibration
    ref = calibrate(ObjectMemory.load(mem).with_calibration(None), frames, progress=False).calibration
    assert cal.to_dict() == ref.to_dict()
    assert any(p >= 20 for p, _ in cal.counts) and not all(cal.inherited)
