"""The verified gate's ``rule="logistic"`` (docs/decisions.md D-11.13): the fit against references,
the threshold rule, its storage in the manifest, old calibrations, and the gate using the model."""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest
from scipy.optimize import minimize

from simfuse.gate import VerifiedGate, VerifyTuning, calibrate
from simfuse.memory import GateCalibration, MemoryConfig, ObjectMemory, SourceInstance
from simfuse.gate._logistic import (best_threshold, features, fit_bin_logistic, fit_logistic, fit_logistic_naive,
                                      logistic_scores)
from simfuse.gate._verify import to_box_frame
from simfuse.repair import RepairConfig, repair_scan

from .helpers import OPEN, TINY
from .helpers import surface_frames as _frames


def _data(seed, n=300, d=5):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, (n, d))
    w = rng.normal(0, 1.5, d)
    y = rng.uniform(size=n) < 1 / (1 + np.exp(-(x @ w + 0.3)))
    return x, y


def _penalised_loss(beta, x, y, lam=1.0):
    z = beta[0] + x @ beta[1:]
    return np.sum(np.logaddexp(0, z) - y * z) + 0.5 * lam * beta[1:] @ beta[1:]


@pytest.mark.parametrize("seed", range(4))
def test_fit_logistic_matches_references(seed):
    x, y = _data(seed)
    beta = fit_logistic(x, y)
    ref = minimize(_penalised_loss, np.zeros(x.shape[1] + 1), args=(x, y), method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(beta, ref, atol=1e-5)
    np.testing.assert_allclose(fit_logistic_naive(x, y, iters=4000), beta, atol=1e-3)
    assert _penalised_loss(beta, x, y) <= _penalised_loss(ref, x, y) + 1e-9


def test_fit_logistic_is_finite_on_separable_and_one_class_data():
    x = np.r_[np.zeros((5, 2)), np.ones((5, 2))]
    y = np.r_[np.zeros(5, bool), np.ones(5, bool)]
    beta = fit_logistic(x, y)  # separable: the L2 penalty keeps the weights finite
    assert np.isfinite(beta).all() and beta[1] > 0 and beta[2] > 0
    assert np.isfinite(fit_logistic(x, np.ones(10, bool))).all()


def test_best_threshold_hand_cases():
    s = np.array([0.1, 0.5, 0.9, 0.3])
    pos = np.array([False, True, True, False])
    # 0.5 keeps both positives and no negative
    assert best_threshold(s, pos, np.ones(4, bool), 0.5) == 0.5
    # an invalid query is rejected whatever its score: the best left is 0.9 (TPR 0.5)
    assert best_threshold(s, pos, np.array([True, False, True, True]), 0.5) == 0.9
    # positives below every negative: nothing beats rejecting all
    assert best_threshold(np.array([0.9, 0.1]), np.array([False, True]), np.ones(2, bool), 2.0) == np.inf
    # ties go to the lowest threshold (the most permissive of equal objectives): with w = 1, t = 0.2
    # (both positives, the negative at 0.5: 1 - 1/2) and t = 0.8 (one positive, no negative: 1/2 - 0)
    # tie exactly at 0.5, above t = 0.1 (0) and t = 0.5 (0)
    s = np.array([0.1, 0.2, 0.5, 0.8])
    pos = np.array([False, True, False, True])
    assert best_threshold(s, pos, np.ones(4, bool), 1.0) == 0.2
    assert best_threshold(s[::-1], pos[::-1], np.ones(4, bool), 1.0) == 0.2  # whatever the query order


def test_fit_bin_model_scores_and_features():
    x, y = _data(7)
    row = fit_bin_logistic(x, y, np.ones(len(y), bool), 0.5)
    assert len(row) == 7
    s = logistic_scores(np.asarray(row), x)
    np.testing.assert_allclose(s, row[0] + x @ np.asarray(row[1:6]))
    f = features([0.5], [0.2], [0.99], [0.98], [np.e - 1])
    np.testing.assert_allclose(f, [[0.5, 0.2, 0.4, 0.2, 0.2]])


def test_config_rules():
    assert VerifiedGate().rule == "thresholds"
    with pytest.raises(ValueError, match="config.rule"):
        VerifiedGate(rule="forest")
    with pytest.raises(ValueError, match="config.thresholds"):
        VerifiedGate(rule="logistic", thresholds=((-1.0, 1.0, -1.0),) * 4)


def _calibrated(rng):
    frames = _frames(rng, 6)
    inst = [SourceInstance(f.points[np.all(np.abs(to_box_frame(f.points, b)) <= b[3:6] / 2, axis=1)], b, 1,
                           np.zeros(3), f.frame_id, k) for f in frames for k, b in enumerate(f.boxes)]
    memory = ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False)
    with warnings.catch_warnings():  # six tiny frames: a mechanism test, not a calibration to train with (D-23.12)
        warnings.filterwarnings("ignore", message=r"calibrate\(strict=False\)")
        cal = calibrate(memory, frames, progress=False, min_positives=3, seed=0, strict=False)
    return memory, cal, frames


