"""The testbed pieces of issue 22 (experiments/selftrain): SN and ROS on hand-made boxes, the
source-model cache key and its reuse, the GT range filter and the acceptance arithmetic. The
``--tiny`` end-to-end run of the testbed command is in tests/test_selftrain.py."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[3]  # the repository root, above experiments/selftrain/tests
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import simfuse  # noqa: E402
from simfuse.synthetic import generate_scenes  # noqa: E402

from experiments.selftrain import ablation, objscale, source, testbed  # noqa: E402
from experiments.selftrain.config import DetectorConfig, RunConfig, tiny_config  # noqa: E402

BOX = np.array([[10.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0]])


def _pts(xyz):
    a = np.asarray(xyz, np.float32)
    return np.c_[a, np.arange(len(a), dtype=np.float32)]  # the 4th column tags each point


def test_sn_shrinks_box_and_points_on_a_hand_case():
    """A 4 x 2 x 1.5 box on the ground shrunk by (-0.8, -0.4, -0.3): the object points scale per
    axis about the centre, the bottom stays at z = 0, a point outside the box does not move."""
    p = _pts([[11.0, 0.5, 0.05], [9.0, -0.8, 1.4], [10.0, 0.0, 0.75], [20.0, 5.0, 0.3]])
    q, b = objscale.normalize_object_size(p, BOX, (-0.8, -0.4, -0.3))
    np.testing.assert_allclose(b, [[10.0, 0.0, 0.6, 3.2, 1.6, 1.2, 0.0]])
    # local (1, .5, -.7) x 0.8 = (0.8, 0.4, -0.56) about the lowered centre z 0.6: (10.8, 0.4, 0.04)
    np.testing.assert_allclose(q[:, :3], [[10.8, 0.4, 0.04], [9.2, -0.64, 1.12], [10.0, 0.0, 0.6], [20.0, 5.0, 0.3]],
                               atol=1e-6)
    np.testing.assert_array_equal(q[:, 3], p[:, 3])
    assert b[0, 2] - b[0, 5] / 2 == pytest.approx(0.0)  # still on the road
    np.testing.assert_array_equal(p[0], np.float32([11.0, 0.5, 0.05, 0.0]))  # input untouched


def test_sn_grows_rotated_box_and_drops_covered_background():
    """Rotated by 90 degrees and grown by (+1, 0, 0): the object point at local x 1.9 moves to 2.375
    (inside), the background point the longer box now covers is removed, the rest stay."""
    box = np.array([[0.0, 10.0, 0.75, 4.0, 2.0, 1.5, math.pi / 2]])
    # local x is world +y here
    p = _pts([[0.0, 11.9, 0.5], [0.0, 12.3, 0.5], [0.0, 13.0, 0.5], [3.0, 10.0, 0.5]])
    q, b = objscale.normalize_object_size(p, box, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(b[0, 3:6], [5.0, 2.0, 1.5])
    assert q[:, 3].tolist() == [0.0, 2.0, 3.0]  # point 1 (background at local x 2.3) is gone
    np.testing.assert_allclose(q[0, :3], [0.0, 10.0 + 1.9 * 5 / 4, 0.5], atol=1e-6)
    assert simfuse.points_in_boxes_mask(q, b)[0].tolist() == [True, False, False]


def test_sn_errors_and_negative_sizes():
    with pytest.raises(ValueError, match="size_res"):
        objscale.normalize_object_size(_pts([[0, 0, 0]]), BOX, (0.1, 0.2))
    with pytest.raises(ValueError, match="boxes"):
        objscale.normalize_object_size(_pts([[0, 0, 0]]), BOX[0], (0, 0, 0))
    q, b = objscale.normalize_object_size(_pts([[10, 0, 0.5]]), BOX, (-5.0, 0.0, 0.0))  # would be negative: unchanged
    np.testing.assert_array_equal(b, BOX)


def test_ros_scales_all_sizes_by_one_factor_and_skips_conflicts():
    """One box alone: every draw is free, the first is taken — l, w, h and the points scale by it.
    Two boxes 0.4 m apart grown x1.5: every draw overlaps the neighbour, both stay unchanged."""
    p = _pts([[11.0, 0.5, 0.1], [9.5, 0.0, 1.2]])
    rng = np.random.default_rng(3)
    f = np.random.default_rng(3).uniform(0.75, 1.0, size=(1, 50))[0, 0]
    q, b = objscale.random_object_scaling(p, BOX, rng)
    np.testing.assert_allclose(b[0, 3:6], BOX[0, 3:6] * f)
    np.testing.assert_allclose(b[0, 2], b[0, 5] / 2)  # bottom on the road
    np.testing.assert_allclose(q[:, :2], [10.0, 0.0] + (p[:, :2] - [10.0, 0.0]) * f, atol=1e-5)
    np.testing.assert_allclose(q[:, 2], (p[:, 2] - 0.75) * f + b[0, 2], atol=1e-6)
    two = np.array([[0.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0], [4.4, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0]])
    q2, b2 = objscale.random_object_scaling(_pts([[0.5, 0.5, 0.5]]), two, np.random.default_rng(0), (1.5, 1.5))
    np.testing.assert_array_equal(b2, two)
    np.testing.assert_array_equal(q2[:, :3], [[0.5, 0.5, 0.5]])
    with pytest.raises(ValueError, match="scale_range"):
        objscale.random_object_scaling(p, BOX, rng, (1.0, 0.5))


def test_size_residual_and_worlds():
    from simfuse.synthetic import CAR_SIZE_STATS

    r = objscale.size_residual("nuscenes", "kitti")
    np.testing.assert_allclose(r, np.subtract(CAR_SIZE_STATS["kitti"], CAR_SIZE_STATS["nuscenes"]))
    assert (r < 0).all()  # KITTI cars are smaller in every dimension (Wang et al. 2020)
    sw, tw, res = objscale.size_shifted_worlds("field", "nuscenes_hdl32", "kitti_hdl64")
    assert sw.car_length[0] > tw.car_length[0] and np.allclose(res, r)
    with pytest.raises(ValueError, match="sensor"):
        objscale.size_shifted_worlds("field", "vehicle", "drone")
    with pytest.raises(ValueError, match="target"):
        objscale.size_residual("nuscenes", "mars")


# ---------------------------------------------------------------------------------------------- cache
NOT_SOURCE_FIELDS = {"n_target_train", "n_target_test", "st_epochs", "refresh_epochs", "pseudo_threshold", "st3d",
                     "st_lr", "seeds", "recall_score_threshold", "min_test_gt_per_bin", "max_target_test", "detector"}
"""RunConfig fields that do not change a source model (``detector`` is keyed on its own)."""


def test_cache_key_covers_every_training_field():
    """Every RunConfig field is either in the key or known not to change a source model (a new field
    fails here until it is classified), and changing any keyed field changes the hash."""
    names = {f.name for f in dataclasses.fields(RunConfig)}
    assert names == set(source.TRAIN_FIELDS) | NOT_SOURCE_FIELDS
    run = tiny_config()
    spec = source.SourceSpec("source")
    h0 = source._key_hash(source.cache_key(spec, 0, run, "a", "b", "c"))
    bumps = {"n_source_train": 7, "n_source_test": 2, "source_epochs": 3, "lr": 1e-3, "weight_decay": 0.0,
             "rotation": 0.1, "batch_size": 3, "scene_seed": 5, "source_val_every": 1, "eval_score_threshold": 0.1}
    assert set(bumps) == set(source.TRAIN_FIELDS)
    for k, v in bumps.items():
        assert source._key_hash(source.cache_key(spec, 0, run.replace(**{k: v}), "a", "b", "c")) != h0, k
    for changed in (source.cache_key(spec, 1, run, "a", "b", "c"), source.cache_key(spec, 0, run, "x", "b", "c"),
                    source.cache_key(spec, 0, run, "a", "x", "c"), source.cache_key(spec, 0, run, "a", "b", "x"),
                    source.cache_key(source.SourceSpec("ros"), 0, run, "a", "b", "c"),
                    source.cache_key(source.SourceSpec("sn", size_res=(-0.7, -0.3, -0.2)), 0, run, "a", "b", "c"),
                    source.cache_key(spec, 0, run.replace(detector=DetectorConfig(cell=0.2)), "a", "b", "c")):
        assert source._key_hash(changed) != h0
    sn1 = source.cache_key(source.SourceSpec("sn", size_res=(-0.7, -0.3, -0.2)), 0, run, "a", "b", "c")
    sn2 = source.cache_key(source.SourceSpec("sn", size_res=(-0.75, -0.3, -0.2)), 0, run, "a", "b", "c")
    assert source._key_hash(sn1) != source._key_hash(sn2)
    # target-side fields do not retrain the source model
    assert source._key_hash(source.cache_key(spec, 0, run.replace(st_lr=5e-4, n_target_test=9), "a", "b", "c")) == h0
    with pytest.raises(ValueError, match="size_res"):
        source.SourceSpec("sn")
    with pytest.raises(ValueError, match="kind"):
        source.SourceSpec("oracle")


@pytest.mark.slow
def test_cached_source_reuses_and_retrains(tmp_path, monkeypatch):
    """The second identical call loads the file without training; a changed learning rate, changed
    scenes or a file whose stored key was altered train again; the curve and best epoch come back."""
    scenes = [ablation.car_only(s) for s in generate_scenes("vehicle", [1, 2], progress=False)]
    val = [ablation.car_only(s) for s in generate_scenes("vehicle", [9], progress=False)]
    samples = ablation._gt_samples(scenes)
    run = tiny_config().replace(source_epochs=2, source_val_every=1)
    calls = []
    real = source.train_source

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)
    monkeypatch.setattr(source, "train_source", spy)
    spec = source.SourceSpec("source")
    a = source.cached_source(spec, samples, scenes, val, 0, run, tmp_path)
    assert not a.cached and a.path.exists() and len(calls) == 1
    assert [c["epoch"] for c in a.curve] == [0, 1] and a.best_epoch in (0, 1)
    b = source.cached_source(spec, samples, scenes, val, 0, run, tmp_path)
    assert b.cached and len(calls) == 1 and b.path == a.path and b.curve == a.curve
    for k in a.state:
        torch.testing.assert_close(a.state[k], b.state[k])
    c = source.cached_source(spec, samples, scenes, val, 0, run.replace(lr=1e-3), tmp_path)
    assert not c.cached and len(calls) == 2 and c.path != a.path
    d = source.cached_source(spec, samples, scenes[:1], val, 0, run, tmp_path)
    assert not d.cached and len(calls) == 3
    ck = torch.load(a.path, weights_only=False)
    ck["key"]["seed"] = 99
    torch.save(ck, a.path)
    e = source.cached_source(spec, samples, scenes, val, 0, run, tmp_path)
    assert not e.cached and len(calls) == 4
    assert source.cached_source(spec, samples, scenes, val, 0, run, None).path is None and len(calls) == 5


def test_sn_scenes_normalise_the_held_out_source_scans():
    """The SN model's held-out source scans: boxes + residual, points moved with them, the point
    counts recounted (a car keeps its points), the scene otherwise unchanged."""
    s = [ablation.car_only(x) for x in generate_scenes("nuscenes_hdl32", [4], world="field", progress=False)][0]
    t = ablation.sn_scenes([s], (-0.75, -0.34, -0.2))[0]
    np.testing.assert_allclose(t.boxes[:, 3:6], s.boxes[:, 3:6] + [-0.75, -0.34, -0.2])
    np.testing.assert_allclose(t.boxes[:, 2] - t.boxes[:, 5] / 2, s.boxes[:, 2] - s.boxes[:, 5] / 2)
    np.testing.assert_array_equal(t.num_points, simfuse.points_in_boxes_mask(t.points, t.boxes).sum(1))
    assert (t.num_points >= s.num_points - 2).all() and t.frame_id == s.frame_id and t.points.shape == s.points.shape


def test_in_grid_and_gt_per_bin():
    s = generate_scenes("vehicle", [3], progress=False)[0]
    assert ablation.in_grid(s, 28.8) is s  # the default world's cars all lie within 27 m
    far = dataclasses.replace(s, boxes=np.r_[s.boxes, [[60.0, 0, 0.75, 4, 2, 1.5, 0]]],
                              labels=np.r_[s.labels, 1], num_points=np.r_[s.num_points, 3])
    g = ablation.in_grid(far, 51.2)
    np.testing.assert_array_equal(g.boxes, s.boxes)
    np.testing.assert_array_equal(g.num_points, s.num_points)
    n = s.num_points
    assert ablation.gt_per_bin([s, s]) == [2 * int((n <= 15).sum()), 2 * int(((n >= 16) & (n <= 30)).sum()),
                                           2 * int((n >= 31).sum())]


def _res(rows, seeds=(0, 1, 2)):
    return {"per_seed": {r: [{"ap": {"3d@0.7": v, "3d@0.5": v + 20}} for v in vals] for r, vals in rows.items()},
            "target_test": {"gt_per_bin": {"0-15": 150, "16-30": 99, ">=31": 400}}, "config": {"seeds": list(seeds)}}


def test_acceptance_arithmetic():
    """Hand-made per-seed APs: paired differences, the control rule (|mean| <= s.e. of
    source-only), the gap share, the drone target and the GT-per-bin check."""
    so = [10.0, 12.0, 14.0]  # s.e. of the mean: 2 / sqrt(3) = 1.155
    acc = testbed.acceptance({
        "nusc_kitti": _res({"source_only": so, "source_cont": [11.0, 13.0, 15.0], "sn": [12.0, 13.0, 14.0],
                            "st3d": [16.0, 17.0, 21.0], "target_sup": [30.0, 32.0, 34.0]}),
        "vehicle_drone": _res({"source_only": so, "source_cont": [12.0, 14.0, 16.0], "st3d": [12.0, 15.0, 17.0]}),
    })
    c = {(x["transfer"], x["check"]): x for x in acc["checks"]}
    ctl = c[("nusc_kitti", "control − source-only")]
    assert ctl["value"]["mean"] == pytest.approx(1.0) and ctl["se_source_only"] == pytest.approx(2 / math.sqrt(3))
    assert ctl["met"] is True and c[("vehicle_drone", "control − source-only")]["met"] is False  # +2 > 1.155
    assert c[("nusc_kitti", "SN − source-only")]["value"]["mean"] == pytest.approx(1.0)
    st = c[("nusc_kitti", "ST3D − source-only")]
    assert st["value"]["mean"] == pytest.approx(6.0) and st["met"] is True
    assert st["value"]["se"] == pytest.approx(np.std([6, 5, 7], ddof=1) / math.sqrt(3))
    share = c[("nusc_kitti", "ST3D share of the source-only → target-supervised gap")]
    assert share["value"]["mean"] == pytest.approx(6.0 / 20.0) and share["met"] is False
    dr = c[("vehicle_drone", "ST3D − source-only")]
    assert dr["value"]["mean"] == pytest.approx(8 / 3) and dr["met"] is False  # target +3
    assert c[("nusc_kitti", "GT per point-support bin of the target test")]["met"] is False  # 99 < 100
    md = testbed.format_acceptance(acc, {"nusc_kitti": "N → K"})
    assert "| N → K | ST3D − source-only | +6.00 ± 0.58 | ≥ +5 | **yes** |" in md
    # Waymo -> KITTI is size-shifted too: the same SN, ST3D (ROS) and gap-share rules, not the drone's
    acc = testbed.acceptance({"waymo_kitti": _res({"source_only": so, "sn": [9.0, 12.0, 14.0], "st3d_ros": [14.0, 16.0, 18.0],
                                                   "st3d": [10.0, 12.0, 15.0], "target_sup": [20.0, 22.0, 24.0]})})
    w = {x["check"]: x for x in acc["checks"]}
    assert w["SN − source-only"]["met"] is False  # -1/3
    assert w["ST3D (ROS pre-training) − source-only"]["value"]["mean"] == pytest.approx(4.0)
    assert w["ST3D (ROS pre-training) − source-only"]["met"] is False and w["ST3D (ROS pre-training) − source-only"]["target"] == "≥ +5"
    sh = w["ST3D (ROS pre-training) share of the source-only → target-supervised gap"]
    assert sh["value"]["mean"] == pytest.approx(0.4) and sh["met"] is True


class _Captured(Exception):
    pass


def test_source_epochs_flag_reaches_config_and_cache_key(monkeypatch, capsys):
    """``--source-epochs N`` replaces only the source epochs of testbed_config() in the run the
    testbed trains with, and so changes the source-model cache key (another schedule is a new model,
    never the cached default one); 0, -3 or a non-int stop the CLI before any training, naming the flag."""
    seen = []

    def fake_run_testbed(transfers, run, **kw):
        seen.append(run)
        raise _Captured

    monkeypatch.setattr(testbed, "run_testbed", fake_run_testbed)
    base = testbed.testbed_config()
    n = base.source_epochs + 7  # not the default, whatever the default is
    threads = torch.get_num_threads()
    try:
        with pytest.raises(_Captured):
            testbed.main(["--transfers", "vehicle_drone", "--source-epochs", str(n), "--cache", "none"])
    finally:
        # main() is a process entry point: it sets the thread count and flush-to-zero for the whole
        # process, and flush-to-zero breaks hypothesis' float strategies in every later test
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    (run,) = seen
    assert run == base.replace(source_epochs=n)
    spec = source.SourceSpec("source")
    kn, k0 = source.cache_key(spec, 0, run, "a", "b", "c"), source.cache_key(spec, 0, base, "a", "b", "c")
    assert kn["run"]["source_epochs"] == n and source._key_hash(kn) != source._key_hash(k0)
    for bad in ("0", "-3", "4.5", "many"):
        with pytest.raises(SystemExit):
            testbed.main(["--source-epochs", bad])
        assert "--source-epochs: expected an int >= 1" in capsys.readouterr().err
    assert np.finfo(np.float32).smallest_subnormal * np.float32(2) > 0  # flush-to-zero is off again
    assert len(seen) == 1


def test_acceptance_checks_st3d_with_ros_pretraining_on_nusc_kitti():
    """When the ``st3d_ros`` row ran, the nuScenes -> KITTI target check and the gap share read it
    (ST3D's own recipe, D-22.22) and plain ST3D is reported, not checked; the drone keeps plain ST3D."""
    so = [10.0, 12.0, 14.0]
    acc = testbed.acceptance({
        "nusc_kitti": _res({"source_only": so, "st3d": [11.0, 12.0, 15.0], "st3d_ros": [17.0, 18.0, 22.0],
                            "target_sup": [30.0, 32.0, 34.0]}),
        "vehicle_drone": _res({"source_only": so, "st3d": [14.0, 15.0, 17.0], "st3d_ros": [0.0, 0.0, 0.0]}),
    })
    c = {(x["transfer"], x["check"]): x for x in acc["checks"]}
    ros = c[("nusc_kitti", "ST3D (ROS pre-training) − source-only")]
    assert ros["value"]["mean"] == pytest.approx(7.0) and ros["met"] is True and ros["target"] == "≥ +5"
    share = c[("nusc_kitti", "ST3D (ROS pre-training) share of the source-only → target-supervised gap")]
    assert share["value"]["mean"] == pytest.approx(7.0 / 20.0) and share["met"] is False
    plain = c[("nusc_kitti", "ST3D (no ROS pre-training) − source-only")]
    assert plain["value"]["mean"] == pytest.approx(2.0 / 3.0) and plain["met"] is None
    assert ("nusc_kitti", "ST3D − source-only") not in c
    dr = c[("vehicle_drone", "ST3D − source-only")]
    assert dr["value"]["mean"] == pytest.approx(10 / 3) and dr["met"] is True
    assert "st3d_ros" in testbed.TRANSFERS["nusc_kitti"]["arms"]


class _StopAtSecondArm(Exception):
    pass


@pytest.mark.slow
def test_ts_arm_from_the_sn_model_repairs_with_the_sn_memory(monkeypatch, tmp_path):
    """D-22.22: a TS arm that starts from the SN model gets a memory built from the SN'd source cars
    (every entry's box the raw one plus the SN residual), a TS arm from the ROS model the raw memory."""
    from experiments.selftrain import ablation as abl
    from experiments.selftrain.objscale import size_shifted_worlds
    from experiments.selftrain.refresh import ALL_ARMS

    seen = {}

    class FakeRefresher:
        epochs, history, reliability = (), [], None

        def __init__(self, arm, tgt_train, memory, run, repair_cfg, cmlr, log, **kw):
            seen[arm.key] = memory
            if len(seen) == 3:
                raise _StopAtSecondArm

    monkeypatch.setattr(abl, "Refresher", FakeRefresher)
    monkeypatch.setattr(abl, "train_epochs", lambda *a, **k: None)  # the arms' self-training only
    src_w, tgt_w, res = size_shifted_worlds("field", "nuscenes_hdl32", "kitti_hdl64")
    runs = [(k, ALL_ARMS[k], simfuse.CMLRConfig()) for k in ("st3d_ros_ts", "st3d_sn_ts_cmlr", "st3d_ros_ts_cmlr_tm")]
    run = testbed.testbed_tiny_config().replace(seeds=(0,))
    with pytest.raises(_StopAtSecondArm):
        abl.run_ablation("nuscenes_hdl32", "kitti_hdl64", run, out_dir=tmp_path, runs=runs, target_sup=False,
                         world="field", source_world=src_w, target_world=tgt_w, size_res=list(res), cache_dir=None,
                         log=lambda m: None)
    raw, sn = np.asarray(seen["st3d_ros_ts"].boxes), np.asarray(seen["st3d_sn_ts_cmlr"].boxes)
    assert raw.shape == sn.shape and raw.shape[0] > 0
    np.testing.assert_allclose(sn[:, 3:6], raw[:, 3:6] + np.asarray(res), atol=1e-5)
    assert seen["st3d_sn_ts_cmlr"].calibration is not None  # calibrated on the SN'd source frames
    assert ALL_ARMS["st3d_ros_ts"].init == "ros" and ALL_ARMS["st3d_sn_ts_cmlr"].init == "sn"
    # memory="teacher" (D-22.24): a factory that SNs the source cars to the mean size of the pseudo boxes
    factory = seen["st3d_ros_ts_cmlr_tm"]
    assert callable(factory)
    pseudo = np.array([[0, 0, 0, 4.0, 1.7, 1.5, 0], [5, 0, 0, 3.6, 1.5, 1.4, 0]])
    tm = factory(pseudo)
    got = np.asarray(tm.boxes)[:, 3:6] - raw[:, 3:6]
    np.testing.assert_allclose(got, np.broadcast_to(got[0], got.shape), atol=1e-5)  # one residual for every car
    # = mean pseudo size - mean size of the source-train GT (the memory holds those with points: close to it)
    np.testing.assert_allclose(pseudo[:, 3:6].mean(0) - got[0], raw[:, 3:6].mean(0), atol=0.05)
    assert tm.calibration is not None
    from experiments.selftrain.refresh import Arm
    with pytest.raises(ValueError, match="memory"):
        Arm("x", "x", st3d=True, ts=False, memory="sn")
    with pytest.raises(ValueError, match="memory"):
        Arm("x", "x", st3d=True, ts=True, memory="teachers")


def test_refresh_breakdown_by_point_support():
    """The Refresher's per-refresh ``by_support`` (issue 22 item 3) on a hand-made scene: which GT
    cars a positive / only an ignored box hits, the replaced share, IoU before -> after and the
    inserted over recorded points, per support bin."""
    from types import SimpleNamespace

    from simfuse.metrics import match_to_gt

    from experiments.selftrain.refresh import _BySupport

    gt = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0]], float)
    scene = SimpleNamespace(boxes=gt, num_points=np.array([5, 20, 100]))
    pos = np.array([[0.2, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0], [40, 0, 0, 4, 2, 1.5, 0]], float)
    ign = np.array([[10, 0, 0, 4, 2, 1.5, 0]], float)
    m = match_to_gt(pos, gt)
    before = m.iou
    after = np.array([0.95, before[1], 0.0])
    simulated = np.array([True, False, False])
    edit = SimpleNamespace(n_objects=1, rows=np.array([0]), offsets=np.array([0, 12]))
    b = _BySupport()
    b.add(scene, m, before, after, simulated, edit, ign)
    s = b.summary()
    assert set(s) == {"0-15", "16-30", ">=31"}
    assert s["0-15"]["n_gt"] == 1 and s["0-15"]["gt_with_positive"] == 100.0 and s["0-15"]["n_positive"] == 1
    assert s["0-15"]["replaced"] == 100.0 and s["0-15"]["inserted_over_recorded"] == pytest.approx(12 / 5)
    assert s["0-15"]["replaced_iou_before"] == pytest.approx(before[0]) and s["0-15"]["replaced_iou_after"] == 0.95
    assert s["16-30"]["gt_with_positive"] == 0.0 and s["16-30"]["gt_ignored_only"] == 100.0
    assert s["16-30"]["n_positive"] == 0 and s["16-30"]["replaced"] is None
    assert s[">=31"]["n_positive"] == 1 and s[">=31"]["replaced"] == 0.0 and s[">=31"]["replaced_iou_after"] is None


