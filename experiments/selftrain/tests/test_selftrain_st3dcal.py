"""ST3D's band calibrated on labelled source scans (issue 22, docs/decisions.md D-22.20): the isotonic
fit against its slow reference, the threshold rule on hand-made score / IoU tables, its errors and
warnings, and a tiny end-to-end run in which the calibrated band reaches the ``st3d_cal`` arm (and
only it)."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[3]  # the repository root, above experiments/selftrain/tests
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from experiments.selftrain import ablation, refresh, testbed  # noqa: E402
from experiments.selftrain.st3d import (MIN_CALIBRATION_DETECTIONS, BandCalibration, ST3DConfig,  # noqa: E402
                                        calibrate_band, isotonic_increasing, isotonic_increasing_reference)

# scores 0.1 .. 0.8 with IoUs that are not monotone: (0.3, 0.1) pool to 0.2, (0.7, 0.55) to 0.625
SCORES = np.round(np.arange(1, 9) / 10, 2)
IOUS = np.array([0.0, 0.3, 0.1, 0.3, 0.7, 0.55, 0.8, 0.9])
FIT = np.array([0.0, 0.2, 0.2, 0.3, 0.625, 0.625, 0.8, 0.9])


def _table(ious, reps=3):
    """Each (score, IoU) row ``reps`` times, shuffled (the fit must not depend on the order)."""
    s, u = np.repeat(SCORES, reps), np.repeat(np.asarray(ious, float), reps)
    p = np.random.default_rng(1).permutation(s.size)
    return s[p], u[p]


def test_isotonic_fit_hand_case_and_reference():
    np.testing.assert_allclose(isotonic_increasing(SCORES, IOUS), FIT)
    np.testing.assert_allclose(isotonic_increasing_reference(SCORES, IOUS), FIT)
    # equal scores are pooled first (0.0 and 1.0 at score 0.2: one value 0.5, weight 2), then the
    # violation against 0.9 at score 0.1 is pooled by weight: (0.9 + 0.0 + 1.0) / 3
    np.testing.assert_allclose(isotonic_increasing([0.2, 0.2, 0.1], [0.0, 1.0, 0.9]), [1.9 / 3] * 3)
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 14))
        x, y = rng.integers(0, 6, n) / 5, rng.random(n)
        np.testing.assert_allclose(isotonic_increasing(x, y), isotonic_increasing_reference(x, y), atol=1e-12)
        f = isotonic_increasing(x, y)
        o = np.argsort(x, kind="stable")
        assert np.all(np.diff(f[o]) >= -1e-12)  # non-decreasing in the score


def test_calibrated_band_on_a_hand_table():
    """f >= 0.25 first at score 0.4 (the raw IoU 0.3 at 0.2 is pooled away), f >= 0.6 first at 0.5."""
    s, u = _table(IOUS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a right setup never warns
        c = calibrate_band(s, u)
    assert (c.neg_thresh, c.pos_thresh) == (0.4, 0.5)
    assert c.reached == {"pos": True, "neg": True} and c.censored == {"pos": False, "neg": False}
    assert c.n == 24 and c.targets == {"pos": 0.6, "neg": 0.25}
    assert c.curve == ((0.1, 0.0), (0.2, pytest.approx(0.2)), (0.4, pytest.approx(0.3)), (0.5, pytest.approx(0.625)),
                       (0.7, pytest.approx(0.8)), (0.8, pytest.approx(0.9)))
    cfg = c.config(ST3DConfig())
    assert (cfg.neg_thresh, cfg.pos_thresh, cfg.ensemble_iou) == (0.4, 0.5, ST3DConfig().ensemble_iou)
    # the IoU targets are the base config's: ST3D's numbers unless the run's band says otherwise
    c2 = calibrate_band(s, u, ST3DConfig(neg_thresh=0.1, pos_thresh=0.85))
    assert (c2.neg_thresh, c2.pos_thresh) == (0.2, 0.8)
    assert json.loads(json.dumps(c.as_dict()))["pos_thresh"] == 0.5


def test_unreached_target_keeps_the_fixed_value_loudly():
    s, u = _table([0.0, 0.3, 0.1, 0.3, 0.4, 0.35, 0.5, 0.5])  # never 0.6
    with pytest.warns(RuntimeWarning, match="never reaches IoU 0.6"):
        c = calibrate_band(s, u)
    assert c.pos_thresh == 0.6 and c.reached["pos"] is False
    assert c.neg_thresh == 0.4 and c.reached["neg"] is True
    # neg reached only above the kept pos value: capped at pos
    s, u = _table([0, 0, 0, 0, 0, 0, 0, 0.3])
    msgs = []
    c = calibrate_band(s, u, warn=msgs.append)
    assert (c.neg_thresh, c.pos_thresh) == (0.6, 0.6) and len(msgs) == 1 and "pos_thresh" in msgs[0]


def test_censored_when_every_detection_is_good():
    s, u = _table([0.9] * 8)
    c = calibrate_band(s, u)
    assert (c.neg_thresh, c.pos_thresh) == (0.1, 0.1) and c.censored == {"pos": True, "neg": True}


@pytest.mark.parametrize("scores, ious, match", [
    (np.full(MIN_CALIBRATION_DETECTIONS - 1, 0.5), np.full(MIN_CALIBRATION_DETECTIONS - 1, 0.5), "degenerate"),
    (np.full(30, 0.5), np.full(29, 0.5), "ious: expected shape"),
    (np.r_[np.full(29, 0.5), np.nan], np.full(30, 0.5), "finite"),
    (np.r_[np.full(29, 0.5), 1.5], np.full(30, 0.5), "scores: expected values in"),
    (np.full(30, 0.5), np.r_[np.full(29, 0.5), -0.1], "ious: expected values in"),
])
def test_calibrate_band_rejects_bad_input(scores, ious, match):
    with pytest.raises(ValueError, match=match):
        calibrate_band(scores, ious)


def test_source_band_reads_ious_to_the_best_gt():
    """Per scan, each detection's 3D IoU to its best GT: a detection on the GT (IoU 1), a half-shifted
    one (IoU 1/3), one far away (0); scans with no detection contribute nothing."""
    gt = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    on, half, far = gt[0], gt[0] + [2, 0, 0, 0, 0, 0, 0], gt[0] + [30, 0, 0, 0, 0, 0, 0]
    det = SimpleNamespace(boxes=np.array([on, half, far] * 8), scores=np.repeat([0.9, 0.5, 0.2], 8).reshape(3, 8).T.ravel())
    none = SimpleNamespace(boxes=np.zeros((0, 7)), scores=np.zeros(0))
    scenes = [SimpleNamespace(boxes=gt), SimpleNamespace(boxes=gt)]
    c = ablation.source_band([det, none], scenes, ST3DConfig(), log=lambda m: None)
    assert c.n == 24 and (c.neg_thresh, c.pos_thresh) == (0.5, 0.9)
    assert c.curve == ((0.2, 0.0), (0.5, pytest.approx(1 / 3)), (0.9, 1.0))


def test_calibrated_arm_needs_st3d_and_source_scans(tmp_path):
    with pytest.raises(ValueError, match="calibrated"):
        refresh.Arm("x", "x", st3d=False, calibrated=True)
    run = testbed.testbed_tiny_config().replace(n_source_test=0, seeds=(0,))
    with pytest.raises(ValueError, match="n_source_test"):
        ablation.run_ablation("vehicle", "drone_pi3det", run, out_dir=tmp_path,
                              runs=[("st3d_cal", refresh.ALL_ARMS["st3d_cal"], None)], log=lambda m: None)


@pytest.mark.slow  # 5 s on an idle machine, ~55 s at load 4 (measured); like the other tiny testbed runs
@pytest.mark.filterwarnings("ignore:average_precision.*counted GTs:UserWarning")  # tiny test sets: < 40 GTs
def test_tiny_testbed_run_gives_the_calibrated_band_to_st3d_cal_only(tmp_path, monkeypatch):
    """``testbed --tiny --st3d-cal``: the band computed on the source scans (here a known one, since a
    two-epoch model reaches no IoU target) is the band the ``st3d_cal`` arm refreshes with, in every
    seed, while ``st3d`` keeps ST3D's fixed band; the JSON and the .md record it."""
    seen = []
    band = BandCalibration(0.07, 0.11, 99, {"pos": True, "neg": True}, {"pos": False, "neg": False},
                           {"pos": 0.6, "neg": 0.25}, ((0.05, 0.0),))
    calls = []

    def fake_band(dets, scenes, base, *, log=print):
        calls.append((len(dets), len(scenes), base))
        return band

    class Recording(refresh.Refresher):
        def __init__(self, arm, scenes, memory, run, *a, **k):
            seen.append((arm.key, run.st3d.neg_thresh, run.st3d.pos_thresh))
            super().__init__(arm, scenes, memory, run, *a, **k)

    monkeypatch.setattr(ablation, "source_band", fake_band)
    monkeypatch.setattr(ablation, "Refresher", Recording)
    threads = torch.get_num_threads()
    try:
        testbed.main(["--tiny", "--st3d-cal", "--transfers", "vehicle_drone", "--seeds", "0", "1", "--cache", "none",
                      "--skip", "target_sup", "source_cont", "--out", str(tmp_path)])
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    n_src_test = testbed.testbed_tiny_config().n_source_test
    assert calls == [(n_src_test, n_src_test, ST3DConfig(interval=1))] * 2
    assert seen == [("st3d", 0.25, 0.6), ("st3d_cal", 0.07, 0.11)] * 2
    (js,) = tmp_path.glob("*.json")
    rep = json.loads(js.read_text())
    res = rep["transfers"]["vehicle_drone"]
    assert res["rows"] == ["source_only", "st3d", "st3d_cal"]  # target_sup / source_cont skipped
    assert [b["seed"] for b in res["st3d_band_calibration"]] == [0, 1]
    assert res["st3d_band_calibration"][0]["pos_thresh"] == 0.11
    checks = {c["check"] for c in rep["acceptance"]["checks"]}
    assert "ST3D (band calibrated on source) − ST3D" in checks
    md = js.with_suffix(".md").read_text()
    assert "| Vehicle → Drone (Pi3DET) | 1 | 0.070 | 0.110 | 99 | True, True |" in md
