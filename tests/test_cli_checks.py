"""Issue 23 (D-23.20, D-23.21): ``simfuse repair`` / ``report`` inputs that used to change the results
silently now stop with one line or warn on stderr; the right inputs get no warning."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from simfuse.cli import main
from simfuse.integrations.openpcdet import write_pseudo_labels


@pytest.fixture(scope="module")
def files(cli_files):
    return cli_files


@pytest.fixture(scope="module")
def memory_dir(cli_memory_dir):
    return cli_memory_dir


SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
KITTI_MINI = SHARED / "data" / "openpcdet_kitti_mini"


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _shifted_scans(src: Path, dst: Path, dz: float) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.glob("*.bin"):
        pts = np.fromfile(f, np.float32).reshape(-1, 4)
        pts[:, 2] += dz
        pts.tofile(dst / f.name)
    return dst


def test_repair_right_inputs_no_warning_and_summary(files, memory_dir, tmp_path, capsys):
    rc, out, err = _run(["repair", "--quiet", "--pseudo-labels", files["ps"], "--points", files["velodyne"],
                         "--memory", memory_dir, "--out", tmp_path, "--gate", "paper", "--preset", "vehicle:drone"],
                        capsys)
    assert rc == 0, err
    assert "warning" not in err
    assert "classes ['Car'], gate paper" in out


def test_repair_epoch_disagreeing_with_the_file_name(files, memory_dir, tmp_path, capsys):
    """Before: --epoch 2 on ps_label_e0.pkl wrote simfuse_e2.npz, which ST3D's resume pairs with
    ps_label_e2.pkl."""
    rc, _, err = _run(["repair", "--quiet", "--pseudo-labels", files["ps"], "--points", files["velodyne"],
                       "--memory", memory_dir, "--out", tmp_path, "--epoch", 2], capsys)
    assert rc == 2 and "--epoch 2: the file name ps_label_e0.pkl says epoch 0" in err
    assert not list(tmp_path.iterdir())


def test_report_scans_in_another_frame_warn(files, tmp_path, capsys):
    """Before: scans 1.6 m below the boxes' frame (ST3D's SHIFT_COOR not applied) were measured
    silently (the repair-side check of the same case is branch i23-st3d's, D-23.2)."""
    low = _shifted_scans(files["velodyne"], tmp_path / "low", -1.6)
    rc, out, err = _run(["--quiet", "report", "--pseudo-labels", files["ps"], "--gt", files["gt_pkl"], "--points", low,
                         "--json"], capsys)
    assert rc == 0
    assert "simfuse: warning:" in err and "pseudo boxes (label > 0) in the first 3 frames hold fewer than 5 points" in err
    assert "SHIFT_COOR" in err
    rc, out, err = _run(["--quiet", "report", "--pseudo-labels", files["ps"], "--gt", files["gt_pkl"], "--points",
                         files["velodyne"], "--json"], capsys)
    assert rc == 0 and "warning" not in err


def test_repair_classes_must_cover_the_labels(files, memory_dir, tmp_path, capsys):
    ps = {k: dict(v) for k, v in files["ps_dict"].items()}
    fid = next(iter(ps))
    gb = ps[fid]["gt_boxes"].copy()
    gb[0, 7] = 2
    ps[fid]["gt_boxes"] = gb
    write_pseudo_labels(ps, tmp_path / "ps_label_e0.pkl")
    rc, _, err = _run(["repair", "--quiet", "--pseudo-labels", tmp_path / "ps_label_e0.pkl", "--points",
                       files["velodyne"], "--memory", memory_dir, "--out", tmp_path / "o", "--classes", "Car"], capsys)
    assert rc == 2 and "--classes: 1 names ['Car'], the pseudo labels use class 2" in err


def test_repair_classes_must_match_the_memory(files, memory_dir, tmp_path, capsys):
    """Before: nothing named the classes; a memory of another class repaired the boxes."""
    rc, _, err = _run(["repair", "--quiet", "--pseudo-labels", files["ps"], "--points", files["velodyne"],
                       "--memory", memory_dir, "--out", tmp_path, "--classes", "Pedestrian"], capsys)
    assert rc == 2 and "--classes: the Object Memory's classes ['Car'] do not match" in err
    assert not list(tmp_path.iterdir())


def test_report_single_class_pseudo_labels_against_multi_class_gt(files, tmp_path, capsys):
    """Before: Pedestrian GT boxes counted as missed cars (recall halved), no word about it."""
    infos = []
    for fid, rec in files["ps_dict"].items():
        boxes = np.asarray(pickle.load(open(files["gt_pkl"], "rb"))[fid], np.float64)[:, :7]
        ped = boxes[:1].copy()
        ped[:, 0] += 40.0
        ped[:, 3:6] = [0.8, 0.8, 1.8]
        infos.append({"point_cloud": {"lidar_idx": fid},
                      "annos": {"gt_boxes_lidar": np.r_[boxes, ped], "name": ["Car"] * len(boxes) + ["Pedestrian"]}})
    with open(tmp_path / "infos.pkl", "wb") as f:
        pickle.dump(infos, f)
    argv = ["--quiet", "report", "--pseudo-labels", files["ps"], "--gt", tmp_path / "infos.pkl", "--points",
            files["velodyne"], "--json"]
    rc, _, err = _run(argv, capsys)
    assert rc == 0 and "the GT has classes ['Car', 'Pedestrian'] and --gt-classes is not given" in err
    rc, _, err = _run(argv + ["--gt-classes", "Car"], capsys)
    assert rc == 0 and "warning" not in err


def test_report_empty_pseudo_labels_is_an_error(files, tmp_path, capsys):
    write_pseudo_labels({}, tmp_path / "ps_label_e0.pkl")
    rc, _, err = _run(["report", "--pseudo-labels", tmp_path / "ps_label_e0.pkl", "--gt", files["kitti"]], capsys)
    assert rc == 2 and "holds no frames" in err


@pytest.mark.skipif(not KITTI_MINI.is_dir(), reason=f"real KITTI sample not found at {KITTI_MINI} (SIMFUSE_SHARED)")
def test_report_on_real_kitti_detects_shifted_boxes(tmp_path, capsys):
    """The issue's case on real KITTI frames: boxes in ST3D's SHIFT_COOR frame (z + 1.6) against the
    raw velodyne scans. The labelled boxes as 'pseudo labels' get no warning; raised by 1.6 m
    they do (8 of 10 boxes then hold fewer than 5 points, D-23.21)."""
    infos = pickle.load(open(KITTI_MINI / "kitti_infos_train.pkl", "rb"))
    for dz, warned in ((0.0, False), (1.6, True)):
        ps = {}
        for info in infos:
            b = np.asarray(info["annos"]["gt_boxes_lidar"], np.float64).reshape(-1, 7).copy()
            b[:, 2] += dz
            ps[info["point_cloud"]["lidar_idx"]] = {"gt_boxes": np.c_[b, np.ones(len(b)), np.full(len(b), 0.9)],
                                                    "cls_scores": None, "iou_scores": None,
                                                    "memory_counter": np.zeros(len(b))}
        path = tmp_path / f"dz{dz}" / "ps_label_e0.pkl"
        path.parent.mkdir()
        write_pseudo_labels(ps, path)
        rc, _, err = _run(["--quiet", "report", "--pseudo-labels", path, "--gt", KITTI_MINI, "--json"], capsys)
        assert rc == 0, err
        assert ("8 of 10 pseudo boxes" in err) is warned, err