def test_cap_inserted_keeps_at_most_the_recorded_points():
    """``cap_inserted`` (the density-capped arm, D-22.26): each object keeps a subset of its own
    inserted points, at most the raw points in its pseudo box and at least one; others untouched."""
    import simfuse
    from experiments.selftrain.refresh import ALL_ARMS, Arm, cap_inserted

    box = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0], [20, 0, 0, 4, 2, 1.5, 0]], float)
    raw = np.float32([[0, 0, 0, 1], [0.5, 0, 0, 1], [1, 0, 0, 1], [10, 0, 0, 1]] + [[50, 0, 0, 1]])  # 3 / 1 / 0 in the boxes
    ins = np.float32([[0.1 * k, 0, 0, 0] for k in range(8)] + [[10 + 0.1 * k, 0, 0, 0] for k in range(1)]
                     + [[20 + 0.1 * k, 0, 0, 0] for k in range(4)])
    edit = simfuse.ScanEdit(np.array([0, 1, 2]), box, box, np.ones(3, np.int64), np.zeros(3, np.int64), ins,
                            np.array([0, 8, 9, 13]))
    recorded = simfuse.points_in_boxes_mask(raw, box).sum(1)  # what the Refresher passes: the positives' counts
    assert recorded.tolist() == [3, 1, 0]
    out = cap_inserted(edit, recorded, np.random.default_rng(0))
    assert np.diff(out.offsets).tolist() == [3, 1, 1]
    for e in range(3):
        got = out.points[out.offsets[e]:out.offsets[e + 1]]
        mine = ins[edit.offsets[e]:edit.offsets[e + 1]]
        assert all((g == mine).all(1).any() for g in got)  # a subset of its own points
    assert ALL_ARMS["st3d_ros_ts_cmlr_tm_cap"].cap_density
    with pytest.raises(ValueError, match="cap_density"):
        Arm("x", "x", st3d=True, cap_density=True)


