"""Real files: six KITTI frames with the infos, dbinfos and gt database OpenPCDet's own
``create_kitti_infos`` wrote (../shared/data/openpcdet_kitti_mini, see its README), read by the
gt-database importer, the KITTI readers, AP's difficulty levels and the CLI; plus the CLI's
handling of a dbinfos pkl and of Waymo infos given as ``--gt``."""

from __future__ import annotations

import json
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

from simfuse.boxes import points_in_boxes_mask
from simfuse.cli import main
from simfuse.cli._io import points_loader, read_ground_truth
from simfuse.integrations.openpcdet import write_pseudo_labels
from simfuse.io import (iter_openpcdet_gt_database, kitti_ap_inputs, read_kitti_objects, read_openpcdet_kitti_infos,
                        read_openpcdet_kitti_results)
from simfuse.metrics import average_precision

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
MINI = SHARED / "data" / "openpcdet_kitti_mini"
needs_mini = pytest.mark.skipif(
    not (MINI / "kitti_dbinfos_train.pkl").is_file(),
    reason=f"OpenPCDet's KITTI sample not found at {MINI} (a plain clone has no ../shared; set SIMFUSE_SHARED)")


@pytest.fixture(scope="module")
def infos():
    with open(MINI / "kitti_infos_train.pkl", "rb") as f:
        return {i["point_cloud"]["lidar_idx"]: i for i in pickle.load(f)}


@pytest.fixture(scope="module")
def dbinfos():
    with open(MINI / "kitti_dbinfos_train.pkl", "rb") as f:
        return pickle.load(f)


def _scan(fid):
    return np.fromfile(MINI / "training" / "velodyne" / f"{fid}.bin", np.float32).reshape(-1, 4)


# --------------------------------------------------------------------------------------------
# gt database


@needs_mini
def test_gt_database_import_reproduces_every_record(infos, dbinfos):
    records = {(r["image_idx"], int(r["gt_idx"])): r for v in dbinfos.values() for r in v}
    inst = list(iter_openpcdet_gt_database(MINI / "kitti_dbinfos_train.pkl"))
    assert len(inst) == len(records) == 10
    names = sorted(dbinfos)
    for i in inst:
        rec = records[(i.frame_id, i.box_index)]
        a = infos[i.frame_id]["annos"]
        assert names[i.label - 1] == rec["name"] == a["name"][i.box_index]
        assert i.points.shape == (rec["num_points_in_gt"], 4)  # every stored point, exact count
        # boxes in our convention: the imported box is OpenPCDet's gt_boxes_lidar row ...
        np.testing.assert_allclose(i.box, a["gt_boxes_lidar"][i.box_index], atol=1e-6)
        # ... and holds, by the closed in-box test, exactly the points OpenPCDet's infos count
        # (in_hull on the scan), while with the 1 cm x/y margin of OpenPCDet's points_in_boxes_cpu
        # (which cut the database) it holds every stored point
        inside = np.asarray(points_in_boxes_mask(i.points, i.box[None]))[0]
        assert inside.sum() == a["num_points_in_gt"][i.box_index]
        grown = i.box + [0, 0, 0, 0.02, 0.02, 0, 0]
        assert np.asarray(points_in_boxes_mask(i.points, grown[None]))[0].all()
        # back in the sensor frame: the database points are points of the real scan
        scan = _scan(i.frame_id)
        in_scan = np.asarray(points_in_boxes_mask(scan, i.box[None]))[0]
        assert in_scan.sum() == a["num_points_in_gt"][i.box_index]
        d = np.abs(scan[in_scan][:, None, :3] - i.points[None, :, :3]).max(-1).min(1)
        assert d.max() < 1e-4


# --------------------------------------------------------------------------------------------
# KITTI readers and AP difficulty on real labels


@needs_mini
def test_infos_and_label_files_agree(infos):
    from_infos = read_openpcdet_kitti_infos(MINI / "kitti_infos_train.pkl")
    assert sorted(from_infos) == sorted(infos) == [f"{i:06d}" for i in range(6)]
    for fid, lab in from_infos.items():
        files = read_kitti_objects(MINI / "training" / "label_2" / f"{fid}.txt", MINI / "training" / "calib" / f"{fid}.txt")
        assert lab.names == files.names and "DontCare" not in lab.names
        np.testing.assert_allclose(files.boxes[:, :6], lab.boxes[:, :6], atol=2e-3)  # label text has 2 decimals
        # OpenPCDet leaves yaw = -ry - pi/2 unwrapped (-3.19 in frame 000003); ours is in (-pi, pi]
        dyaw = np.angle(np.exp(1j * (files.boxes[:, 6] - lab.boxes[:, 6])))
        assert np.abs(dyaw).max(initial=0) < 1e-6 and np.all(np.abs(files.boxes[:, 6]) <= np.pi)
        np.testing.assert_allclose(files.bbox, lab.bbox, atol=1e-3)
        np.testing.assert_array_equal(files.occluded, lab.occluded)
        np.testing.assert_allclose(files.truncated, lab.truncated)
        assert files.score is None