def test_calibration_fits_stores_and_the_gate_applies_the_logistic_model(tmp_path):
    memory, cal_mem, frames = _calibrated(np.random.default_rng(4))
    cal = cal_mem.calibration
    assert len(cal.logistic) == 4 and all(len(r) == 7 for r in cal.logistic)
    assert len(cal.logistic_rates) == 4
    # strict JSON in the manifest (a reject-all threshold is null), the same calibration back on load
    d = cal.to_dict()
    json.dumps(d, allow_nan=False)
    assert GateCalibration.from_dict(json.loads(json.dumps(d))) == cal
    cal_mem.save(tmp_path / "m")
    back = ObjectMemory.load(tmp_path / "m")
    assert back.calibration == cal
    # the gate's decision is the stored model's: recompute it from the returned signals
    cfg = VerifiedGate(rule="logistic")
    n_acc, scored = 0, []
    for f in frames:
        res = cfg.query(back, f.points, f.boxes)
        # the verified candidates, from the returned signals (not from the gate's own acceptance):
        # one was posed and covers something (coverage > 0) and the vote found a class (some
        # size-consistent neighbour passed delta_n)
        valid = (res.coverage > 0) & (res.neighbours >= 0).any(axis=1)
        x = features(res.coverage, res.free_space, res.similarity, res.top1_similarity, res.support)
        model = np.asarray(cal.logistic)[cfg.bin_of(res.support)]
        score = model[:, 0] + np.einsum("qd,qd->q", x, model[:, 1:6])
        assert res.accepted.tolist() == (valid & (score >= model[:, 6])).tolist()
        n_acc += int(res.accepted.sum())
        scored.append((f, valid, score))
    assert n_acc > 0  # the model accepts something on its own source frames
    # the stored model accepts every verified candidate here; with its score threshold raised to
    # the median verified score (a value some query has exactly) the score decides, >= inclusive
    t = float(np.sort(np.concatenate([s_[v] for _, v, s_ in scored]))[sum(int(v.sum()) for _, v, _ in scored) // 2])
    raised = back.with_calibration(dataclasses.replace(cal, logistic=tuple(r[:-1] + (t,) for r in cal.logistic)))
    n_acc = n_rej = 0
    for f, valid, score in scored:
        got = cfg.query(raised, f.points, f.boxes).accepted
        assert got.tolist() == (valid & (score >= t)).tolist()
        n_acc, n_rej = n_acc + int(got.sum()), n_rej + int((valid & ~got).sum())
    assert n_acc > 0 and n_rej > 0
    # repair_scan with the logistic rule goes through the same gate
    f = frames[0]
    r = repair_scan(f.points, f.boxes, np.ones(4, np.int64), np.full(4, 0.5), back,
                    config=RepairConfig.verified(gate=cfg))
    assert r.simulated.tolist() == cfg.query(back, f.points, f.boxes).accepted.tolist()


def test_old_calibrations_load_and_the_logistic_rule_says_recalibrate(tmp_path):
    memory, cal_mem, frames = _calibrated(np.random.default_rng(5))
    old = {k: v for k, v in cal_mem.calibration.to_dict().items() if k not in ("logistic", "logistic_rates")}
    legacy = GateCalibration.from_dict(old)  # a manifest written before the model existed
    assert legacy.logistic == () and legacy.thresholds == cal_mem.calibration.thresholds
    mem = memory.with_calibration(legacy)
    mem.save(tmp_path / "old")
    back = ObjectMemory.load(tmp_path / "old")
    f = frames[0]
    VerifiedGate().query(back, f.points, f.boxes)  # the threshold rule still works
    with pytest.raises(ValueError, match="recalibrate"):
        VerifiedGate(rule="logistic").query(back, f.points, f.boxes)
    with pytest.raises(ValueError, match="no gate calibration"):
        VerifiedGate(rule="logistic", thresholds="calibration").query(memory, f.points, f.boxes)
    with pytest.raises(ValueError, match="logistic"):
        GateCalibration(thresholds=legacy.thresholds, verify=legacy.verify, descriptor=legacy.descriptor,
                        logistic=((0.0,) * 7,) * 3)
    with pytest.raises(ValueError, match="logistic"):
        GateCalibration(thresholds=legacy.thresholds, verify=legacy.verify, descriptor=legacy.descriptor,
                        logistic=((float("nan"),) * 7,) * 4)


def test_uncalibrated_memory_falls_back_to_the_builtin_model_with_a_warning():
    from simfuse.gate import BUILTIN_LOGISTIC

    memory, _, frames = _calibrated(np.random.default_rng(6))
    f = frames[0]
    assert len(BUILTIN_LOGISTIC) == VerifiedGate().n_bins and all(len(r) == 7 for r in BUILTIN_LOGISTIC)
    with pytest.warns(UserWarning, match="BUILTIN_LOGISTIC"):
        res = VerifiedGate(rule="logistic").query(memory, f.points, f.boxes)
    x = features(res.coverage, res.free_space, res.similarity, res.top1_similarity, res.support)
    model = np.asarray(BUILTIN_LOGISTIC)[VerifiedGate().bin_of(res.support)]
    score = model[:, 0] + np.einsum("qd,qd->q", x, model[:, 1:6])
    assert not np.any(res.accepted & (score < model[:, 6]))
    with pytest.raises(ValueError, match="bins"):
        VerifiedGate(rule="logistic", tuning=VerifyTuning(bins=(5, 50))).query(memory, f.points, f.boxes)


def test_fit_bins_inherits_pools_and_gives_up_clearly():
    from simfuse.gate._logistic import fit_bins

    rng = np.random.default_rng(9)
    x, y = _data(9, n=400)
    bins = rng.integers(0, 4, 400)
    valid = np.ones(400, bool)
    rows, rates = fit_bins(x, y, valid, bins, [1, 3], 4, 0.5)
    assert len(rows) == 4 and len(rates) == 4
    assert rows[0] == rows[1] and rows[2] == rows[3]  # 0 inherits 1; 2 ties 1 and 3 and takes the denser side
    assert rows[1] != rows[3]
    # the eligible bins hold no verified negative: one pooled model for every bin
    only_pos = valid & ~((bins == 1) & ~y) & ~((bins == 3) & ~y)
    pooled, _ = fit_bins(x, y, only_pos, bins, [1, 3], 4, 0.5)
    assert len(pooled) == 4 and all(r == pooled[0] for r in pooled)
    # nothing verified at all: no model (calibrate then stores none and rule="logistic" raises)
    assert fit_bins(x, y, np.zeros(400, bool), bins, [1, 3], 4, 0.5) == ([], [])