def test_pairs_paired_differences_and_sparse_recall():
    """experiments.selftrain.pairs: per-seed AP and <= 30-point recall differences against a base row."""
    from experiments.selftrain import pairs

    def row(ap, rec):
        bins = {"0-15": {"n_gt": 10, "n_recalled": rec[0]}, "16-30": {"n_gt": 10, "n_recalled": rec[1]},
                ">=31": {"n_gt": 10, "n_recalled": 9}}
        return {"ap": {k: ap for k in pairs.KEYS}, "recall@0.5": bins, "recall@0.7": bins}

    ps = {"base": [row(10.0, (1, 5)), row(12.0, (2, 6))], "arm": [row(13.0, (1, 7)), row(14.0, (2, 8))]}
    assert pairs.sparse_recall(ps["base"][0], "recall@0.5") == pytest.approx(30.0)
    d = pairs.pair_rows(ps, "base", ["arm"])["arm"]
    assert d["3d@0.7"]["mean"] == pytest.approx(2.5) and d["3d@0.7"]["se"] == pytest.approx(0.5)
    assert d["sparse recall@0.5"]["mean"] == pytest.approx(10.0)
    with pytest.raises(ValueError, match="not in the runs"):
        pairs.pair_rows(ps, "base", ["typo"])


def test_library_cap_arm_repairs_with_resample_cap():
    """``st3d_ros_ts_cmlr_tm_capl`` (D-22.29): the Refresher repairs with the arm's repair plus
    ``Resample(cap=1.0)`` (the library option, not cap_inserted); a repair without resampling is refused."""
    from experiments.selftrain.refresh import ALL_ARMS, Arm, Refresher

    arm = ALL_ARMS["st3d_ros_ts_cmlr_tm_capl"]
    assert arm.resample_cap == 1.0 and not arm.cap_density
    r = Refresher(arm, [], lambda b: None, tiny_config(), simfuse.RepairConfig(), log=lambda m: None)
    assert r.repair_cfg.resample == simfuse.simulation.Resample(cap=1.0)
    assert r.repair_cfg.gate == simfuse.RepairConfig().gate
    with pytest.raises(ValueError, match="repair_cfg"):
        Refresher(arm, [], lambda b: None, tiny_config(), simfuse.RepairConfig.paper(), log=lambda m: None)
    with pytest.raises(ValueError, match="resample_cap"):
        Arm("x", "x", st3d=True, ts=True, cap_density=True, resample_cap=1.0)


