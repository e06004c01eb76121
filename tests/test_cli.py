"""The ``simfuse`` CLI end to end on files written from synthetic scenes:
memory build -> inspect -> repair -> report, ``--help`` of every command, one-line errors."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

from simfuse.cli import build_parser, main
from simfuse.repair.edit_store import EditStore
from simfuse.integrations.openpcdet import read_pseudo_labels


@pytest.fixture(scope="module")
def files(cli_files):
    return cli_files


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def memory_dir(cli_memory_dir):
    return cli_memory_dir


@pytest.fixture(scope="module")
def repaired(files, memory_dir):
    out = files["root"] / "repaired"
    rc = main(["repair", "--quiet", "--pseudo-labels", str(files["ps"]), "--points", str(files["velodyne"]),
               "--memory", str(memory_dir), "--out", str(out), "--gate", "paper", "--preset", "vehicle:drone"])
    assert rc == 0
    return out


def test_memory_build_and_inspect(files, memory_dir, capsys):
    rc, out, err = _run(["memory", "inspect", memory_dir, "--json", "--study-queries", "20"], capsys)
    assert rc == 0, err
    s = json.loads(out)
    assert s["entries"] == files["n_source_boxes"]
    assert s["per_class"] == {"1": files["n_source_boxes"]}
    rc, out, _ = _run(["--quiet", "memory", "inspect", memory_dir, "--study-queries", "20"], capsys)
    assert rc == 0 and f"{files['n_source_boxes']} entries" in out


def test_repair_writes_records_and_store(files, repaired, capsys):
    new = read_pseudo_labels(repaired / "repaired_ps_label_e0.pkl")
    store = EditStore.load(repaired / "simfuse_e0.npz", refresh_id="e0")
    assert set(new) == set(files["ps_dict"]) == set(store)
    n_edit = 0
    for fid, rec in files["ps_dict"].items():
        old, gb = rec["gt_boxes"], new[fid]["gt_boxes"]
        e = store[fid]
        n_edit += e.n_objects
        assert np.all(old[e.rows, 7] > 0), "ignored (negative) rows are never repaired"
        np.testing.assert_allclose(gb[e.rows, :7], e.boxes, atol=1e-5)
        assert np.all(gb[e.rows, 8] == 1.0)
        untouched = np.setdiff1d(np.arange(old.shape[0]), e.rows)
        np.testing.assert_array_equal(gb[untouched], old[untouched])
    assert n_edit > 0


def test_report_before_and_after(files, repaired, capsys):
    ps = files["ps_dict"]
    n_pos = sum(int((r["gt_boxes"][:, 7] > 0).sum()) for r in ps.values())
    rc, out, err = _run(["--quiet", "report", "--pseudo-labels", files["ps"], "--gt", files["kitti"],
                         "--edits", repaired / "simfuse_e0.npz", "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(out)
    store = EditStore.load(repaired / "simfuse_e0.npz")
    assert rep["repair"]["n_pseudo"] == n_pos
    assert rep["repair"]["n_simulated"] == sum(e.n_objects for e in store.values())
    assert rep["repair"]["n_gt"] == sum(len(open(p).read().splitlines())
                                        for p in (files["kitti"] / "training" / "label_2").glob("*.txt"))
    for when in ("before", "after"):
        t = rep["reliability"][when]
        assert sum(map(sum, t["counts"])) + t["n_excluded"] == n_pos
    w = rep["cmlr"]["weights_after"]
    assert sum(w["histogram"]) == n_pos and w["fraction_at_1"] >= rep["repair"]["match_rate"]
    # text form: the Fig. 5 table is printed
    rc, out, _ = _run(["--quiet", "report", "--pseudo-labels", files["ps"], "--gt", files["kitti"],
                       "--edits", repaired / "simfuse_e0.npz"], capsys)
    assert rc == 0 and "score \\ pts" in out and ">=128" in out and "before" in out


def test_report_gt_pickle_equals_kitti_labels(files, tmp_path, capsys):
    """The same GT through a pkl dict and through KITTI label files gives the same table."""
    args = ["--quiet", "report", "--pseudo-labels", files["ps"], "--json"]
    rc1, out1, err1 = _run(args + ["--gt", files["kitti"]], capsys)
    png = tmp_path / "rel.png"
    rc2, out2, err2 = _run(args + ["--gt", files["gt_pkl"], "--points", files["velodyne"], "--plot", png], capsys)
    assert rc1 == 0 and rc2 == 0, err1 + err2
    a, b = json.loads(out1), json.loads(out2)
    assert a["reliability"]["before"]["counts"] == b["reliability"]["before"]["counts"]
    assert a["reliability"]["before"]["hits"] == b["reliability"]["before"]["hits"]
    assert "after" not in a["reliability"] and a["edits"] is None
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv", [[], ["memory"], ["memory", "build"], ["memory", "inspect"], ["memory", "calibrate"],
                                  ["memory", "set-classes"], ["repair"],
                                  ["report"], ["demo"]])
def test_help_has_example(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "example" in out.lower() and "simfuse" in out


def _one_line_error(rc, err):
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("simfuse: error: "), err


def test_errors_are_one_line_exit_2(files, memory_dir, tmp_path, capsys):
    bad_pkl = tmp_path / "ps_label_e3.pkl"
    bad_pkl.write_bytes(b"not a pickle")
    cases = [
        ["demo", "--frames", "0"],
        ["demo", "--no-such-option"],
        ["memory", "inspect", tmp_path / "missing"],
        ["memory", "build", "--dbinfos", tmp_path / "missing.pkl", "--out", tmp_path / "m"],
        ["repair", "--pseudo-labels", bad_pkl, "--points", files["velodyne"], "--memory", memory_dir,
         "--out", tmp_path],
        ["repair", "--pseudo-labels", files["ps"], "--points", tmp_path, "--memory", memory_dir, "--out", tmp_path],
        ["repair", "--pseudo-labels", files["ps"], "--points", files["velodyne"], "--memory", memory_dir,
         "--out", tmp_path, "--gate", "paper", "--preset", "vehicle-drone"],
        ["repair", "--pseudo-labels", files["ps"], "--points", files["velodyne"], "--memory", memory_dir,
         "--out", tmp_path, "--preset", "vehicle:drone"],  # a preset needs --gate paper
        ["repair", "--pseudo-labels", files["ps"], "--points", files["velodyne"], "--memory", memory_dir,
         "--out", tmp_path, "--gate", "strict"],
        ["report", "--pseudo-labels", files["ps"], "--gt", files["gt_pkl"]],  # no --points
        ["report", "--pseudo-labels", files["ps"], "--gt", tmp_path],  # not a KITTI dataset
        ["report", "--pseudo-labels", files["ps"], "--gt", files["kitti"], "--edits", bad_pkl],
        ["report", "--pseudo-labels", files["ps"], "--gt", files["kitti"], "--plot", tmp_path / "table.jpg"],
        ["demo", "--frames", "1", "--source-frames", "1", "--out", bad_pkl],  # --out is a file
    ]
    for argv in cases:
        try:
            rc = main(["--quiet"] + [str(a) for a in argv])
        except SystemExit as exc:  # argparse usage errors
            rc = exc.code
        _one_line_error(rc, capsys.readouterr().err)


def test_repair_epoch_from_name_required(files, memory_dir, tmp_path, capsys):
    other = tmp_path / "labels.pkl"
    other.write_bytes(files["ps"].read_bytes())
    rc, _, err = _run(["--quiet", "repair", "--pseudo-labels", other, "--points", files["velodyne"],
                       "--memory", memory_dir, "--out", tmp_path], capsys)
    _one_line_error(rc, err)
    assert "--epoch" in err


def test_quiet_position_and_parser():
    p = build_parser()
    assert p.parse_args(["--quiet", "demo"]).quiet is True
    assert p.parse_args(["demo", "--quiet"]).quiet is True
    assert p.parse_args(["demo"]).quiet is False


def test_python_dash_m(tmp_path):
    r = subprocess.run([sys.executable, "-m", "simfuse", "demo", "--frames", "-1"], capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().startswith("simfuse: error:")
    r = subprocess.run([sys.executable, "-m", "simfuse", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "simfuse demo" in r.stdout


def test_report_gt_nuscenes_infos_keyed_by_lidar_stem(tmp_path):
    import pickle

    from simfuse.cli._io import read_ground_truth

    infos = [{"token": "abc", "lidar_path": "samples/LIDAR_TOP/n015-2018__LIDAR_TOP__15.pcd.bin",
              "gt_boxes": np.array([[10, 0, 0, 4, 2, 1.5, 0, 0, 0]], float), "gt_names": np.array(["car"])}]
    p = tmp_path / "nuscenes_infos_train.pkl"
    with open(p, "wb") as f:
        pickle.dump(infos, f)
    gt = read_ground_truth(p)
    # ST3D's nuScenes frame ids are Path(lidar_path).stem (integration notes §1.3)
    assert list(gt) == ["n015-2018__LIDAR_TOP__15.pcd"]


def test_report_gt_pi3det_infos_keyed_by_frame_id(tmp_path):
    import pickle

    from simfuse.cli._io import read_ground_truth

    infos = [{"frame_id": "drone_seq3_000120", "platform": "drone",
              "annos": {"gt_names": np.array(["Car"]), "gt_boxes_lidar": np.array([[10, 0, 0, 4, 2, 1.5, 0]], float)}}]
    p = tmp_path / "pi3det_infos_val.pkl"
    with open(p, "wb") as f:
        pickle.dump(infos, f)
    gt = read_ground_truth(p)
    assert list(gt) == ["drone_seq3_000120"]
    assert np.asarray(gt["drone_seq3_000120"]).shape[0] == 1


def test_repair_default_gate_is_verified(files, memory_dir, tmp_path):
    from simfuse.repair import RepairConfig

    out = tmp_path / "verified"
    with pytest.warns(UserWarning, match="no gate calibration"):   # `memory build` does not calibrate
        rc = main(["repair", "--quiet", "--pseudo-labels", str(files["ps"]), "--points", str(files["velodyne"]),
                   "--memory", str(memory_dir), "--out", str(out)])
    assert rc == 0
    assert EditStore.load(out / "simfuse_e0.npz").meta["repair_config"] == RepairConfig().fingerprint()


def test_repair_processes_same_output(files, memory_dir, repaired, tmp_path, monkeypatch, capsys):
    """``--processes 2`` forks two repair workers (seen by the spy) and writes the same records and
    store as the serial run of the ``repaired`` fixture, bit for bit."""
    from .helpers import spy_process_pools

    pools = spy_process_pools(monkeypatch)
    out = tmp_path / "p2"
    rc, _, err = _run(["repair", "--quiet", "--pseudo-labels", files["ps"], "--points", files["velodyne"],
                       "--memory", memory_dir, "--out", out, "--gate", "paper", "--preset", "vehicle:drone",
                       "--processes", "2"], capsys)
    assert rc == 0, err
    assert pools == [2]
    want, got = EditStore.load(repaired / "simfuse_e0.npz"), EditStore.load(out / "simfuse_e0.npz")
    assert list(got) == list(want) and got.meta == want.meta and sum(e.n_objects for e in want.values()) > 0
    for fid in want:
        for x, y in zip(got[fid], want[fid]):
            np.testing.assert_array_equal(x, y)
    a, b = read_pseudo_labels(repaired / "repaired_ps_label_e0.pkl"), read_pseudo_labels(out / "repaired_ps_label_e0.pkl")
    for fid in a:
        np.testing.assert_array_equal(a[fid]["gt_boxes"], b[fid]["gt_boxes"])
    rc, _, err = _run(["--quiet", "repair", "--pseudo-labels", files["ps"], "--points", files["velodyne"],
                       "--memory", memory_dir, "--out", tmp_path / "bad", "--processes", "-1"], capsys)
    _one_line_error(rc, err)
    assert "--processes: expected an int >= 0, got -1" in err and not (tmp_path / "bad").exists()
