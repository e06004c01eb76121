"""simfuse.integrations.mmdet3d: conversions, refresh files, the pipeline transform, the loss
recipe, and the refresh hook driven by a real ``mmengine.runner.Runner``.

mmdet3d is not installed: samples are plain dicts shaped like mmdet3d's pipeline ``results``
(numpy points and bottom-centre boxes, 0-based labels) and the tiny model returns
``pred_instances_3d`` in mmengine ``InstanceData`` as ``Det3DDataSample`` does. mmengine itself is
the real package.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("mmengine", reason="the mmdet3d adapter needs mmengine (test extra)")

from mmengine.dataset import Compose, pseudo_collate  # noqa: E402
from mmengine.runner import Runner  # noqa: E402

import simfuse.integrations.mmdet3d as sm  # noqa: E402
from simfuse.boxes import boxes_from_bottom_center, boxes_to_bottom_center  # noqa: E402
from simfuse.cmlr import CMLRConfig  # noqa: E402
from simfuse.repair.edit_store import EditStoreError  # noqa: E402
from simfuse.repair import apply_edit  # noqa: E402

from .helpers_mmdet3d import PAPER, SAMPLES, TargetDataset, TinyDetector, _load_points_from  # noqa: E402


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def world(mmdet3d_world):
    return mmdet3d_world


# ------------------------------------------------------------------------------ conversions
def test_frame_from_predictions_converts_at_the_edge(world):
    b, s, lab = world["teacher"][0]
    pts = np.load(world["scans"] / "0.npy")
    f = sm.frame_from_predictions(0, torch.from_numpy(pts), torch.from_numpy(b), s, torch.from_numpy(lab))
    assert f.frame_id == "0"
    np.testing.assert_allclose(f.boxes, boxes_from_bottom_center(b.astype(np.float64)))
    np.testing.assert_allclose(f.boxes[:, 2], b[:, 2] + b[:, 5] / 2, atol=1e-6)   # centre = bottom + dz/2
    np.testing.assert_array_equal(f.labels, lab + 1)                             # 0-based -> >= 1
    nine = np.c_[b, np.ones((3, 2), np.float32)]                                  # nuScenes velocity dropped
    np.testing.assert_allclose(sm.frame_from_predictions(0, pts, nine, s, lab).boxes, f.boxes)
    back, lab0 = sm.labels_to_mmdet3d(f.boxes, f.labels)
    np.testing.assert_allclose(back, b, atol=1e-6)
    np.testing.assert_array_equal(lab0, lab)


def test_conversion_errors(world):
    b, s, lab = world["teacher"][0]
    pts = np.load(world["scans"] / "0.npy")
    with pytest.raises(ValueError, match=r"bboxes_3d: expected shape \(M, 7\) or \(M, 9\)"):
        sm.frame_from_predictions(0, pts, b[:, :6], s, lab)
    with pytest.raises(ValueError, match="labels_3d: expected 0-based class indices >= 0"):
        sm.frame_from_predictions(0, pts, b, s, lab - 1)
    with pytest.raises(ValueError, match=r"scores_3d: expected values in \[0, 1\]"):
        sm.frame_from_predictions(0, pts, b, s + 1, lab)
    with pytest.raises(ValueError, match=r"scores_3d: expected shape \(3,\)"):
        sm.frame_from_predictions(0, pts, b, s[:2], lab)
    with pytest.raises(ValueError, match="labels: expected simfuse labels >= 1"):
        sm.labels_to_mmdet3d(boxes_from_bottom_center(b.astype(np.float64)), lab)


# ------------------------------------------------------------------------------ refresh + transform
@pytest.fixture(scope="module")
def refreshed(world):
    out = world["root"] / "refresh_unit"
    res = sm.repair_predictions(world["teacher"], _load_points_from(world["scans"]), world["memory_dir"], epoch=4,
                                out_dir=out, score_thr=0.1, config=PAPER)
    return out, res


def test_repair_predictions_files_and_labels(world, refreshed):
    out, res = refreshed
    assert {p.name for p in out.iterdir()} == {"simfuse_e4.npz", "simfuse_e4_labels.npz", sm.POINTER_NAME}
    assert json.loads((out / sm.POINTER_NAME).read_text())["epoch"] == 4
    assert list(res.store) == [str(i) for i in SAMPLES] and res.store.refresh_id == "e4"
    assert res.pseudo_labels["3"].boxes_3d.shape[0] == 2                       # score 0.05 < score_thr dropped
    n_sim = 0
    for i in SAMPLES:
        lab, e = res.pseudo_labels[str(i)], res.store[str(i)]
        b, s, _ = world["teacher"][i]
        keep = s >= 0.1
        np.testing.assert_array_equal(np.nonzero(lab.simulated)[0], e.rows)
        np.testing.assert_allclose(lab.boxes_3d[e.rows], boxes_to_bottom_center(e.boxes), atol=1e-5)  # bottom centre
        np.testing.assert_array_equal(e.clear_boxes, boxes_from_bottom_center(b[keep].astype(np.float64))[e.rows])
        np.testing.assert_array_equal(lab.labels_3d[e.rows], e.labels - 1)
        assert np.all(lab.scores_3d[lab.simulated] == 1.0)
        np.testing.assert_array_equal(lab.scores_3d[~lab.simulated], s[keep][~lab.simulated])
        np.testing.assert_array_equal(lab.boxes_3d[~lab.simulated], b[keep][~lab.simulated])
        n_sim += e.n_objects
    assert n_sim > 0
    state = sm.load_refresh(out)
    assert state.refresh_id == "e4" and list(state.labels) == list(res.pseudo_labels)
    for k, v in res.pseudo_labels.items():
        for x, y in zip(state.labels[k], v):
            np.testing.assert_array_equal(x, y)


class _Points:
    """Shaped like mmdet3d's LiDARPoints (``.tensor``, ``new_point``) — mmdet3d is not installed."""

    def __init__(self, tensor, points_dim=4):
        self.tensor, self.points_dim = torch.as_tensor(tensor), points_dim

    def new_point(self, data):
        return _Points(self.tensor.new_tensor(data), self.points_dim)


