"""``simfuse memory calibrate`` end to end on files in the real formats (synthetic vehicle scenes
written as velodyne bins, an OpenPCDet KITTI infos pkl and gt database): the saved calibration is
the Python one, the default repair then runs without the uncalibrated fallback, bad input gives
one-line errors; and the real six-frame OpenPCDet KITTI sample, whose 5 cars are too few to
calibrate on (refused with what data would fix it, D-23.12)."""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from simfuse import ObjectMemory, RepairConfig
from simfuse.cli import main
from simfuse.gate import calibrate
from simfuse.cli._calibrate import source_frames
from simfuse.cli._sources import read_source_infos
from simfuse.io import write_kitti_dataset, write_openpcdet_gt_database
from simfuse.repair import Frame, repair_frames
from simfuse.synthetic import generate_scenes

SHARED = Path(os.environ.get("SIMFUSE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
MINI = SHARED / "data" / "openpcdet_kitti_mini"
N_FRAMES, MIN_POS = 6, 5
NAMES = {1: "Car", 2: "Truck"}


def write_infos(scenes, path):
    """The fields of an OpenPCDet KITTI info that read_openpcdet_kitti_infos reads; frame ids
    ``{i:06d}`` as write_kitti_dataset and write_openpcdet_gt_database name them."""
    infos = []
    for i, sc in enumerate(scenes):
        m = sc.boxes.shape[0]
        annos = {"name": np.array([NAMES[int(c)] for c in sc.labels]), "truncated": np.zeros(m),
                 "occluded": np.zeros(m), "bbox": np.zeros((m, 4)), "gt_boxes_lidar": np.asarray(sc.boxes)}
        infos.append({"point_cloud": {"num_features": 4, "lidar_idx": f"{i:06d}"}, "annos": annos})
    with open(path, "wb") as f:
        pickle.dump(infos, f)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("calcli")
    scenes = generate_scenes("vehicle", range(200, 200 + N_FRAMES), progress=False)
    dbinfos = write_openpcdet_gt_database(scenes, root / "src")
    write_kitti_dataset(scenes, root / "kitti", images=False)
    infos = write_infos(scenes, root / "kitti_infos_train.pkl")
    mem = root / "mem"
    assert main(["--quiet", "memory", "build", "--dbinfos", str(dbinfos), "--classes", "Car", "--out", str(mem)]) == 0
    return {"root": root, "scenes": scenes, "infos": infos, "velodyne": root / "kitti" / "training" / "velodyne",
            "memory": mem}


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _calibrate_argv(files, memory, *extra):
    return ["--quiet", "memory", "calibrate", memory, "--infos", files["infos"], "--points", files["velodyne"],
            "--classes", "Car", "--min-positives", MIN_POS, *extra]


@pytest.fixture(scope="module")
def calibrated(files, tmp_path_factory):
    """The CLI run in place on a copy of the built memory."""
    mem = tmp_path_factory.mktemp("inplace") / "mem"
    shutil.copytree(files["memory"], mem)
    assert ObjectMemory.load(mem).calibration is None
    rc = main([str(a) for a in _calibrate_argv(files, mem, "--seed", 3)])
    assert rc == 0
    return mem


def _python_frames(files):
    """The same frames built without the CLI's reader: scans from the scenes, Car boxes only."""
    for i, sc in enumerate(files["scenes"]):
        keep = np.asarray(sc.labels) == 1
        yield Frame(f"{i:06d}", np.asarray(sc.points, np.float32), np.asarray(sc.boxes)[keep],
                    np.ones(int(keep.sum()), np.int64), np.ones(int(keep.sum())), (0.0, 0.0, 0.0))


def test_calibrate_in_place_equals_python(files, calibrated):
    cal = ObjectMemory.load(calibrated).calibration
    assert cal is not None and cal.n_frames == N_FRAMES and cal.seed == 3
    ref = calibrate(ObjectMemory.load(files["memory"]), _python_frames(files), seed=3, min_positives=MIN_POS,
                                                       progress=False).calibration
    assert cal.thresholds == ref.thresholds
    assert cal.counts == ref.counts and cal.logistic == ref.logistic
    assert cal.to_dict() == ref.to_dict()
    # the memory itself is unchanged: same entries, same descriptors
    a, b = ObjectMemory.load(calibrated), ObjectMemory.load(files["memory"])
    assert len(a) == len(b) and np.array_equal(np.asarray(a.descriptors), np.asarray(b.descriptors))


def test_cli_frames_are_the_scenes(files):
    """The bins + infos reader gives back the scenes' scans and Car boxes bit for bit."""
    fmt, infos = read_source_infos(files["infos"], files["velodyne"])
    assert fmt == "openpcdet-kitti"
    got = list(source_frames(infos, fmt, {"Car": 1}, 4))
    want = list(_python_frames(files))
    assert [f.frame_id for f in got] == [f.frame_id for f in want]
    for g, w in zip(got, want):
        assert np.array_equal(g.points, w.points) and np.array_equal(g.boxes, w.boxes)
    two = source_frames(infos, fmt, {"Car": 1}, 4, max_frames=2)
    assert len(two) == 2 and len(list(two)) == 2 and len(got) == N_FRAMES


def test_default_repair_on_calibrated_memory_does_not_warn(files, calibrated):
    memory = ObjectMemory.load(calibrated)
    sc = files["scenes"][0]
    frame = Frame("t0", sc.points, np.asarray(sc.boxes)[:3], np.ones(3, np.int64), np.full(3, 0.6))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        repair_frames([frame], memory, config=RepairConfig(), progress=False)
    msgs = [str(w.message) for w in caught]
    assert not [m for m in msgs if "calibration" in m or "BUILTIN" in m or "uncalibrated" in m], msgs
    # and the uncalibrated memory does warn (the check above can fail)
    with pytest.warns(UserWarning, match="no gate calibration"):
        repair_frames([frame], ObjectMemory.load(files["memory"]), config=RepairConfig(), progress=False)


def test_out_leaves_the_input_and_summary(files, tmp_path, capsys):
    out = tmp_path / "cal"
    rc, stdout, err = _run(_calibrate_argv(files, files["memory"], "--out", out, "--max-frames", 4), capsys)
    assert rc == 0, err
    assert ObjectMemory.load(files["memory"]).calibration is None
    cal = ObjectMemory.load(out).calibration
    assert cal.n_frames == 4
    lines = stdout.splitlines()
    assert len(lines) == 1 + len(cal.counts) and "on 4 source frames" in lines[0] and str(out) in lines[0]
    assert "classes ['Car']" in lines[0]
    for line, (p, n), t in zip(lines[1:], cal.counts, cal.thresholds):  # per bin: counts and thresholds
        assert f"{p} positives / {n} negatives, thresholds coverage >= {t[0]:g}, free space <= {t[1]:g}, " \
               f"cosine >= {t[2]:g}" in line
    assert lines[-1].startswith("  100-inf pts: ")


def _one_line_error(rc, err):
    assert rc == 2
    assert err.startswith("simfuse: error: ") and err.count("\n") == 1, err
    return err


def test_bad_input_one_line_errors(files, tmp_path, capsys):
    # a missing scan names the frame and the path, before any work, and leaves the memory alone
    velo = tmp_path / "velodyne"
    shutil.copytree(files["velodyne"], velo)
    (velo / "000002.bin").unlink()
    mem = tmp_path / "mem"
    shutil.copytree(files["memory"], mem)
    before = sorted(p.name for p in mem.iterdir())
    argv = _calibrate_argv(files, mem)
    argv[argv.index(files["velodyne"])] = velo
    err = _one_line_error(*_run(argv, capsys)[::2])
    assert "'000002'" in err and str(velo / "000002.bin") in err
    assert sorted(p.name for p in mem.iterdir()) == before and ObjectMemory.load(mem).calibration is None
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".mem")]  # no staging left
    # too few positives: the calibration's message and what to change
    err = _one_line_error(*_run(_calibrate_argv(files, mem, "--min-positives", 10_000, "--max-frames", 1),
                                capsys)[::2])
    assert "no support bin got 10000 positive queries" in err and "more labelled source frames" in err
    assert "--max-frames 1" in err
    assert ObjectMemory.load(mem).calibration is None
    # a class the infos do not have, a missing memory, a dbinfos pkl as --infos, a bad count
    err = _one_line_error(*_run(_calibrate_argv(files, mem, "--classes", "Tram"), capsys)[::2])
    assert "--classes" in err and "Tram" in err and "Car" in err
    # a Car memory calibrated as Pedestrian: refused (issue 23 item 2)
    err = _one_line_error(*_run(_calibrate_argv(files, mem, "--classes", "Pedestrian"), capsys)[::2])
    assert "--classes: ['Pedestrian'] do not match the classes of" in err and "['Car']" in err
    # too few positives to fit anything
    err = _one_line_error(*_run(_calibrate_argv(files, mem, "--min-positives", 2), capsys)[::2])
    assert "--min-positives: expected more than 1 / negative_weight = 2" in err
    err = _one_line_error(*_run(_calibrate_argv(files, tmp_path / "nope"), capsys)[::2])
    assert "no such directory" in err
    argv = _calibrate_argv(files, mem)
    argv[argv.index(files["infos"])] = files["root"] / "src" / "kitti_dbinfos_train.pkl"
    err = _one_line_error(*_run(argv, capsys)[::2])
    assert "gt-database index" in err
    err = _one_line_error(*_run(_calibrate_argv(files, mem, "--per-frame", 0), capsys)[::2])
    assert "--per-frame" in err
    # --classes defaults to the manifest's names; a memory without names needs it
    legacy = tmp_path / "legacy"
    shutil.copytree(files["memory"], legacy)
    mf = legacy / "manifest.json"
    m = json.loads(mf.read_text())
    del m["class_names"]
    mf.write_text(json.dumps(m))
    assert ObjectMemory.load(legacy).class_names is None
    err = _one_line_error(*_run(["memory", "calibrate", legacy, "--infos", files["infos"], "--points",
                                 files["velodyne"]], capsys)[::2])
    assert "--classes: required" in err and "set-classes" in err
    assert ObjectMemory.load(mem).calibration is None