@needs_mini
def test_projected_image_boxes_match_the_real_2d_labels():
    # KITTI's 2D boxes are (nearly) projections of the 3D ones: heights agree to < 1 px, so detections
    # without 2D boxes get difficulty-ready heights from kitti_image_boxes
    from simfuse.io import kitti_image_boxes, read_kitti_calibration

    for fid, lab in read_openpcdet_kitti_infos(MINI / "kitti_infos_train.pkl").items():
        p = kitti_image_boxes(lab.boxes, read_kitti_calibration(MINI / "training" / "calib" / f"{fid}.txt"))
        a = lab.bbox
        np.testing.assert_allclose(p[:, 3] - p[:, 1], a[:, 3] - a[:, 1], atol=1.0)
        iw = np.clip(np.minimum(p[:, 2], a[:, 2]) - np.maximum(p[:, 0], a[:, 0]), 0, None)
        ih = np.clip(np.minimum(p[:, 3], a[:, 3]) - np.maximum(p[:, 1], a[:, 1]), 0, None)
        union = np.prod(p[:, 2:] - p[:, :2], 1) + np.prod(a[:, 2:] - a[:, :2], 1) - iw * ih
        assert np.all(iw * ih / union > 0.75), fid


@needs_mini
@pytest.mark.parametrize("cls", ["Car", "Pedestrian", "Cyclist"])
def test_difficulty_levels_equal_openpcdets_own(infos, cls):
    # OpenPCDet's add_difficulty_to_annos wrote annos.difficulty (0 easy, 1 moderate, 2 hard, -1
    # none); KITTI's levels are nested, so a GT counts in level d when 0 <= difficulty <= d
    inp = kitti_ap_inputs(read_openpcdet_kitti_infos(MINI / "kitti_infos_train.pkl"))
    label = inp.class_labels[cls]
    no_preds = [(np.zeros((0, 7)), np.zeros(0), np.zeros(0, int), np.zeros(0)) for _ in inp.frame_ids]
    for level, d in enumerate(("easy", "moderate", "hard")):
        want = sum(int(((a["annos"]["name"] == cls) & (a["annos"]["difficulty"] >= 0)
                        & (a["annos"]["difficulty"] <= level)).sum()) for a in infos.values())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            r = average_precision(no_preds, inp.ground_truths, classes=[label], difficulty=d, neighbours=inp.neighbours)
        assert r.n_gt == {label: want}, (cls, d)


@needs_mini
def test_ap_of_the_real_labels_as_detections(tmp_path, infos):
    # the GT written back as an OpenPCDet result.pkl, every box found with distinct scores
    dets = []
    for fid, info in infos.items():
        a = info["annos"]
        m = a["gt_boxes_lidar"].shape[0]
        dets.append({"frame_id": fid, "name": a["name"][:m], "score": np.linspace(0.9, 0.5, m) if m else np.zeros(0),
                     "boxes_lidar": a["gt_boxes_lidar"], "bbox": a["bbox"][:m]})
    (tmp_path / "result.pkl").write_bytes(pickle.dumps(dets))
    inp = kitti_ap_inputs(read_openpcdet_kitti_infos(MINI / "kitti_infos_train.pkl"),
                          read_openpcdet_kitti_results(tmp_path / "result.pkl"))
    car = inp.class_labels["Car"]
    kw = dict(classes=[car], neighbours=inp.neighbours, difficulty="moderate")
    with pytest.warns(UserWarning, match="<= 40 counted GTs"):
        r = average_precision(inp.predictions, inp.ground_truths, **kw)
    n = r.n_gt[car]
    assert n >= 2
    assert all(v == pytest.approx(100 * (n - 1) / 40, abs=1e-9) for v in r.ap.values())  # the official cap
    exact = average_precision(inp.predictions, inp.ground_truths, protocol="exact", **kw)
    assert all(v == 100.0 for v in exact.ap.values())


# --------------------------------------------------------------------------------------------
# CLI on the real files