class _Boxes:
    """Shaped like LiDARInstance3DBoxes (``.tensor``, ``new_box``)."""

    def __init__(self, tensor):
        self.tensor = torch.as_tensor(tensor, dtype=torch.float32)

    def new_box(self, data):
        return _Boxes(self.tensor.new_tensor(data))


def test_transform_applies_refresh(world, refreshed):
    out, res = refreshed
    t = Compose([dict(type="ApplySimFuseEdits", refresh_dir=str(out), beta=0.8)]).transforms[0]   # via the registry
    assert isinstance(t, sm.ApplySimFuseEdits)
    for i in SAMPLES:
        raw = np.load(world["scans"] / f"{i}.npy")
        raw_copy = raw.copy()
        b = world["teacher"][i][0]
        r = t({"sample_idx": i, "points": raw, "gt_bboxes_3d": b, "gt_labels_3d": np.zeros(3, np.int64)})
        np.testing.assert_array_equal(raw, raw_copy)                              # caller's array untouched
        lab = res.pseudo_labels[str(i)]
        np.testing.assert_array_equal(r["points"], apply_edit(raw, res.store[str(i)]))
        np.testing.assert_array_equal(r["gt_bboxes_3d"], lab.boxes_3d)
        np.testing.assert_array_equal(r["gt_labels_3d"], lab.labels_3d)
        want = CMLRConfig(beta=0.8).weights(lab.scores_3d.astype(np.float64), simulated=lab.simulated)
        np.testing.assert_allclose(r[sm.GT_WEIGHTS_KEY], want, rtol=1e-6)
        assert np.all(r[sm.GT_WEIGHTS_KEY][lab.simulated] == 1.0) and r[sm.REFRESH_ID_KEY] == "e4"
        # LiDARPoints / LiDARInstance3DBoxes-like objects keep their kind (9-dim boxes: velocity padded)
        r2 = t({"sample_idx": i, "points": _Points(raw), "gt_bboxes_3d": _Boxes(np.zeros((3, 9)))})
        assert isinstance(r2["points"], _Points) and isinstance(r2["gt_bboxes_3d"], _Boxes)
        np.testing.assert_array_equal(r2["points"].tensor.numpy(), r["points"])
        assert r2["gt_bboxes_3d"].tensor.shape == (lab.boxes_3d.shape[0], 9)
        np.testing.assert_array_equal(r2["gt_bboxes_3d"].tensor[:, :7].numpy(), lab.boxes_3d)


