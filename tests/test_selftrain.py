"""The self-training ablation benchmark (benchmarks/selftrain, issue 7): its pieces, the refresh of
every arm, and one end-to-end run of the loop at the test size. Asserts that the loop runs and the
metrics are well formed — not that any arm wins."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import simfuse  # noqa: E402
from simfuse.synthetic import generate_scenes  # noqa: E402

from benchmarks.selftrain import ablation  # noqa: E402
from benchmarks.selftrain.config import DetectorConfig, RunConfig, small_config, tiny_config  # noqa: E402
from benchmarks.selftrain.data import (augment, heatmap_targets, load_points, pillar_features,  # noqa: E402
                                       pillar_features_naive)
from benchmarks.selftrain.model import BEVDetector, Detections, decode_residual, encode_residual, nms_bev  # noqa: E402
from benchmarks.selftrain.train import train_epochs  # noqa: E402


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes("vehicle", [11, 12, 13], progress=False)


def test_pillar_features_match_naive(scenes):
    cfg = DetectorConfig()
    rng = np.random.default_rng(0)
    hand = np.array([[0.1, 0.1, -1.0, 0.5], [0.2, 0.3, 0.5, 0.1], [-28.8, -28.8, 0.0, 1.0], [28.8, 0, 0, 1],
                     [1, 1, 5.0, 1]], np.float32)  # same pillar twice, the grid corner, outside x, outside z
    for pts in (hand, scenes[0].points, rng.uniform(-35, 35, (500, 4)).astype(np.float32)):
        np.testing.assert_allclose(pillar_features(pts, cfg), pillar_features_naive(pts, cfg), atol=1e-5)
    f = pillar_features(hand, cfg)
    iy = ix = int(np.floor(28.8 / 0.4))
    assert f[5, iy, ix] == 1 and np.isclose(np.expm1(f[0, iy, ix]), 2) and np.isclose(f[6, iy, ix], 1.5)
    assert f[5].sum() == 2  # two occupied pillars: the pair and the corner


def test_residual_round_trip_and_heatmap():
    rng = np.random.default_rng(1)
    rois = np.c_[rng.uniform(-20, 20, (50, 3)), rng.uniform(1, 5, (50, 3)), rng.uniform(-np.pi, np.pi, 50)]
    gt = rois + np.c_[rng.normal(0, 0.5, (50, 3)), np.zeros((50, 3)), rng.normal(0, 0.3, 50)]
    gt[:, 3:6] = rois[:, 3:6] * np.exp(rng.normal(0, 0.2, (50, 3)))
    back = decode_residual(rois, encode_residual(rois, gt))
    np.testing.assert_allclose(back[:, :6], gt[:, :6], atol=1e-9)
    np.testing.assert_allclose(np.cos(2 * (back[:, 6] - gt[:, 6])), 1.0, atol=1e-9)
    cfg = DetectorConfig()
    t = heatmap_targets(np.array([[0.3, -5.1, -1, 4.4, 1.8, 1.5, 0.2], [99, 0, 0, 4, 2, 1.5, 0]]), cfg)
    assert t.valid.tolist() == [True, False]
    assert t.heat.max() == 1.0 and t.heat.reshape(-1)[t.index[0]] == 1.0 and (t.heat == 1).sum() == 1
    assert np.isclose(t.reg[0, 6] ** 2 + t.reg[0, 7] ** 2, 1) and 0 <= t.reg[0, 0] < 1


def test_augment_keeps_points_in_their_boxes(scenes):
    s = scenes[0]
    p, b = augment(s.points, s.boxes, np.random.default_rng(3), 0.785)
    np.testing.assert_array_equal(simfuse.points_in_boxes_mask(p, b).sum(1), s.num_points)
    assert not np.shares_memory(p, s.points)


def test_nms_drops_duplicates():
    b = np.array([[0, 0, 0, 4, 2, 1.5, 0], [0.1, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], float)
    assert nms_bev(b, np.array([0.5, 0.9, 0.3]), 0.1).tolist() == [1, 2]


def test_refresh_repairs_and_weights_every_arm(scenes, monkeypatch):
    """Every arm's refresh with a stub teacher (GT boxes, varied scores): TS arms store edits that
    are applied at load time and reset simulated scores to 1; CMLR arms weight by score."""
    memory = simfuse.ObjectMemory.build(list(simfuse.io.instances_from_scenes(scenes[:2])), progress=False)
    target = generate_scenes("drone", [21, 22], progress=False)

    def stub_predict(model, point_sets, *, score_threshold, batch_size=8):
        out = []
        for s in target:
            sc = np.linspace(0.5, 0.95, s.boxes.shape[0])
            out.append(Detections(s.boxes.copy(), sc, np.ones(s.boxes.shape[0], np.int64)))
        return out

    monkeypatch.setattr(ablation, "predict", stub_predict)
    run = tiny_config()
    samples = {}
    for arm in ablation.ARMS:
        r = ablation._Refresher(arm, target, memory, run, simfuse.RepairConfig(), log=lambda m: None)
        samples[arm] = r(None, 0)
        h = r.history[0]
        assert h["n_pseudo"] == sum(s.boxes.shape[0] for s in target) and h["precision@0.5"] == 1.0
        assert (h["match_rate"] is not None) == (arm in ("ts", "ts_cmlr"))
        assert set(r.reliability) >= {"counts", "q"} or r.reliability
    n_sim = sum(s.edit.n_objects for s in samples["ts"])
    assert n_sim > 0, "the stub's GT boxes should match the memory"
    for s_plain, s_ts, s_cm, s_both, scn in zip(samples["plain"], samples["ts"], samples["cmlr"], samples["ts_cmlr"], target):
        assert s_plain.edit is None and s_cm.edit is None
        np.testing.assert_array_equal(load_points(s_plain), scn.points)
        np.testing.assert_array_equal(s_plain.weights, 1.0)
        np.testing.assert_array_equal(s_ts.weights, 1.0)
        assert s_cm.weights.min() < 1.0 and s_cm.weights.max() <= 1.0
        np.testing.assert_allclose(s_cm.weights, simfuse.cmlr_weights(np.linspace(0.5, 0.95, scn.boxes.shape[0])))
        rep = simfuse.repair_scan(scn.points, scn.boxes, scn.labels, np.linspace(0.5, 0.95, scn.boxes.shape[0]), memory,
                                  origin=scn.origin)
        np.testing.assert_array_equal(load_points(s_ts), rep.points)
        np.testing.assert_array_equal(s_both.weights[rep.simulated], 1.0)
        np.testing.assert_allclose(s_both.weights[~rep.simulated], s_cm.weights[~rep.simulated])
    # the repaired samples train (edits replayed by the loader)
    torch.manual_seed(0)
    model = BEVDetector(run.detector)
    st = train_epochs(model, lambda e: samples["ts_cmlr"], [0], lr=1e-3, run=run, rng=np.random.default_rng(0))
    assert math.isfinite(st[0].loss) and st[0].rpn > 0 and st[0].rcnn >= 0


@pytest.mark.slow
def test_small_ablation_end_to_end(tmp_path):
    """The whole command at the ``--small`` setting (issue 7: < 3 min; ~25 s on two free cores)."""
    cmd = [sys.executable, "-m", "benchmarks.selftrain.ablation", "--source", "vehicle", "--target", "drone", "--small",
           "--out", str(tmp_path)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((tmp_path / "vehicle_drone_small.json").read_text())
    seeds = small_config().seeds
    assert set(res["summary"]) == set(ablation.ROWS)
    for row in ablation.ROWS:
        assert len(res["per_seed"][row]) == len(seeds)
        for r in res["per_seed"][row]:
            assert set(r["ap"]) == set(ablation.AP_KEYS)
            assert all(0.0 <= v <= 100.0 for v in r["ap"].values())
            for t in ("recall@0.5", "recall@0.7"):
                assert list(r[t]) == ["0-15", "16-30", ">=31", "all"]
                assert sum(r[t][b]["n_gt"] for b in ("0-15", "16-30", ">=31")) == r[t]["all"]["n_gt"] > 0
                assert all(v["recall"] is None or 0 <= v["recall"] <= 100 for v in r[t].values())
        for k in ablation.AP_KEYS:
            assert res["summary"][row]["ap"][k]["n"] == len(seeds)
    for arm in ablation.ARMS:
        assert len(res["refresh"][arm]) == len(seeds)
        assert [h["epoch"] for h in res["refresh"][arm][0]] == list(small_config().refresh_epochs)
    assert res["memory"]["delta_1"] == simfuse.MemoryConfig().delta_1
    md = (tmp_path / "vehicle_drone_small.md").read_text()
    assert md.count("\n| ") >= 1 + len(ablation.ROWS) + 1 + 4
    assert (tmp_path / "ckpt" / "vehicle_drone_seed0_source_only.pt").exists()


def test_config_validation():
    with pytest.raises(ValueError, match="refresh_epochs"):
        RunConfig(st_epochs=2, refresh_epochs=(1,))
    with pytest.raises(ValueError, match="grid_range/cell"):
        DetectorConfig(grid_range=10.0, cell=0.3)
    with pytest.raises(ValueError, match="pseudo_threshold"):
        RunConfig(pseudo_threshold=1.5)
