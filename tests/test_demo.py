"""``simfuse demo`` / :func:`simfuse.cli.demo.run_demo` at a tiny size: report keys, files, seeding."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from simfuse.cli import main
from simfuse.cli.demo import RepairEvaluation, format_reliability, format_summary, run_demo
from simfuse.synthetic import emulate_teacher, generate_scene

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo("vehicle", "drone", frames=2, source_frames=3, seed=1, out=out, progress=False)


def test_report_sections_and_files(demo):
    out, rep = demo
    for key in ("config", "memory", "pseudo_labels", "repair", "reliability", "cmlr", "recall", "timing_s", "files"):
        assert key in rep
    assert json.loads((out / "report.json").read_text()) == rep
    assert set(rep["files"]) == {"report", "objects", "reliability_before", "reliability_after", "cmlr_weights"}
    for name, path in rep["files"].items():
        if name != "report":
            w, h = _png_size(Path(path))
            assert w > 200 and h > 200
    r = rep["repair"]
    for group in ("all", "simulated", "kept"):
        for k in ("iou_bev_before", "iou_3d_after", "yaw_error_before", "yaw_error_after", "points_before",
                  "points_after", "consistency_before", "consistency_after"):
            assert set(r[group][k]) == {"mean", "median", "n"}
    assert r["n_simulated"] == r["simulated"]["n"] and r["n_pseudo"] == r["all"]["n"]
    assert r["match_rate"] == pytest.approx(r["n_simulated"] / r["n_pseudo"])
    for when in ("before", "after"):
        t = rep["reliability"][when]
        assert np.array(t["counts"]).shape == (5, 5) and t["iou_threshold"] == 0.5
        assert sum(map(sum, t["counts"])) + t["n_excluded"] == r["n_pseudo"]
        h = rep["cmlr"][f"weights_{when}"]
        assert sum(h["histogram"]) == r["n_pseudo"]
    assert len(rep["cmlr"]["histogram_edges"]) == len(rep["cmlr"]["weights_after"]["histogram"]) + 1
    assert rep["timing_s"]["total"] >= rep["timing_s"]["memory"] > 0


def test_documented_seeding(demo):
    """Target scene i = generate_scene(target, 100000*seed + i), teacher seeded [seed, i]."""
    _, rep = demo
    scenes = [generate_scene("drone", 100000 + i) for i in range(2)]
    teacher = [emulate_teacher(s, np.random.default_rng([1, i])) for i, s in enumerate(scenes)]
    assert rep["pseudo_labels"]["n"] == rep["repair"]["n_pseudo"] == sum(t.boxes.shape[0] for t in teacher)
    assert rep["pseudo_labels"]["n_gt"] == rep["repair"]["n_gt"] == sum(s.boxes.shape[0] for s in scenes)
    assert rep["pseudo_labels"]["false_positives"] == sum(int((t.gt_index < 0).sum()) for t in teacher)
    n_src = sum(int((generate_scene("vehicle", 150000 + j).num_points > 0).sum()) for j in range(3))
    assert rep["memory"]["entries"] + rep["memory"]["skipped"] == n_src


def test_summary_text_names_files(demo):
    _, rep = demo
    text = format_summary(rep)
    assert "match rate" in text and "score \\ pts" in text
    for p in rep["files"].values():
        assert p in text


def test_evaluation_counts_a_repair():
    """A pseudo box shifted off its GT, then replaced by the GT box itself: IoU goes to 1."""
    gt = np.array([[10.0, 0, 0, 4, 2, 1.5, 0], [20.0, 5, 0, 4, 2, 1.5, 0.5]])
    pseudo = gt + [[1.5, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0.2]]
    ev = RepairEvaluation()
    ev.add(gt, pseudo, [0.3, 0.8], np.vstack([gt[0], pseudo[1]]), [1.0, 0.8], [True, False],
           np.zeros((0, 4), np.float32), np.zeros((0, 4), np.float32))
    r = ev.result()
    assert r["repair"]["simulated"]["iou_3d_after"]["mean"] == pytest.approx(1.0)
    assert r["repair"]["simulated"]["iou_3d_before"]["mean"] < 0.7
    assert r["recall"]["before"] == 0.5 and r["recall"]["after"] == 1.0
    t = r["reliability"]["before"]
    assert t["counts"][1][0] == 1 and t["hits"][1][0] == 0      # 0.3-0.5 score, 0 points, IoU < 0.5
    assert t["counts"][3][0] == 1 and t["hits"][3][0] == 1      # 0.7-0.9 score, IoU >= 0.5
    assert r["cmlr"]["weights_after"]["fraction_at_1"] == 0.5
    assert "0.3-0.5" in format_reliability(t)


def test_bad_arguments():
    with pytest.raises(ValueError, match="source"):
        run_demo("car", "drone", frames=1, source_frames=1, progress=False)
    with pytest.raises(ValueError, match="frames"):
        run_demo(frames=0, progress=False)
    with pytest.raises(TypeError, match="seed"):
        run_demo(frames=1, source_frames=1, seed=1.5, progress=False)


@pytest.mark.slow
def test_cli_demo_prints_paths(tmp_path, capsys):
    rc = main(["--quiet", "demo", "--frames", "1", "--source-frames", "1", "--seed", "3", "--target", "quadruped",
               "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "vehicle -> quadruped" in out and str(tmp_path / "report.json") in out
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["config"]["target"] == "quadruped" and rep["config"]["seed"] == 3