def test_sensor_frame_transfers_pass_tilted_sensors_and_the_drone_rule(monkeypatch):
    """The ``*_sf`` transfers hand ``run_ablation`` both presets with ``frame="sensor"`` (and a
    checkpoint tag of their own, so that they never overwrite the level transfer's files); the
    drone's ST3D target (+3) applies in both frames, the quadruped's ST3D row is reported only."""
    seen = []

    def fake(source, target, run, **kw):
        seen.append((source, target, kw["ckpt_tag"]))
        raise _Captured

    monkeypatch.setattr(testbed, "run_ablation", fake)
    for t, frame, tag in (("vehicle_drone_sf", "sensor", "-sf"), ("vehicle_quadruped_sf", "sensor", "-sf"),
                          ("vehicle_drone", None, "")):
        with pytest.raises(_Captured):
            testbed.run_testbed([t], testbed.testbed_tiny_config(), out_dir=Path("unused"), cache_dir=None,
                                log=lambda m: None)
        src, tgt, got = seen[-1]
        if frame is None:
            assert (src, tgt) == ("vehicle", "drone_pi3det") and got == ""
        else:
            assert src.frame == tgt.frame == frame and got == tag
            assert (src.name, tgt.name) == ("vehicle", testbed.TRANSFERS[t]["target"])
    so = [10.0, 12.0, 14.0]
    acc = testbed.acceptance({"vehicle_drone_sf": _res({"source_only": so, "st3d": [14.0, 15.0, 17.0]}),
                              "vehicle_quadruped_sf": _res({"source_only": so, "st3d": [14.0, 15.0, 17.0]})})
    c = {(x["transfer"], x["check"]): x for x in acc["checks"]}
    assert c[("vehicle_drone_sf", "ST3D − source-only")]["met"] is True
    q = c[("vehicle_quadruped_sf", "ST3D − source-only")]
    assert q["met"] is None and q["target"] == "(reported)" and q["value"]["mean"] == pytest.approx(10 / 3)