@needs_mini
def test_cli_memory_build_and_report_on_real_files(tmp_path, infos, capsys):
    out = tmp_path / "mem"
    assert main(["--quiet", "memory", "build", "--dbinfos", str(MINI / "kitti_dbinfos_train.pkl"),
                 "--classes", "Car", "Pedestrian", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["--quiet", "memory", "inspect", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["entries"] == 7 and info["per_class"] == {"1": 5, "2": 2}  # 5 cars, 2 pedestrians
    # ST3D pseudo labels = the real GT shifted by 0.3 m, scores 0.8; report against the real infos
    ps = {}
    for fid, inf in infos.items():
        b = inf["annos"]["gt_boxes_lidar"]
        gb = np.c_[b + [0.3, 0, 0, 0, 0, 0, 0], np.ones(len(b)), np.full(len(b), 0.8)].reshape(-1, 9)
        ps[fid] = {"gt_boxes": gb, "cls_scores": None, "iou_scores": gb[:, 8].copy(),
                   "memory_counter": np.zeros(len(b))}
    write_pseudo_labels(ps, tmp_path / "ps_label_e0.pkl")
    rc = main(["--quiet", "report", "--pseudo-labels", str(tmp_path / "ps_label_e0.pkl"), "--gt",
               str(MINI / "kitti_infos_train.pkl"), "--points", str(MINI / "training" / "velodyne"), "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["repair"]["n_gt"] == 10 and rep["repair"]["n_pseudo"] == 10
    assert rep["repair"]["all"]["n_with_gt"] == 10
    assert 0.7 < rep["repair"]["all"]["iou_bev_before"]["mean"] < 1.0  # the shift is seen against real GT


@needs_mini
def test_cli_report_refuses_dbinfos_as_gt(tmp_path, capsys):
    write_pseudo_labels({"000000": {"gt_boxes": np.zeros((0, 9)), "cls_scores": None, "iou_scores": np.zeros(0),
                                    "memory_counter": np.zeros(0)}}, tmp_path / "ps_label_e0.pkl")
    rc = main(["--quiet", "report", "--pseudo-labels", str(tmp_path / "ps_label_e0.pkl"), "--gt",
               str(MINI / "kitti_dbinfos_train.pkl"), "--points", str(MINI / "training" / "velodyne")])
    err = capsys.readouterr().err
    assert rc == 2 and "gt-database index" in err and "infos" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="gt-database index"):
        read_openpcdet_kitti_infos(MINI / "kitti_dbinfos_train.pkl")


# --------------------------------------------------------------------------------------------
# Waymo infos (OpenPCDet layout, written here: no real Waymo data offline)


def _waymo(tmp_path):
    seq = "segment-1_with_camera_labels"
    boxes = np.array([[10, 0, 0, 4.5, 2, 1.6, 0.1, 0.5, 0.0], [20, 5, 0, 0.8, 0.8, 1.8, 0, 0, 0]], float)
    infos = [{"point_cloud": {"num_features": 5, "lidar_sequence": seq, "sample_idx": 7},
              "frame_id": f"{seq}_007", "metadata": {}, "image": {}, "pose": np.eye(4),
              "annos": {"name": np.array(["Vehicle", "Pedestrian"]), "difficulty": np.zeros(2, int),
                        "gt_boxes_lidar": boxes, "num_points_in_gt": np.array([3, 1])}}]
    (tmp_path / "waymo_infos_val.pkl").write_bytes(pickle.dumps(infos))
    (tmp_path / "proc" / seq).mkdir(parents=True)
    pts = np.array([[10, 0, 0, 2.0, 0.1, -1], [10.5, 0.2, 0.1, 0.5, 0.1, -1], [9.8, 0, 0, 1, 0, 1],
                    [20, 5, 0, 1, 0, -1]], np.float32)  # the third is in a no-label zone
    np.save(tmp_path / "proc" / seq / "0007.npy", pts)
    return infos[0]["frame_id"], boxes


def test_report_reads_waymo_infos_and_scans(tmp_path, capsys):
    fid, boxes = _waymo(tmp_path)
    gt = read_ground_truth(tmp_path / "waymo_infos_val.pkl")
    assert list(gt) == [fid]
    np.testing.assert_array_equal(gt[fid], boxes[:, :7])  # velocity columns dropped
    assert read_ground_truth(tmp_path / "waymo_infos_val.pkl", ["Vehicle"])[fid].shape == (1, 7)
    pts = points_loader(tmp_path / "proc", 4)(fid)
    assert pts.shape == (3, 4) and np.allclose(pts[:, 3], np.tanh([2.0, 0.5, 1.0]))
    gb = np.c_[boxes[:, :7], [1, 2], [0.9, 0.6]]
    write_pseudo_labels({fid: {"gt_boxes": gb, "cls_scores": None, "iou_scores": gb[:, 8].copy(),
                               "memory_counter": np.zeros(2)}}, tmp_path / "ps_label_e0.pkl")
    rc = main(["--quiet", "report", "--pseudo-labels", str(tmp_path / "ps_label_e0.pkl"), "--gt",
               str(tmp_path / "waymo_infos_val.pkl"), "--points", str(tmp_path / "proc"), "--json"])
    assert rc == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["repair"]["n_gt"] == 2 and rep["repair"]["all"]["points_before"]["mean"] == 1.5
    with pytest.raises(ValueError, match="num-point-features"):
        points_loader(tmp_path / "proc", 6)(fid)


# --------------------------------------------------------------------------------------------
# KITTI eval readers on hand-made files


def test_kitti_label_reader_returns_image_fields(tmp_path):
    from simfuse.io import write_kitti_dataset
    from simfuse.synthetic import generate_scene

    base = write_kitti_dataset([generate_scene("vehicle", 3)], tmp_path)
    lab = read_kitti_objects(base / "label_2" / "000000.txt", base / "calib" / "000000.txt")
    m = lab.boxes.shape[0]
    assert lab.bbox.shape == (m, 4) and lab.truncated.shape == (m,) and lab.occluded.dtype == np.int64
    assert lab.score is None and np.all(lab.bbox[:, 3] >= lab.bbox[:, 1])
    # a detection file: 16 fields, the last one the score
    lines = (base / "label_2" / "000000.txt").read_text().splitlines()
    (tmp_path / "det.txt").write_text("\n".join(f"{ln} 0.{i + 1}" for i, ln in enumerate(lines[:2])) + "\n")
    det = read_kitti_objects(tmp_path / "det.txt", base / "calib" / "000000.txt")
    assert det.score.tolist() == [0.1, 0.2]
    (tmp_path / "bad.txt").write_text(lines[0].replace(lines[0].split()[3], "x", 1) + "\n")
    with pytest.raises(ValueError, match="non-numeric"):
        read_kitti_objects(tmp_path / "bad.txt", base / "calib" / "000000.txt")


def test_kitti_ap_inputs_labels_and_errors(tmp_path):
    from simfuse.io import KittiObjects

    box = np.array([[10.0, 0, -1, 4, 2, 1.5, 0]])
    gt = {"a": KittiObjects(np.r_[box, box + [10, 0, 0, 0, 0, 0, 0], box + [20, 0, 0, 0, 0, 0, 0]],
                           ["Van", "Tram", "Zeppelin"], np.zeros((3, 4)) + [0, 0, 9, 30], np.zeros(3),
                           np.zeros(3, int))}
    inp = kitti_ap_inputs(gt, classes=["Car", "Van"])
    assert inp.class_labels["Car"] == 1 and inp.class_labels["Van"] == 2
    assert inp.ground_truths[0][1].tolist() == [2, inp.class_labels["Tram"], len(inp.class_labels) + 1]
    assert inp.neighbours == {1: (2,)} and inp.predictions is None
    with pytest.raises(ValueError, match="distinct"):
        kitti_ap_inputs(gt, classes=["Car", "Car"])
    with pytest.raises(ValueError, match="no scores"):
        kitti_ap_inputs(gt, {"a": gt["a"]})
    with pytest.raises(ValueError, match="no ground truth"):
        kitti_ap_inputs(gt, {"b": gt["a"]._replace(score=np.ones(3))})
    d = kitti_ap_inputs(gt, {})  # frames without detections get empty ones
    assert d.predictions[0][0].shape == (0, 7)
    (tmp_path / "x.pkl").write_bytes(pickle.dumps({"not": "a list"}))
    with pytest.raises(ValueError, match="list"):
        read_openpcdet_kitti_results(tmp_path / "x.pkl")
    with pytest.raises(ValueError, match="list of per-frame info"):
        read_openpcdet_kitti_infos(tmp_path / "x.pkl")
    (tmp_path / "y.pkl").write_bytes(pickle.dumps([{"frame_id": "a", "annos": {}}]))
    with pytest.raises(ValueError, match="lidar_idx"):
        read_openpcdet_kitti_infos(tmp_path / "y.pkl")
    with pytest.raises(ValueError, match="not found"):
        read_openpcdet_kitti_infos(tmp_path / "missing.pkl")