def test_transform_errors_and_pass_through(world, refreshed, tmp_path):
    out, _ = refreshed
    t = sm.ApplySimFuseEdits(out)
    raw = np.load(world["scans"] / "0.npy")
    with pytest.raises(KeyError, match="sample '9' has no pseudo labels in refresh 'e4'"):
        t({"sample_idx": 9, "points": raw})
    keep = sm.ApplySimFuseEdits(out, on_missing="keep_gt")                      # asked for: own annotations
    kept = keep({"sample_idx": 9, "points": raw, "gt_bboxes_3d": np.zeros((2, 7))})
    assert kept[sm.REFRESH_ID_KEY] == "e4" and kept[sm.GT_WEIGHTS_KEY].tolist() == [1.0, 1.0]
    assert kept["gt_bboxes_3d"].shape == (2, 7)
    gone = sm.ApplySimFuseEdits(out, on_missing="empty")({"sample_idx": 9, "points": raw,
                                                          "gt_bboxes_3d": np.ones((2, 7)), "gt_labels_3d": [0, 0]})
    assert gone["gt_bboxes_3d"].shape == (0, 7) and gone["gt_labels_3d"].shape == (0,)
    assert gone[sm.GT_WEIGHTS_KEY].shape == (0,) and gone["points"] is raw
    with pytest.raises(ValueError, match="results\\['points'\\]: 5 columns, the refresh 'e4' was made on scans with 4"):
        t({"sample_idx": 0, "points": np.c_[raw, raw[:, :1]]})
    with pytest.raises(KeyError, match="results lacks \\['sample_idx'\\]"):
        t({"points": raw})
    empty = sm.ApplySimFuseEdits(tmp_path)                       # no pointer yet: target GT never passes by default
    with pytest.raises(RuntimeError, match="no refresh published in .* add SimFuseRefreshHook"):
        empty({"sample_idx": 0, "points": raw, "gt_bboxes_3d": np.zeros((3, 7))})
    # the asked-for policies run, with one warning per transform: without a hook no refresh ever comes
    with pytest.warns(RuntimeWarning, match=r"no refresh published .* before_refresh='keep_gt' .* on their own "
                                            r"annotations .* without that hook none ever will"):
        r = sm.ApplySimFuseEdits(tmp_path, before_refresh="keep_gt")({"sample_idx": 0, "points": raw,
                                                                       "gt_bboxes_3d": np.zeros((3, 7))})
    assert r["points"] is raw and r[sm.GT_WEIGHTS_KEY].tolist() == [1.0] * 3 and r[sm.REFRESH_ID_KEY] is None
    t_empty = sm.ApplySimFuseEdits(tmp_path, before_refresh="empty")
    with pytest.warns(RuntimeWarning, match=r"before_refresh='empty' trains target samples with no boxes"):
        r = t_empty({"sample_idx": 0, "points": raw, "gt_bboxes_3d": np.zeros((3, 7))})
    assert r["gt_bboxes_3d"].shape == (0, 7) and r[sm.GT_WEIGHTS_KEY].shape == (0,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                      # once per transform, not per sample
        t_empty({"sample_idx": 1, "points": raw, "gt_bboxes_3d": np.zeros((3, 7))})
    (tmp_path / sm.POINTER_NAME).write_text("{not json")
    with pytest.raises(EditStoreError, match="refresh pointer: .* is corrupt"):
        empty({"sample_idx": 0, "points": raw})
    with pytest.raises(ValueError, match="on_missing"):
        sm.ApplySimFuseEdits(out, on_missing="skip")
    with pytest.raises(ValueError, match="before_refresh: 'keep' is now 'keep_gt'"):
        sm.ApplySimFuseEdits(out, before_refresh="keep")
    with pytest.raises(ValueError, match=r"beta: expected a value in \[0, 1\]"):
        sm.ApplySimFuseEdits(out, beta=2.0)


def test_repair_predictions_bad_input_writes_nothing(world, tmp_path):
    lp = _load_points_from(world["scans"])
    bad = dict(world["teacher"])
    b, s, lab = bad[2]
    bad[2] = (b, s, lab.astype(np.float64) + 0.5)
    with pytest.raises(TypeError, match=r"predictions\[2\] labels_3d: expected integer values"):
        sm.repair_predictions(bad, lp, world["memory_dir"], epoch=0, out_dir=tmp_path, config=PAPER)
    def broken(i):
        if i == 2:
            raise OSError("disk gone")
        return lp(i)
    with pytest.raises(OSError, match="disk gone"):
        sm.repair_predictions(world["teacher"], broken, world["memory_dir"], epoch=0, out_dir=tmp_path, config=PAPER)
    assert list(tmp_path.iterdir()) == []                                          # nothing half-written
    empty = sm.repair_predictions({}, lp, world["memory_dir"], epoch=0, out_dir=tmp_path / "empty", config=PAPER)
    assert len(empty.store) == 0 and sm.load_refresh(tmp_path / "empty").labels == {}
    with pytest.raises(ValueError, match="score_thr: 1 per-class thresholds, predicted class 1"):
        t = dict(world["teacher"])
        t[0] = (t[0][0], t[0][1], np.array([0, 1, 0]))
        sm.repair_predictions(t, lp, world["memory_dir"], epoch=0, score_thr=[0.2], config=PAPER)


# ------------------------------------------------------------------------------ loss recipe
def test_rcnn_bbox_weights_reproduce_upstream_normalisation():
    g = torch.Generator().manual_seed(0)
    reg_masks, inds, ws = [], [], []
    for n_roi, n_pos, n_gt in ((8, 3, 2), (6, 0, 1), (5, 5, 4)):
        m = torch.zeros(n_roi, dtype=torch.long)
        m[:n_pos] = 1                                    # sampling results put positives first
        reg_masks.append(m)
        inds.append(torch.randint(0, n_gt, (n_pos,), generator=g))
        ws.append(torch.rand(n_gt, generator=g))
    # upstream (PartA2BboxHead.get_targets): bbox_weights = cat(reg_mask > 0).float(); /= clamp(sum, 1)
    upstream = torch.cat([(m > 0).float() for m in reg_masks], 0)
    upstream /= torch.clamp(upstream.sum(), min=1.0)
    ones = sm.rcnn_bbox_weights(reg_masks, inds, [torch.ones_like(w) for w in ws])
    assert torch.equal(ones, upstream)
    w = sm.rcnn_bbox_weights(reg_masks, inds, ws)
    loss = torch.rand(w.shape[0], 7, generator=g)
    per_roi_w = torch.zeros(w.shape[0])
    per_roi_w[torch.cat(reg_masks) > 0] = torch.cat([wb[i] for wb, i in zip(ws, inds)])
    want = (per_roi_w[:, None] * loss).sum() / torch.clamp(per_roi_w.sum(), min=1.0)     # method.md §4
    torch.testing.assert_close((w[:, None] * loss).sum(), want)
    with pytest.raises(ValueError, match=r"pos_assigned_gt_inds\[0\]: expected 3 entries"):
        sm.rcnn_bbox_weights(reg_masks, [inds[0][:2]] + inds[1:], ws)
    with pytest.raises(ValueError, match=r"expected gt rows in \[0, 2\)"):
        sm.rcnn_bbox_weights(reg_masks[0], inds[0] + 5, ws[0])


def test_anchor_bbox_weights_and_avg_factor():
    g = torch.Generator().manual_seed(1)
    n_anchor, code = 20, 7
    bbox_weights, targets_w, total_pos_upstream = [], [], 0
    for n_gt in (3, 2):
        pos_inds = torch.randperm(n_anchor, generator=g)[:5]
        gt_inds = torch.randint(0, n_gt, (5,), generator=g)
        gw = torch.rand(n_gt, generator=g)
        up = torch.zeros(n_anchor, code)
        up[pos_inds, :] = 1.0                                           # upstream anchor_target_single_assigner
        ours1 = torch.zeros(n_anchor, code)
        ours1[pos_inds, :] = sm.anchor_bbox_weights(torch.ones(5, code), gt_inds, torch.ones(n_gt))
        assert torch.equal(ours1, up)
        ours = torch.zeros(n_anchor, code)
        ours[pos_inds, :] = sm.anchor_bbox_weights(torch.ones(5, code), gt_inds, gw)
        torch.testing.assert_close(ours[pos_inds, 0], gw[gt_inds])
        bbox_weights.append(ours)
        targets_w.append(up)
        total_pos_upstream += max(5, 1)                                  # num_total_pos = sum max(num_pos, 1)
    assert float(sm.anchor_avg_factor(targets_w)) == total_pos_upstream   # unit weights: upstream's avg_factor
    loss = torch.rand(2 * n_anchor, code, generator=g)
    w = torch.cat(bbox_weights)
    got = (loss * w).sum() / sm.anchor_avg_factor(bbox_weights)          # mmdet weighted loss with avg_factor
    torch.testing.assert_close(got, (loss * w).sum() / torch.clamp(w[:, 0].sum(), min=1.0))
    assert float(sm.anchor_avg_factor(torch.zeros(4, code))) == 1.0
    with pytest.raises(ValueError, match=r"pos_assigned_gt_inds: expected shape \(5,\)"):
        sm.anchor_bbox_weights(torch.ones(5, code), torch.zeros(4, dtype=torch.long), torch.ones(2))
    with pytest.raises(ValueError, match="gt_weights: expected finite values >= 0"):
        sm.anchor_bbox_weights(torch.ones(1, code), torch.zeros(1, dtype=torch.long), torch.tensor([-1.0]))


# ------------------------------------------------------------------------------ hook + Runner
@pytest.mark.slow
def test_hook_refreshes_on_schedule_with_real_runner(world, tmp_path):
    out = tmp_path / "simfuse"
    lp = _load_points_from(world["scans"])
    # a stale refresh of an earlier run in the same directory must not be applied at epoch 0
    sm.repair_predictions(world["teacher"], lp, world["memory_dir"], epoch=5, out_dir=out, config=PAPER)
    train = TargetDataset(world["scans"], world["teacher"], [dict(type="ApplySimFuseEdits", refresh_dir=str(out),
                                                                   before_refresh="empty")])
    train_loader = torch.utils.data.DataLoader(train, batch_size=2, shuffle=False, num_workers=1,
                                               persistent_workers=True, collate_fn=pseudo_collate)
    target_loader = torch.utils.data.DataLoader(TargetDataset(world["scans"], world["teacher"]), batch_size=3,
                                                shuffle=False, collate_fn=pseudo_collate)
    model = TinyDetector()
    runner = Runner(model=model, work_dir=str(tmp_path / "work"), train_dataloader=train_loader,
                    train_cfg=dict(by_epoch=True, max_epochs=3),
                    optim_wrapper=dict(optimizer=dict(type="SGD", lr=0.01)),
                    default_hooks=dict(checkpoint=None),
                    custom_hooks=[dict(type="SimFuseRefreshHook", memory_dir=str(world["memory_dir"]), load_points=lp,
                                       out_dir=str(out), dataloader=target_loader, refresh_epochs=[1],
                                       score_thr=0.1, repair_config=PAPER)],
                    log_level="WARNING")
    runner.train()
    hook = next(h for h in runner.hooks if isinstance(h, sm.SimFuseRefreshHook))
    assert hook.refreshed == [(1, "e1")]
    assert json.loads((out / sm.POINTER_NAME).read_text())["refresh_id"] == "e1"
    state = sm.load_refresh(out)
    assert state.refresh_id == "e1" and (out / "simfuse_e1.npz").is_file()
    assert sum(e.n_objects for e in state.store.values()) > 0

    recs = model.records
    assert len(recs) == 3 * len(SAMPLES)
    epochs = [recs[k * len(SAMPLES):(k + 1) * len(SAMPLES)] for k in range(3)]
    for r in epochs[0]:                              # before the first refresh: no target boxes ("empty")
        assert r["refresh"] is None and r["boxes"].shape == (0, 7) and r["weights"].shape == (0,)
        np.testing.assert_array_equal(r["points"], lp(r["sample_idx"]))
    for ep in epochs[1:]:                                           # the refresh of epoch 1 is applied
        for r in ep:
            sid = str(r["sample_idx"])
            lab = state.labels[sid]
            assert r["refresh"] == "e1"
            np.testing.assert_array_equal(r["points"], apply_edit(lp(r["sample_idx"]), state.store[sid]))
            np.testing.assert_array_equal(r["boxes"], lab.boxes_3d)
            np.testing.assert_array_equal(r["labels"], lab.labels_3d)
            np.testing.assert_allclose(r["weights"], CMLRConfig().weights(lab.scores_3d.astype(np.float64),
                                                                          simulated=lab.simulated), rtol=1e-6)
    pids = [{r["pid"] for r in ep} for ep in epochs]
    assert all(len(p) == 1 for p in pids)
    assert pids[1] != pids[0]                  # the refresh restarted the persistent worker
    assert pids[2] == pids[1]                  # no refresh: the worker persisted
    assert pids[0] != {os.getpid()}


def test_hook_schedule_and_arguments(world, tmp_path):
    lp = _load_points_from(world["scans"])
    h = sm.SimFuseRefreshHook(str(world["memory_dir"]), lp, str(tmp_path), predict=lambda runner: {},
                              refresh_epochs=[0], refresh_interval=4)
    assert [e for e in range(13) if h.is_refresh_epoch(e)] == [0, 4, 8, 12]   # ST3D's rule
    with pytest.raises(ValueError, match="exactly one of predict"):
        sm.SimFuseRefreshHook(str(world["memory_dir"]), lp, str(tmp_path))
    with pytest.raises(ValueError, match="memory_dir: expected an existing memory directory"):
        sm.SimFuseRefreshHook(str(tmp_path / "nope"), lp, str(tmp_path), predict=lambda r: {})
    with pytest.raises(ValueError, match="load_points: cannot import 'nowhere_pkg:fn'"):
        sm.SimFuseRefreshHook(str(world["memory_dir"]), "nowhere_pkg:fn", str(tmp_path), predict=lambda r: {})
    assert sm.resolve_callable("os.path:join", "x") is os.path.join
    assert sm.resolve_callable("os.path.join", "x") is os.path.join


def test_processes_pass_through_same_refresh(world, refreshed, tmp_path, monkeypatch):
    """``repair_predictions(processes=2)`` and ``SimFuseRefreshHook(processes=2)`` fork two repair
    workers (seen by the spy) and publish the refresh of the serial ``refreshed`` run, bit for bit;
    bad values name the argument."""
    from types import SimpleNamespace as NS

    from .helpers import spy_process_pools

    _, want = refreshed
    lp = _load_points_from(world["scans"])

    def same(got):
        assert list(got.store) == list(want.store) and got.store.meta == want.store.meta
        assert sum(e.n_objects for e in want.store.values()) > 0
        for sid in want.store:
            for x, y in zip(got.store[sid], want.store[sid]):
                np.testing.assert_array_equal(x, y)
            for x, y in zip(got.pseudo_labels[sid], want.pseudo_labels[sid]):
                np.testing.assert_array_equal(x, y)

    pools = spy_process_pools(monkeypatch)
    same(sm.repair_predictions(world["teacher"], lp, world["memory_dir"], epoch=4, out_dir=tmp_path / "fn",
                               score_thr=0.1, config=PAPER, processes=2))
    assert pools == [2]
    hook = sm.SimFuseRefreshHook(str(world["memory_dir"]), lp, str(tmp_path / "hook"),
                                 predict=lambda runner: world["teacher"], refresh_epochs=[4], score_thr=0.1,
                                 repair_config=PAPER, reset_train_loader=False, processes=2)
    assert hook.processes == 2
    hook.before_train_epoch(NS(epoch=4, logger=NS(info=lambda msg: None)))
    assert pools == [2, 2] and hook.refreshed == [(4, "e4")]
    same(hook.last_refresh)
    with pytest.raises(ValueError, match=r"processes: expected an int >= 0, got -1"):
        sm.repair_predictions(world["teacher"], lp, world["memory_dir"], epoch=0, out_dir=tmp_path / "bad",
                              config=PAPER, processes=-1)
    with pytest.raises(ValueError, match=r"processes: expected an int >= 0, got -1"):
        sm.SimFuseRefreshHook(str(world["memory_dir"]), lp, str(tmp_path), predict=lambda r: {}, processes=-1)
    with pytest.raises(TypeError, match=r"processes: expected an int"):
        sm.SimFuseRefreshHook(str(world["memory_dir"]), lp, str(tmp_path), predict=lambda r: {}, processes=1.0)
    assert not (tmp_path / "bad").exists()


def test_import_pulls_in_no_detection_framework():
    code = ("import sys, importlib, simfuse, simfuse.repair.distributed; "
            "assert 'mmengine' not in sys.modules, 'the core imported mmengine'; "
            "import simfuse.integrations.mmdet3d as m; "
            "bad = [k for k in sys.modules if k.split('.')[0] in ('mmdet3d', 'mmcv', 'mmdet', 'pcdet')]; "
            "assert not bad, bad; "
            "importlib.reload(m)")  # re-registration must not fail
    subprocess.run([sys.executable, "-c", code], check=True)