needs_mini = pytest.mark.skipif(
    not (MINI / "kitti_infos_train.pkl").is_file(),
    reason=f"OpenPCDet's KITTI sample not found at {MINI} (a plain clone has no ../shared; set SIMFUSE_SHARED)")


@needs_mini
def test_real_kitti_mini(tmp_path, capsys):
    """Six real KITTI frames, 5 cars, 1-2 positives per support bin: refused at every
    --min-positives (issue 23 item 3: `--min-positives 1` used to "succeed" with thresholds
    (-1, 1, -1) in all four bins), each time saying what data would fix it; the memory is untouched."""
    mem = tmp_path / "mem"
    assert main(["--quiet", "memory", "build", "--dbinfos", str(MINI / "kitti_dbinfos_train.pkl"),
                 "--classes", "Car", "--out", str(mem)]) == 0
    manifest = (mem / "manifest.json").read_bytes()
    argv = ["--quiet", "memory", "calibrate", mem, "--infos", MINI / "kitti_infos_train.pkl",
            "--points", MINI / "training" / "velodyne"]  # --classes: the manifest's ['Car']
    err = _one_line_error(*_run(argv, capsys)[::2])
    assert "no support bin got 20 positive queries on 6 source frames" in err
    assert re.search(r"30-99 pts: \d+ more positives, about \d+ more labelled source frames", err)
    err = _one_line_error(*_run(argv + ["--min-positives", 1], capsys)[::2])
    assert "--min-positives: expected more than 1 / negative_weight = 2" in err
    err = _one_line_error(*_run(argv + ["--min-positives", 3], capsys)[::2])
    assert "no support bin got 3 positive queries" in err and "more labelled source frames" in err
    assert (mem / "manifest.json").read_bytes() == manifest and ObjectMemory.load(mem).calibration is None