def test_no_registration_arms_turn_only_the_gate_registration_off():
    """``*_nr`` arms (D-22.32): the Refresher repairs with the arm's verified repair, its gate's
    ``register`` False and nothing else changed; a paper repair (no registration to turn off) and a
    non-TS arm are refused."""
    from experiments.selftrain.refresh import ALL_ARMS, Arm, Refresher

    base = simfuse.RepairConfig.verified(gate=simfuse.gate.VerifiedGate(thresholds="calibration"))
    for key in ("st3d_ts_cmlr_nr", "st3d_ros_ts_cmlr_tm_nr"):
        arm = ALL_ARMS[key]
        r = Refresher(arm, [], lambda b: None, tiny_config(), base, log=lambda m: None)
        assert r.repair_cfg.gate.register is False and base.gate.register is True
        assert dataclasses.replace(r.repair_cfg.gate, register=True) == base.gate
        assert r.repair_cfg.simulation == base.simulation and r.repair_cfg.resample == base.resample
        with pytest.raises(ValueError, match="registration off"):
            Refresher(arm, [], lambda b: None, tiny_config(), simfuse.RepairConfig.paper(), log=lambda m: None)
    kept = Refresher(ALL_ARMS["st3d_ts_cmlr"], [], None, tiny_config(), base, log=lambda m: None)
    assert kept.repair_cfg.gate.register is True
    with pytest.raises(ValueError, match="register: only a TS arm"):
        Arm("x", "x", st3d=True, register=False)


