"""simfuse.integrations.openpcdet: ST3D records, refresh -> save -> load -> apply -> weights, loss hooks.

No pcdet is installed: the tests build the real on-disk formats (KITTI velodyne bins, ST3D's
``ps_label_e{E}.pkl``) from synthetic scenes and write OpenPCDet's formulas out as references.
"""

from __future__ import annotations

import pickle
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

import simfuse.integrations.openpcdet as sp
from simfuse.cmlr import CMLRConfig, cmlr_weights
from simfuse.repair.edit_store import EditStoreError
from simfuse.io import instances_from_scenes, write_kitti_dataset
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.repair import RepairConfig, ScanEdit, apply_edit
from simfuse.synthetic import emulate_teacher, generate_scene

SCORE_THRESH, NEG_THRESH = 0.45, 0.1

# the paper gate: the memory below sets its delta thresholds and is not calibrated (D-11.18)
PAPER = RepairConfig.paper()


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Drone target scans on disk as KITTI velodyne bins + ST3D ps_label_e0.pkl; vehicle memory."""
    root = tmp_path_factory.mktemp("st3d")
    target = [generate_scene("drone", s) for s in range(3)]
    base = write_kitti_dataset(target, root / "kitti")
    ps = {}
    for i, scene in enumerate(target):
        gb = emulate_teacher(scene, seed=i).as_st3d_gt_boxes()
        gb = gb[gb[:, 8] >= NEG_THRESH]                    # ST3D drops score < NEG_THRESH
        ign = gb[:, 8] < SCORE_THRESH
        gb[ign, 7] = -gb[ign, 7]                           # ... and negates the label of the rest below SCORE_THRESH
        ps[f"{i:06d}"] = {"gt_boxes": gb, "cls_scores": None, "iou_scores": gb[:, 8].copy(),
                          "memory_counter": np.zeros(gb.shape[0])}
    ps_dir = root / "ps_label"
    ps_dir.mkdir()
    with open(ps_dir / "ps_label_e0.pkl", "wb") as f:       # exactly what ST3D's gather_and_dump writes
        pickle.dump(ps, f)
    source = [generate_scene("vehicle", s) for s in range(10, 14)]
    memory = ObjectMemory.build(instances_from_scenes(source), config=MemoryConfig(index="exact"), progress=False)
    memory = memory.with_config(delta_1=0.98, delta_n=0.95)  # low enough to accept most, not all

    def load_points(fid):                                   # KittiDataset.get_lidar
        return np.fromfile(base / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)

    return {"root": root, "ps_dir": ps_dir, "memory": memory, "load_points": load_points}


def _data_dict(world, ps, fid):
    """input_dict as KittiDataset.__getitem__ + DatasetTemplate.fill_pseudo_labels build it."""
    gb = ps[fid]["gt_boxes"]
    return {"frame_id": fid, "points": world["load_points"](fid), "gt_boxes": gb[:, :7], "gt_classes": gb[:, 7],
            "gt_scores": gb[:, 8], "gt_names": np.array(["Car"] * gb.shape[0])}


@pytest.fixture(scope="module")
def refreshed(world):
    ps = sp.read_pseudo_labels(world["ps_dir"] / "ps_label_e0.pkl")
    res = sp.repair_pseudo_labels(ps, world["load_points"], world["memory"], epoch=0, out_dir=world["ps_dir"],
                                  progress=False, config=PAPER)
    return ps, res


# ------------------------------------------------------------------------------ refresh
def test_repair_record_and_store(world, refreshed):
    ps, res = refreshed
    assert (world["ps_dir"] / "simfuse_e0.npz").is_file()
    assert res.store.refresh_id == "e0" and res.store.meta["adapter"] == "openpcdet"
    n_sim = n_rej = 0
    for fid, rec in ps.items():
        new = res.pseudo_labels[fid]
        assert set(new) == set(sp.PS_KEYS)
        gb, nb = rec["gt_boxes"], new["gt_boxes"]
        assert nb.shape == gb.shape and nb.dtype == gb.dtype
        e = res.store[fid]
        neg = gb[:, 7] < 0
        assert neg.any()
        assert not np.isin(e.rows, np.nonzero(neg)[0]).any()          # ignored rows never repaired
        np.testing.assert_array_equal(nb[neg], gb[neg])
        np.testing.assert_array_equal(e.clear_boxes, gb[e.rows, :7].astype(np.float64))  # rows index the record
        np.testing.assert_allclose(nb[e.rows, :7], e.boxes, rtol=0, atol=1e-5)
        assert np.all(nb[e.rows, 8] == 1.0) and np.all(nb[e.rows, 7] == e.labels)
        untouched = np.setdiff1d(np.arange(gb.shape[0]), e.rows)
        np.testing.assert_array_equal(nb[untouched], gb[untouched])
        np.testing.assert_array_equal(new["memory_counter"], rec["memory_counter"])
        n_sim += e.n_objects
        n_rej += int((gb[:, 7] > 0).sum()) - e.n_objects
    assert n_sim > 0 and n_rej > 0
    # the repaired dict is still a valid ST3D record set
    assert sp.check_pseudo_labels(res.pseudo_labels) == sp.check_pseudo_labels(ps)


# ------------------------------------------------------------------------------ end to end
def test_end_to_end_refresh_save_load_apply_weight(world, refreshed):
    ps, res = refreshed
    store = sp.load_edit_store(world["ps_dir"], 0, memory=world["memory"], pseudo_labels=ps)
    cfg = CMLRConfig(gamma=1.0, omega_min=0.1, beta=0.5)
    samples = []
    for fid in ps:
        dd = _data_dict(world, ps, fid)
        before = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in dd.items()}
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = sp.apply_edits(dd, store, weights_config=cfg, class_names=["Car"])
        for k, v in before.items():                                      # caller's dict and arrays untouched
            assert dd[k] is not None and np.array_equal(dd[k], v)
        assert sp.GT_WEIGHTS_KEY not in dd
        e = store[fid]
        np.testing.assert_array_equal(out["points"], apply_edit(dd["points"], e))
        np.testing.assert_allclose(out["gt_boxes"], res.pseudo_labels[fid]["gt_boxes"][:, :7], atol=1e-5)
        np.testing.assert_array_equal(out["gt_scores"], res.pseudo_labels[fid]["gt_boxes"][:, 8])
        sim = np.zeros(dd["gt_boxes"].shape[0], bool)
        sim[e.rows] = True
        np.testing.assert_allclose(out["gt_weights"], cmlr_weights(dd["gt_scores"], simulated=sim, gamma=1.0,
                                                                   omega_min=0.1, beta=0.5), rtol=1e-6)
        assert out["gt_weights"].dtype == np.float32 and np.all(out["gt_weights"][sim] == 1.0)
        assert out["gt_weights"].shape[0] == out["gt_boxes"].shape[0]
        # prepare_data: min-points filter, then range masking — each site masks gt_weights as well
        keep = np.ones(out["gt_boxes"].shape[0], bool)
        keep[::4] = False
        out.update(sp.mask_gt_weights(out, keep))
        out["gt_boxes"] = np.c_[out["gt_boxes"][keep], np.abs(out["gt_classes"][keep])]
        sp.check_gt_weights_aligned(out)
        samples.append(out)
    # collate_batch (gt_scores branch) and a tiny RPN + RCNN loss through the hooks
    gt_boxes = np.zeros((len(samples), max(len(s["gt_boxes"]) for s in samples), 8), np.float32)
    for k, s in enumerate(samples):
        gt_boxes[k, :len(s["gt_boxes"])] = s["gt_boxes"]
    gt_w = torch.from_numpy(sp.collate_gt_weights([s["gt_weights"] for s in samples]))
    assert gt_w.shape == gt_boxes.shape[:2]
    g = torch.from_numpy((gt_boxes[..., :7] != 0).any(-1).sum(1))
    torch.manual_seed(0)
    B, A, R = len(samples), 40, 16
    labels = torch.randint(-1, 2, (B, A))
    idx = torch.stack([torch.randint(0, int(g[b]), (A,)) for b in range(B)])
    idx = torch.where(labels > 0, idx, torch.full_like(idx, -1))
    box_preds = torch.zeros(B, A, 7, requires_grad=True)
    targets = torch.randn(B, A, 7)
    reg_w = sp.anchor_reg_weights(labels, idx, gt_w)
    loc = (torch.nn.functional.smooth_l1_loss(box_preds, targets, reduction="none") * reg_w[..., None]).sum() / B
    valid = torch.randint(0, 2, (B, R))
    assign = torch.stack([torch.randint(0, int(g[b]), (R,)) for b in range(B)])
    rcnn_reg = torch.zeros(B * R, 7, requires_grad=True)
    w_roi = sp.roi_reg_weights(valid, assign, gt_w)
    rcnn = (torch.nn.functional.smooth_l1_loss(rcnn_reg, torch.randn(B * R, 7), reduction="none")
            * w_roi.view(-1, 1)).sum()
    (loc + rcnn).backward()
    assert torch.isfinite(box_preds.grad).all() and torch.isfinite(rcnn_reg.grad).all()
    assert torch.all(box_preds.grad[labels <= 0] == 0) and torch.any(box_preds.grad[labels > 0] != 0)
    assert torch.all(rcnn_reg.grad[valid.view(-1) == 0] == 0)


def test_ensemble_rebuild_is_detected(world, refreshed):
    ps, res = refreshed
    store = res.store
    fid = max(store, key=lambda f: store[f].n_objects)
    e = store[fid]
    assert e.n_objects >= 2
    rec = ps[fid]
    n = rec["gt_boxes"].shape[0]
    rng = np.random.default_rng(0)
    perm = rng.permutation(n)                                  # the next refresh reorders the rows ...
    rebuilt = {k: (None if v is None else np.asarray(v)[perm].copy()) for k, v in rec.items()}
    changed_old_row = int(e.rows[0])
    new_pos = int(np.nonzero(perm == changed_old_row)[0][0])
    rebuilt["gt_boxes"][new_pos, 3] += 0.3                    # ... and a WEIGHTED ensemble blends one edited box
    ps2 = dict(ps)
    ps2[fid] = rebuilt
    dd = _data_dict(world, ps2, fid)
    with pytest.warns(sp.StaleEditWarning, match=rf"frame '{fid}': 1 of {e.n_objects} edited objects"):
        out = sp.apply_edits(dd, store)
    inv = np.argsort(perm)                                      # old row r is now at inv[r]
    moved = inv[e.rows[1:]]
    np.testing.assert_allclose(out["gt_boxes"][moved], e.boxes[1:], atol=1e-5)   # followed the moved boxes
    assert np.all(out["gt_weights"][moved] == 1.0) and np.all(out["gt_scores"][moved] == 1.0)
    np.testing.assert_array_equal(out["gt_boxes"][new_pos], dd["gt_boxes"][new_pos])  # stale row left raw
    assert out["gt_weights"][new_pos] == pytest.approx(float(cmlr_weights(dd["gt_scores"][new_pos:new_pos + 1])[0]))
    sub = ScanEdit(e.rows[1:], e.clear_boxes[1:], e.boxes[1:], e.labels[1:], e.memory_index[1:],
                   e.points[e.offsets[1]:], e.offsets[1:] - e.offsets[1])
    np.testing.assert_array_equal(out["points"], apply_edit(dd["points"], sub))  # stale object's points not touched
    with pytest.raises(sp.StaleEditError, match="refusing"):
        sp.apply_edits(dd, store, on_mismatch="raise")
    # the file-level checks: another refresh's records, another refresh id, another memory
    with pytest.raises(EditStoreError, match="made from other pseudo labels"):
        sp.load_edit_store(world["ps_dir"], 0, pseudo_labels=ps2)
    with pytest.raises(EditStoreError, match="not found"):
        sp.load_edit_store(world["ps_dir"], 4)
    path4 = store.save(world["root"] / "other" / "simfuse_e4.npz")
    with pytest.raises(EditStoreError, match=r"from refresh 'e0', expected 'e4'"):
        sp.load_edit_store(path4.parent, 4)
    with pytest.raises(EditStoreError, match="made with memory"):
        sp.load_edit_store(world["ps_dir"], 0, memory_id="0123456789abcdef")


def test_apply_without_store_and_unknown_frame(world, refreshed):
    ps, res = refreshed
    fid = next(iter(ps))
    dd = _data_dict(world, ps, fid)
    out = sp.apply_edits(dd, None)
    assert out["points"] is dd["points"] or np.array_equal(out["points"], dd["points"])
    np.testing.assert_allclose(out["gt_weights"], cmlr_weights(dd["gt_scores"]), rtol=1e-6)
    dd2 = dict(dd, frame_id="not_in_store")
    out2 = sp.apply_edits(dd2, res.store)
    np.testing.assert_array_equal(out2["gt_boxes"], dd["gt_boxes"])


def test_voted_class_change_needs_class_names(world, refreshed):
    ps, res = refreshed
    fid = max(res.store, key=lambda f: res.store[f].n_objects)
    e = res.store[fid]
    dd = _data_dict(world, ps, fid)
    gc = dd["gt_classes"].copy()
    gc[e.rows[0]] = 2.0                                          # the record says class 2, the memory votes 1
    dd["gt_classes"] = gc
    with pytest.raises(ValueError, match="class_names: needed"):
        sp.apply_edits(dd, res.store)
    out = sp.apply_edits(dd, res.store, class_names=["Car", "Truck"])
    assert out["gt_names"][e.rows[0]] == "Car" and out["gt_classes"][e.rows[0]] == 1


def test_resume_reads_st3d_pickle_and_store(world, refreshed):
    ps, res = refreshed
    with open(world["ps_dir"] / "ps_label_e0.pkl", "rb") as f:  # check_already_exsit_pseudo_label
        loaded = pickle.load(f)
    store = sp.load_edit_store(world["ps_dir"], 0, memory=world["memory"], pseudo_labels=loaded)
    assert list(store) == list(res.store)
    for fid in store:
        for a, b in zip(store[fid], res.store[fid]):
            np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------ bad input
def _rec(n=3, cols=9):
    gb = np.zeros((n, cols), np.float32)
    gb[:, 3:6] = [4.0, 1.8, 1.5]
    gb[:, 7] = 1
    gb[:, -1] = 0.7
    return {"gt_boxes": gb, "cls_scores": None, "iou_scores": None, "memory_counter": np.zeros(n)}


def test_bad_records(tmp_path):
    good = {"000000": _rec()}
    assert sp.check_pseudo_labels(good) == 3
    bad = {"000000": {k: v for k, v in _rec().items() if k != "memory_counter"}}
    with pytest.raises(ValueError, match=r"ps_dict\['000000'\]: missing keys \['memory_counter'\]"):
        sp.check_pseudo_labels(bad)
    with pytest.raises(ValueError, match=r"gt_boxes'\]: expected shape \(\*, 9\), got \(3, 11\)"):
        sp.check_pseudo_labels({"a": _rec(cols=11)})
    r = _rec()
    r["gt_boxes"][1, 8] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sp.check_pseudo_labels({"a": r})
    r = _rec()
    r["gt_boxes"][1, 8] = 1.5
    with pytest.raises(ValueError, match=r"score\) must be in \[0, 1\]"):
        sp.check_pseudo_labels({"a": r})
    r = _rec()
    r["gt_boxes"][0, 7] = 0
    with pytest.raises(ValueError, match="non-zero integer labels"):
        sp.check_pseudo_labels({"a": r})
    r = _rec()
    r["iou_scores"] = np.zeros(2)
    with pytest.raises(ValueError, match=r"iou_scores'\]: expected shape \(3,\)"):
        sp.check_pseudo_labels({"a": r})
    with pytest.raises(TypeError, match="frame ids must be str"):
        sp.check_pseudo_labels({7: _rec()})
    # a bad dict is never written
    with pytest.raises(ValueError):
        sp.write_pseudo_labels({"a": _rec(cols=8)}, tmp_path / "ps_label_e0.pkl")
    assert list(tmp_path.iterdir()) == []
    p = sp.write_pseudo_labels(good, tmp_path / "ps_label_e0.pkl")
    assert sp.read_pseudo_labels(p).keys() == good.keys()


def test_repair_failure_writes_nothing(world, tmp_path):
    ps = sp.read_pseudo_labels(world["ps_dir"] / "ps_label_e0.pkl")
    calls = []

    def flaky(fid):
        calls.append(fid)
        if len(calls) == 2:
            raise OSError("disk gone")
        return world["load_points"](fid)

    with pytest.raises(OSError, match="disk gone"):
        sp.repair_pseudo_labels(ps, flaky, world["memory"], epoch=4, out_dir=tmp_path, progress=False, config=PAPER)
    assert list(tmp_path.iterdir()) == []
    bad = dict(ps)
    bad["000001"] = {k: v for k, v in ps["000001"].items() if k != "gt_boxes"}
    with pytest.raises(ValueError, match="missing keys"):
        sp.repair_pseudo_labels(bad, world["load_points"], world["memory"], epoch=4, out_dir=tmp_path, progress=False,
                                config=PAPER)
    assert list(tmp_path.iterdir()) == []


def test_apply_bad_input(world, refreshed):
    ps, res = refreshed
    fid = max(res.store, key=lambda f: res.store[f].n_objects)
    dd = _data_dict(world, ps, fid)
    with pytest.raises(ValueError, match=r"missing keys \['gt_scores'\]"):
        sp.apply_edits({k: v for k, v in dd.items() if k != "gt_scores"}, res.store)
    with pytest.raises(ValueError, match=r"data_dict\['points'\]: 5 columns"):
        sp.apply_edits(dict(dd, points=np.c_[dd["points"], np.zeros(len(dd["points"]), np.float32)]), res.store)
    with pytest.raises(ValueError, match=r"gt_scores'\]: expected shape"):
        sp.apply_edits(dict(dd, gt_scores=dd["gt_scores"][:-1]), res.store)
    with pytest.raises(ValueError, match="on_mismatch"):
        sp.apply_edits(dd, res.store, on_mismatch="skip")
    with pytest.raises(ValueError, match=r"scores: expected values in \[0, 1\]"):
        sp.apply_edits(dict(dd, gt_scores=dd["gt_scores"] + 1.0), None)
    with pytest.raises(ValueError, match="does not mask gt_weights"):
        out = sp.apply_edits(dd, res.store)
        sp.check_gt_weights_aligned(dict(out, gt_boxes=out["gt_boxes"][1:]))
    with pytest.raises(ValueError, match="does not mask gt_weights"):
        sp.mask_gt_weights(out, np.ones(len(out["gt_weights"]) + 1, bool))


def test_side_key_helpers():
    dd = {"gt_weights": np.array([0.5, 1.0], np.float32)}
    np.testing.assert_array_equal(sp.append_gt_weights(dd, 2)["gt_weights"], [0.5, 1.0, 1.0, 1.0])
    assert sp.append_gt_weights({}, 2) == {} and sp.mask_gt_weights({}, np.ones(3, bool)) == {}
    np.testing.assert_array_equal(sp.collate_gt_weights([np.ones(2), np.zeros(0), np.full(3, 0.5)]),
                                  [[1, 1, 0], [0, 0, 0], [0.5, 0.5, 0.5]])


def test_import_does_not_pull_frameworks():
    code = ("import sys, simfuse, simfuse.cmlr, simfuse.integrations.openpcdet; "
            "bad = [m for m in ('pcdet', 'mmdet3d', 'mmengine', 'torch') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


# ------------------------------------------------------------------------------ loss hooks vs upstream
def _upstream_anchor_reg_weights(box_cls_labels):
    """AnchorHeadTemplate.get_box_reg_layer_loss (OpenPCDet), written out."""
    positives = box_cls_labels > 0
    reg_weights = positives.float()
    pos_normalizer = positives.sum(1, keepdim=True).float()
    reg_weights /= torch.clamp(pos_normalizer, min=1.0)
    return reg_weights


def _batch(seed, B=3, A=50, G=4):
    g = torch.Generator().manual_seed(seed)
    labels = torch.randint(-1, 3, (B, A), generator=g)
    labels[1] = torch.where(labels[1] > 0, torch.zeros_like(labels[1]), labels[1])  # a sample with no positives
    idx = torch.randint(0, G, (B, A), generator=g)
    idx = torch.where(labels > 0, idx, torch.full_like(idx, -1))
    return labels, idx


def test_anchor_hook_reproduces_upstream_with_unit_weights():
    labels, idx = _batch(0)
    ones = torch.ones(3, 4)
    assert torch.equal(sp.anchor_reg_weights(labels, idx, ones), _upstream_anchor_reg_weights(labels))
    # weighted: Σ_a w_g(a) L_a / max(1, Σ_a w_g(a)) per sample
    w = torch.tensor([[0.5, 1.0, 0.2, 0.9], [1, 1, 1, 1.0], [0.1, 0.1, 0.1, 0.1]])
    rw = sp.anchor_reg_weights(labels, idx, w)
    L = torch.rand(3, 50, 7, generator=torch.Generator().manual_seed(1))
    for b in range(3):
        pos = labels[b] > 0
        wa = torch.where(pos, w[b][idx[b].clamp(min=0)], torch.zeros(50))
        ref = (wa[:, None] * L[b]).sum() / max(1.0, float(wa.sum()))
        assert torch.allclose((rw[b][:, None] * L[b]).sum(), ref, rtol=1e-6)


def test_anchor_hook_object_variant():
    labels = torch.tensor([[1, 1, 1, 0, 1, -1]])
    idx = torch.tensor([[0, 0, 0, -1, 1, 2]])
    w = torch.tensor([[0.5, 1.0, 0.7]])
    rw = sp.anchor_reg_weights(labels, idx, w, normalize="object")
    # object 0: 3 anchors, weight 0.5; object 1: 1 anchor, weight 1.0; object 2 unmatched (ignored)
    expect = torch.tensor([[0.5 / 3, 0.5 / 3, 0.5 / 3, 0.0, 1.0, 0.0]]) / 1.5
    assert torch.allclose(rw, expect)
    with pytest.raises(ValueError, match="normalize"):
        sp.anchor_reg_weights(labels, idx, w, normalize="batch")


def test_assigner_index_helpers():
    # assign_targets_single on the class-masked subset: anchors' labels and argmax into cur_gt[mask]
    labels = torch.tensor([1, 0, -1, 1, 1], dtype=torch.int32)
    argmax = torch.tensor([1, 0, 0, 0, 1])
    local = sp.anchor_gt_index(labels, argmax)
    assert local.tolist() == [1, -1, -1, 0, 1]
    mask = torch.tensor([False, True, False, True])                 # gt rows 1 and 3 are this anchor class
    assert sp.remap_gt_index(local, mask).tolist() == [3, -1, -1, 1, 3]
    assert sp.remap_gt_index(torch.full((3,), -1), torch.zeros(4, dtype=torch.bool)).tolist() == [-1, -1, -1]
    with pytest.raises(ValueError, match="local_index"):
        sp.remap_gt_index(torch.tensor([2]), mask)


def test_roi_hook_reproduces_upstream_with_unit_weights():
    g = torch.Generator().manual_seed(3)
    B, R, G = 2, 128, 5
    reg_valid_mask = (torch.rand(B, R, generator=g) > 0.6).long()
    gt_assignment = torch.randint(0, G, (B, R), generator=g)
    L = torch.rand(B * R, 7, generator=g)
    fg_mask = reg_valid_mask.view(-1) > 0
    fg_sum = fg_mask.long().sum().item()
    upstream = (L * fg_mask.unsqueeze(dim=-1).float()).sum() / max(fg_sum, 1)  # RoIHeadTemplate.get_box_reg_layer_loss
    w = sp.roi_reg_weights(reg_valid_mask, gt_assignment, torch.ones(B, G))
    assert torch.equal(w.view(-1), fg_mask.float() / max(fg_sum, 1))
    assert torch.allclose((L * w.view(-1, 1)).sum(), upstream, rtol=1e-6)
    corner = torch.rand(int(fg_sum), generator=g)                  # get_corner_loss_lidar(...).mean()
    assert torch.allclose((corner * w.view(-1)[fg_mask]).sum(), corner.mean(), rtol=1e-6)
    gw = torch.rand(B, G, generator=g)
    wr = sp.roi_reg_weights(reg_valid_mask, gt_assignment, gw, normalize=False)
    ref = torch.where(reg_valid_mask > 0, torch.gather(gw, 1, gt_assignment), torch.zeros(B, R))
    assert torch.equal(wr, ref)
    assert sp.roi_reg_weights(torch.zeros(B, R, dtype=torch.long), gt_assignment, gw).sum() == 0


def _upstream_reg_loss(regr, gt_regr, mask):
    """loss_utils._reg_loss (OpenPCDet CenterHead), written out."""
    num = mask.float().sum()
    mask = mask.unsqueeze(2).expand_as(gt_regr).float()
    isnotnan = (~torch.isnan(gt_regr)).float()
    mask *= isnotnan
    regr = regr * mask
    gt_regr = gt_regr * mask
    loss = torch.abs(regr - gt_regr)
    loss = loss.transpose(2, 0)
    loss = torch.sum(loss, dim=2)
    loss = torch.sum(loss, dim=1)
    loss = loss / torch.clamp_min(num, min=1.0)
    return loss


def test_centerhead_hook():
    g = torch.Generator().manual_seed(5)
    B, G, K, C = 2, 6, 8, 8
    gt_w = torch.rand(B, G, generator=g)
    cls = torch.tensor([[1, 2, 1, 3, 0, 0], [2, 2, 1, 0, 0, 0]])    # padding rows have class 0
    head = (cls == 1) | (cls == 3)                                   # a head with classes 1 and 3
    slots = sp.centerhead_slot_weights(gt_w, head, K)
    assert torch.equal(slots[0, :3], gt_w[0, [0, 2, 3]]) and torch.all(slots[0, 3:] == 0)
    assert torch.equal(slots[1, :1], gt_w[1, [2]]) and torch.all(slots[1, 1:] == 0)
    mask = torch.zeros(B, K, dtype=torch.long)
    mask[0, :3] = 1
    mask[0, 1] = 0                                                   # a degenerate box: mask 0 upstream
    mask[1, :1] = 1
    pred, target = torch.rand(B, K, C, generator=g), torch.rand(B, K, C, generator=g)
    ones = sp.centerhead_weight_mask(mask, torch.ones(B, K))
    assert ones.dtype == torch.float32
    # upstream _reg_loss cannot take a float mask (in-place multiply of an expanded view) ...
    with pytest.raises(RuntimeError, match="single memory location"):
        _upstream_reg_loss(pred, target, ones)
    # ... so the weighted loss is centerhead_reg_loss, equal to upstream with the long mask, bit for bit
    assert torch.equal(sp.centerhead_reg_loss(pred, target, mask), _upstream_reg_loss(pred, target, mask))
    assert torch.equal(sp.centerhead_reg_loss(pred, target, ones), _upstream_reg_loss(pred, target, mask))
    wm = sp.centerhead_weight_mask(mask, slots)
    got = sp.centerhead_reg_loss(pred, target, wm)
    ref = (wm[..., None] * (pred - target).abs()).sum(dim=(0, 1)) / max(1.0, float(wm.sum()))
    assert torch.allclose(got, ref, rtol=1e-6)
    # NaN targets are left out (upstream intends it with `isnotnan`, but NaN * 0 is still NaN there)
    t2 = target.clone()
    t2[0, 0, 3] = float("nan")
    p2 = pred.clone().requires_grad_(True)
    out = sp.centerhead_reg_loss(p2, t2, mask)
    assert torch.isnan(_upstream_reg_loss(pred, t2, mask)[3])
    t3 = t2.clone()
    t3[0, 0, 3] = pred[0, 0, 3]                                      # a zero residual = left out
    assert torch.allclose(out, _upstream_reg_loss(pred, t3, mask), rtol=1e-6, atol=0)
    out.sum().backward()
    assert torch.isfinite(p2.grad).all() and p2.grad[0, 0, 3] == 0
    with pytest.raises(ValueError, match="slot_weights: expected shape"):
        sp.centerhead_weight_mask(mask, torch.ones(B, K + 1))


def test_hook_bad_input():
    labels, idx = _batch(0)
    with pytest.raises(TypeError, match="box_cls_labels: expected a torch.Tensor"):
        sp.anchor_reg_weights(labels.numpy(), idx, torch.ones(3, 4))
    with pytest.raises(ValueError, match=r"gt_weights: expected shape \(3, G\)"):
        sp.anchor_reg_weights(labels, idx, torch.ones(2, 4))
    with pytest.raises(ValueError, match="anchor_gt_index: expected shape"):
        sp.anchor_reg_weights(labels, idx[:, :-1], torch.ones(3, 4))
    with pytest.raises(ValueError, match=r"gt rows in \[0, 2\)"):
        sp.anchor_reg_weights(labels, idx, torch.ones(3, 2))
    with pytest.raises(ValueError, match="gt_weights: expected finite values >= 0"):
        sp.roi_reg_weights(torch.ones(3, 4, dtype=torch.long), torch.zeros(3, 4, dtype=torch.long),
                           torch.tensor([[-1.0]] * 3))


def test_read_pseudo_labels_names_a_non_pickle(tmp_path):
    from simfuse.integrations.openpcdet import read_pseudo_labels

    bad = tmp_path / "ps_label_e0.pkl"
    bad.write_bytes(b"garbage\n")
    with pytest.raises(ValueError, match="ps_label_e0.pkl: not a readable pseudo-label pickle"):
        read_pseudo_labels(bad)


def test_repair_with_processes_equals_serial(world, refreshed, tmp_path, monkeypatch):
    """``processes=2`` reaches repair_frames (two forked workers, seen by the spy) and gives the
    records and store of the serial ``refreshed`` run, bit for bit; a bad value names the argument
    and writes nothing."""
    from .helpers import spy_process_pools

    ps, want = refreshed
    pools = spy_process_pools(monkeypatch)
    got = sp.repair_pseudo_labels(ps, world["load_points"], world["memory"], epoch=0, out_dir=tmp_path,
                                  progress=False, config=PAPER, processes=2)
    assert pools == [2]
    assert list(got.store) == list(want.store) and got.store.meta == want.store.meta
    assert sum(e.n_objects for e in want.store.values()) > 0
    for fid in want.store:
        for x, y in zip(got.store[fid], want.store[fid]):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(got.pseudo_labels[fid]["gt_boxes"], want.pseudo_labels[fid]["gt_boxes"])
    with pytest.raises(ValueError, match=r"processes: expected an int >= 0, got -1"):
        sp.repair_pseudo_labels(ps, world["load_points"], world["memory"], epoch=4, out_dir=tmp_path,
                                progress=False, config=PAPER, processes=-1)
    with pytest.raises(TypeError, match=r"processes: expected an int"):
        sp.repair_pseudo_labels(ps, world["load_points"], world["memory"], epoch=4, out_dir=tmp_path,
                                progress=False, config=PAPER, processes="2")
    assert not (tmp_path / "simfuse_e4.npz").exists()