def _files_state(d):
    """name -> (inode, mtime_ns, size) of every file but the manifest."""
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns, p.stat().st_size)
            for p in sorted(Path(d).iterdir()) if p.name != "manifest.json"}


def test_in_place_rewrites_only_the_manifest(files, tmp_path, capsys):
    """Issue 23 item 7: in place, the store's files keep their inodes and mtimes (no copy); the
    result loads (every sha256 checked) and equals the memory calibrated into --out."""
    mem = tmp_path / "mem"
    shutil.copytree(files["memory"], mem)
    before = _files_state(mem)
    rc, out, err = _run(_calibrate_argv(files, mem, "--seed", 3), capsys)
    assert rc == 0, err
    assert "in place: only manifest.json rewritten" in out
    assert _files_state(mem) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging or temp left
    rc, _, err = _run(_calibrate_argv(files, files["memory"], "--seed", 3, "--out", tmp_path / "copy"), capsys)
    assert rc == 0, err
    a, b = ObjectMemory.load(mem, verify=True), ObjectMemory.load(tmp_path / "copy", verify=True)
    assert a.calibration == b.calibration and a.class_names == b.class_names == ("Car",)
    assert a.config == b.config and len(a) == len(b)
    for name in ("descriptors", "boxes", "labels", "frame_ids"):
        assert np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    ma = json.loads((mem / "manifest.json").read_text())
    mb = json.loads((tmp_path / "copy" / "manifest.json").read_text())
    assert ma["files"] == mb["files"] and ma["calibration"] == mb["calibration"]
    # calibrating again in place replaces the calibration, still without touching the store
    rc, _, err = _run(_calibrate_argv(files, mem, "--max-frames", 4), capsys)  # as test_out_leaves_the_input
    assert rc == 0, err
    assert _files_state(mem) == before and ObjectMemory.load(mem).calibration.n_frames == 4