def test_diag_repair_variants_switch_off_one_part_each():
    """``diag_repair`` (D-22.32): ``default`` is the verified arm's repair (``repair_modes``); each
    other variant differs from it only in the registration and / or the replacement size rule."""
    from experiments.selftrain import diag_repair, repair_modes

    default = diag_repair.variant_config("default")
    assert default == repair_modes.repair_config("verified", "vehicle", "drone_pi3det")
    want = {"no_register": (False, "mean"), "dims_pseudo": (True, "pseudo"), "pseudo_box": (False, "pseudo")}
    for name, (register, dims) in want.items():
        cfg = diag_repair.variant_config(name)
        assert (cfg.gate.register, cfg.simulation.box_dims) == (register, dims)
        back = dataclasses.replace(cfg, gate=dataclasses.replace(cfg.gate, register=True),
                                   simulation=dataclasses.replace(cfg.simulation, box_dims="mean"))
        assert back == default
    assert set(diag_repair.VARIANTS) == {"default", *want}


def test_clear_replacement_arms_add_only_the_clearing():
    """``*_cr`` arms (D-22.33): the arm's repair plus ``ClearReplacement()`` and nothing else; the
    Refresher's edits then carry the cleared regions."""
    from experiments.selftrain.refresh import ALL_ARMS, Arm, Refresher

    base = simfuse.RepairConfig.verified(gate=simfuse.gate.VerifiedGate(thresholds="calibration"))
    for key in ("st3d_ts_cmlr_cr", "st3d_ros_ts_cmlr_tm_cr"):
        r = Refresher(ALL_ARMS[key], [], lambda b: None, tiny_config(), base, log=lambda m: None)
        assert r.repair_cfg.clear_replacement == simfuse.repair.ClearReplacement()
        assert dataclasses.replace(r.repair_cfg, clear_replacement=None) == base
    assert Refresher(ALL_ARMS["st3d_ts_cmlr"], [], None, tiny_config(), base,
                     log=lambda m: None).repair_cfg.clear_replacement is None
    with pytest.raises(ValueError, match="clear_replacement: only a TS arm"):
        Arm("x", "x", st3d=True, clear_replacement=True)


def test_diag_repair_outside_label_counts_car_points_the_label_misses():
    """``diag_repair._outside_label``: of the points in the car's region (GT box grown 0.1 m, above
    its bottom + 0.2 m: ground left out), those outside the label box; hand case."""
    from experiments.selftrain.diag_repair import _outside_label

    car = np.array([[10.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0]])  # bottom at z = 0
    pts = np.array([[9.0, 0.0, 1.0, 0], [11.9, 0.0, 1.0, 0], [12.05, 0.0, 1.0, 0],  # in the car's region
                    [10.0, 0.0, 0.1, 0],                                          # ground: not counted
                    [14.0, 0.0, 1.0, 0]], np.float32)                             # outside the region
    label = car.copy()
    label[0, 0] = 9.5  # shifted back 0.5 m: the front two region points fall outside it
    np.testing.assert_array_equal(_outside_label(pts, car, label), [[2, 3]])
    np.testing.assert_array_equal(_outside_label(pts, car, car), [[1, 3]])  # 12.05 is in the 0.1 m margin
